"""Every edge with the outside world: frame sources and outputs, one module (or package) each.

A driver module declares at module level ``DRIVER = SourceDriver(kind, ConfigModel, build)``
or ``DRIVER = OutputDriver(section, ConfigModel, build)`` (``daemon.registry``), its pydantic
config model deriving from ``daemon.config.Section``. The registry finds it here; nothing
outside this package imports a driver. Drivers import the core, never each other.
"""
