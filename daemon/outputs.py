"""Outputs of the real-time loop: the Output protocol, the builders, and the fan-out.

An output receives every FeatureVector (``publish``) and, if it has ``publish_frame``, the frame
too (status page overlay, recorder). Both must return at once: an output takes a snapshot and
does its I/O in its own thread or event loop. ``start`` receives the command queue so an output
that accepts commands (Modbus holding registers, the status page) can feed the loop.

Optional, called only where present: ``publish_frame(frame, fv)`` (never blocks either) and
``set_identity(identity: dict)``, called after a configuration reload that did not restart the
output, so an output publishing ``config_checksum`` can show the new one.

Driver modules are imported lazily, only when their section is enabled; a module that does not
exist (yet) is skipped with one WARNING so the daemon keeps running without it. Any other
import failure inside that module is a real bug and propagates.
"""

from __future__ import annotations

import importlib
import inspect
import logging
from typing import Any, Protocol, runtime_checkable

from daemon import __version__
from daemon.commands import CommandQueue
from daemon.config import Settings
from daemon.errors import OutputError
from daemon.features import FeatureVector
from daemon.frames import Frame
from daemon.registers import identity_from_settings

log = logging.getLogger(__name__)


@runtime_checkable
class Output(Protocol):
    """What the loop hands FeatureVectors to."""

    name: str

    def start(self, commands: CommandQueue) -> None:
        """Open sockets/ports; raise OutputError with one clear line if impossible."""

    def publish(self, fv: FeatureVector) -> None:
        """Take the vector; never blocks."""

    def stop(self) -> None:
        """Close everything; idempotent."""


class FrameOutput(Output, Protocol):
    """An output that also wants the image (optional method; never blocks either)."""

    def publish_frame(self, frame: Frame, fv: FeatureVector) -> None: ...


def identity(settings: Settings) -> dict[str, Any]:
    """What a PLC reads to know which daemon and configuration it talks to (and the profile
    names, whose index selects a calibration profile over Modbus)."""
    return identity_from_settings(settings, __version__)


def _load(module: str, attr: str) -> Any | None:
    """``module.attr``, or None with one WARNING if that module itself does not exist."""
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name == module:
            log.warning("output %s skipped: module %s is not available", attr, module)
            return None
        raise
    return getattr(mod, attr)


def _construct(cls: Any, *args: Any, **optional: Any) -> Any:
    """``cls(*args, **kw)`` passing only the optional keywords its signature accepts."""
    try:
        params = inspect.signature(cls).parameters
    except (TypeError, ValueError):
        return cls(*args)
    accepts_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    kw = {k: v for k, v in optional.items() if accepts_any or k in params}
    return cls(*args, **kw)


def build_outputs(settings: Settings) -> list[Output]:
    """The outputs the configuration enables (not started)."""
    outs: list[Output] = []
    mb = settings.modbus
    if mb.tcp.enabled or mb.rtu.enabled:
        cls = _load("daemon.drivers.modbus", "ModbusOutput")
        if cls is not None:
            outs.append(cls(mb, identity(settings)))
    if settings.serial.enabled:
        cls = _load("daemon.drivers.serial", "SerialOutput")
        if cls is not None:
            outs.append(cls(settings.serial))
    if settings.http.enabled:
        cls = _load("daemon.drivers.http", "StatusServer")
        if cls is not None:
            outs.append(_construct(cls, settings.http, settings=settings,
                                   identity=identity(settings)))
    return outs


def build_recorder(settings: Settings, directory: str) -> Output | None:
    """A recorder writing into ``directory`` (None if the recorder module is not available)."""
    cls = _load("daemon.recorder", "Recorder")
    if cls is None:
        return None
    return _construct(cls, directory, max_queue_frames=settings.record.max_queue_frames)


class Fanout:
    """Hands each vector (and frame) to every output; an output that raises is reported once
    per failure streak and never stops the loop or the other outputs."""

    def __init__(self, outputs: list[Output] | None = None) -> None:
        self.outputs: list[Output] = list(outputs or [])
        self._failing: set[int] = set()

    @property
    def failing(self) -> bool:
        return bool(self._failing)

    def start(self, commands: CommandQueue) -> None:
        """Start every output; on failure stop the ones already started and re-raise."""
        started: list[Output] = []
        for out in self.outputs:
            try:
                out.start(commands)
            except OutputError:
                _stop_all(started)
                raise
            except OSError as err:
                _stop_all(started)
                raise OutputError(f"output {_name(out)}: cannot start: {err}") from None
            started.append(out)
            log.info("output %s started", _name(out))

    def add(self, out: Output, commands: CommandQueue) -> None:
        out.start(commands)
        self.outputs.append(out)

    def remove(self, out: Output) -> None:
        if out in self.outputs:
            self.outputs.remove(out)
            self._failing.discard(id(out))
        _stop_all([out])

    def publish(self, fv: FeatureVector, frame: Frame | None) -> None:
        for out in self.outputs:
            try:
                if frame is not None:
                    pf = getattr(out, "publish_frame", None)
                    if pf is not None:
                        pf(frame, fv)
                out.publish(fv)
            except Exception as err:
                if id(out) not in self._failing:
                    log.error("output %s failed to publish (%s: %s); going on",
                              _name(out), type(err).__name__, err)
                    log.debug("output failure", exc_info=True)
                self._failing.add(id(out))
            else:
                if id(out) in self._failing:
                    log.info("output %s publishing again", _name(out))
                    self._failing.discard(id(out))

    def stop(self) -> None:
        _stop_all(self.outputs)
        self.outputs = []


def _name(out: Any) -> str:
    return str(getattr(out, "name", type(out).__name__))


def _stop_all(outs: list[Output]) -> None:
    for out in reversed(outs):
        try:
            out.stop()
        except Exception as err:
            log.error("output %s: error while stopping: %s: %s", _name(out),
                      type(err).__name__, err)
            log.debug("stop failure", exc_info=True)
