"""sonotrack: real-time ultrasound target tracking daemon."""

__version__ = "0.1.0"
