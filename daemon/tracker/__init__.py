"""The mathematics: Fourier-descriptor active contour tracking over numpy arrays (no I/O)."""
