"""Every edge with the outside world: frame sources and outputs, one module each."""
