"""The driver registry: the one place that finds the frame sources and outputs.

Every module (or package) in ``daemon/drivers/`` that is a driver declares, at module level,
``DRIVER = SourceDriver(...)`` or ``DRIVER = OutputDriver(...)`` (or a tuple of them): what it
is (a source ``kind`` or an output ``section``), its pydantic config model and one ``build``.
The registry imports those modules on first use (``pkgutil`` over ``daemon.drivers``), so a
driver keeps its heavy imports (pymodbus, OpenCV) inside ``build`` or in a submodule when it
can. A driver module that cannot be imported is a ``DriverError`` (never silently skipped:
its section would vanish from the configuration). ``register`` adds a driver from elsewhere
(a test-only source, a plug-in); the configuration model (``daemon.config.Settings``) is
assembled from whatever is registered.

The core never names a driver: it asks this module for the source of ``source.kind`` and for
the outputs of every section.
"""

from __future__ import annotations

import importlib
import logging
import pkgutil
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from daemon.errors import DriverError

if TYPE_CHECKING:
    from pydantic import BaseModel

    from daemon.frames import FrameSource
    from daemon.outputs import Output

log = logging.getLogger(__name__)

#: the package searched for driver modules
DRIVERS_PACKAGE = "daemon.drivers"


@dataclass(frozen=True)
class SourceRequest:
    """How a command wants its frame source: ``paced`` keeps the source's own clock (the
    daemon) or reads as fast as possible (replay, calibrate); ``finite`` plays once, never
    loops (replay). ``fps`` is the loop's frame rate; ``origin`` prefixes error messages
    (the configuration file, or the command line)."""

    fps: float = 25.0
    paced: bool = True
    finite: bool = False
    origin: str = ""

    def where(self) -> str:
        return f"{self.origin}: " if self.origin else ""


#: a source's ``build(config, request) -> (source, capture options)``; the options are
#: keyword arguments of ``daemon.capture.CaptureThread`` (``lossless``, backoff times)
SourceBuild = Callable[[Any, SourceRequest], "tuple[FrameSource, dict[str, Any]]"]


@dataclass(frozen=True)
class SourceDriver:
    """A frame source: ``[source] kind = "<kind>"`` with its keys under ``[source.<kind>]``.

    ``replay_key``: the key that ``sonotrackd replay <kind>:VALUE`` sets (phantom: the
    sequence). ``takes_paths``: ``sonotrackd replay PATH`` (no known kind before a colon)
    means this kind with ``replay_key = PATH``. ``check(config)`` raises ValueError with the
    key path when the configuration cannot work with this kind selected (it runs only then).
    ``describe(config)`` is check-config's one line about the source. ``devices(settings)``
    is ``sonotrackd devices``'s report on the devices of this kind found on this machine
    (lines; the configured one marked). ``simulated``: its frames come from a simulator, not
    a scanner (the phantom): the SIMULATED status bit is up while it is the source, and the
    installed service refuses it unless ``source.allow_simulated = true``."""

    kind: str
    config_model: type[BaseModel]
    build: SourceBuild
    replay_key: str | None = None
    takes_paths: bool = False
    check: Callable[[Any], None] | None = None
    describe: Callable[[Any], str] | None = None
    devices: Callable[[Any], list[str]] | None = None
    simulated: bool = False


@dataclass(frozen=True)
class OutputContext:
    """What an output's ``build`` may use besides its own section: the whole settings (read
    only), the identity a PLC reads (``daemon.outputs.identity``), and for a recording output
    the directory the StartRecording command or ``--record`` named (None: its default)."""

    settings: Any
    identity: dict[str, Any]
    record_dir: str | None = None


#: an output's ``build(section config, context) -> Output | None`` (None: not enabled)
OutputBuild = Callable[[Any, OutputContext], "Output | None"]


@dataclass(frozen=True)
class OutputDriver:
    """An output: a top-level ``[<section>]`` table, built into at most one ``Output``.

    ``order``: outputs start (and receive each vector) in increasing order. ``recording``:
    built only while a recording runs (StartRecording, ``run --record``), never at start.
    ``restore_on_failure``: when a reload's outputs cannot start, all outputs of such
    sections go back to their old settings together; a section without it stays off until a
    good reload. ``keep_old_until_open``: see the field."""

    section: str
    config_model: type[BaseModel]
    build: OutputBuild
    order: int = 50
    recording: bool = False
    restore_on_failure: bool = True
    #: on a reload, start the new output beside the old one and swap only once it reports
    #: itself healthy (``Output.log_health``); else the old one keeps running (the feature log)
    keep_old_until_open: bool = False
    #: ``publish`` and ``event`` may be called before ``start`` (the output queues them): a
    #: reload handing the section over (same claim, e.g. the same log directory) attaches
    #: the new output at once and starts it once the old one is closed, so no vector is
    #: missed meanwhile (the feature log)
    queues_before_start: bool = False


Driver = SourceDriver | OutputDriver

_lock = threading.RLock()
_discovered: list[Driver] | None = None
_extra: list[Driver] = []
_discovering = False


def _declared(value: Any, module: str) -> list[Driver]:
    items = list(value) if isinstance(value, tuple | list) else [value]
    for d in items:
        if not isinstance(d, SourceDriver | OutputDriver):
            raise DriverError(f"{module}.DRIVER: {d!r} is not a SourceDriver or OutputDriver")
    return items


def _discover() -> list[Driver]:
    """Import every module of ``daemon.drivers`` and collect their ``DRIVER``s. A module that
    cannot be imported is a DriverError naming it (one line in the CLI, not a traceback)."""
    package = importlib.import_module(DRIVERS_PACKAGE)
    found: list[Driver] = []
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        name = f"{DRIVERS_PACKAGE}.{info.name}"
        try:
            module = importlib.import_module(name)
        except ImportError as err:
            if isinstance(err, DriverError):
                raise
            raise DriverError(f"driver {info.name} cannot be loaded: {err}") from err
        declared = getattr(module, "DRIVER", None)
        if declared is not None:
            found.extend(_declared(declared, name))
    return found


def drivers() -> list[Driver]:
    """Every driver: those found in ``daemon/drivers/`` (imported once), then registered."""
    global _discovered, _discovering
    with _lock:
        if _discovered is None:
            if _discovering:
                raise RuntimeError(
                    "a driver module asked for the assembled configuration while the drivers "
                    "were being imported (import daemon.config.Settings only inside functions "
                    "or under TYPE_CHECKING in drivers)"
                )
            _discovering = True
            try:
                _discovered = _discover()
            finally:
                _discovering = False
        by_name: dict[tuple[type, str], Driver] = {}
        for d in [*_discovered, *_extra]:  # a registered driver replaces a found one
            by_name[(type(d), _name(d))] = d
        return list(by_name.values())


def _name(d: Driver) -> str:
    return d.kind if isinstance(d, SourceDriver) else d.section


def source_drivers() -> dict[str, SourceDriver]:
    """kind -> driver, in discovery order."""
    return {d.kind: d for d in drivers() if isinstance(d, SourceDriver)}


def output_drivers() -> list[OutputDriver]:
    """Every output driver in start order (``order``, then section name)."""
    outs = [d for d in drivers() if isinstance(d, OutputDriver)]
    return sorted(outs, key=lambda d: (d.order, d.section))


def source_driver(kind: str) -> SourceDriver:
    """The driver of ``kind``; KeyError if there is none."""
    return source_drivers()[kind]


def register(*new: Driver) -> None:
    """Add drivers (a test-only source, an output from outside ``daemon/drivers/``). The
    configuration model is assembled again on next use, so their sections validate."""
    with _lock:
        _extra.extend(_declared(new, "register"))


def unregister(*old: Driver) -> None:
    """Undo ``register`` (tests clean up after themselves)."""
    with _lock:
        for d in old:
            if d in _extra:
                _extra.remove(d)
