"""The field technician's programs."""
