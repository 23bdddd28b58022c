"""Typed errors raised at the edges; the CLI turns each into one line and exit status 2."""

from __future__ import annotations


class SonotrackError(Exception):
    """Base of every error meant to reach a user as one clear line."""


class ConfigError(SonotrackError):
    """The configuration file is unreadable or breaks a rule (names key path, value, rule)."""


class SourceError(SonotrackError):
    """A frame source cannot be opened or has failed."""


class FrameError(SonotrackError):
    """A frame has the wrong type or shape for the tracker."""


class OutputError(SonotrackError):
    """An output (Modbus, serial, HTTP) cannot start."""


class CalibrationError(SonotrackError):
    """A calibration could not be computed or written; the old one stays."""


class UsageError(SonotrackError):
    """A command-line option is wrong for the input (names the option and the value)."""


class DriverError(SonotrackError, ImportError):
    """A driver module in ``daemon/drivers/`` cannot be imported (a dependency is missing or
    it declares something that is not a driver). An ImportError too, so a CLI command whose
    module needs the drivers is reported as not available while the others still work."""
