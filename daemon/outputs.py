"""Outputs of the real-time loop: the Output protocol (with its base class), the builder from
the registry, and the fan-out.

An output receives every FeatureVector and must return at once: it takes a snapshot and does
its I/O in its own thread, process or event loop. ``start`` receives the command queue so an
output that accepts commands (Modbus holding registers, the status page) can feed the loop.

Every method of the protocol is called on every output; ``OutputBase`` gives the defaults
(do nothing, or hand on to ``publish``), so a driver overrides only what it uses:

- ``publish(fv)``: the vector of a processed frame (every frame, bad ones included);
- ``publish_frame(frame, fv)``: the image of a good frame, just before ``publish(fv)``;
- ``publish_heartbeat(fv)``: a tick without a new frame (default: ``publish(fv)``);
- ``set_identity(identity)``: after a reload that did not restart this output (new checksum);
- ``event(name, fields)``: a service event (start, reload, reload_refused, stop) to record;
- ``watch_recording(provider)``: a recording started; ``provider()`` gives its stats;
- ``recording_stats()``: a recording output's stats (the others: None);
- ``log_health()``: a logging output's health (``LogHealth``; the others: None).
"""

from __future__ import annotations

import importlib
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from pydantic import BaseModel

from daemon import __version__, registry
from daemon.commands import CommandQueue
from daemon.errors import OutputError
from daemon.features import FeatureVector
from daemon.frames import Frame

if TYPE_CHECKING:
    from daemon.config import SettingsBase as Settings

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class RecordingStats:
    """What a recorder reports to the metrics and the status page."""

    active: bool
    directory: str
    frames_written: int
    frames_dropped: int
    queued: int
    last_error: str = ""


RecordingProvider = Callable[[], "RecordingStats | None"]


@dataclass(frozen=True, slots=True)
class LogHealth:
    """What a logging output (the feature log) reports to the status derivation and the
    metrics: ``failing`` (cannot write now, or lost lines recently: LOG_FAILED), the lines it
    lost in all, and whether its file is open (a reload swaps it in only then);
    ``lost_frame_lines``: of the lost lines, those of processed frames (an audit's count)."""

    failing: bool = False
    lost_lines: int = 0
    open: bool = True
    lost_frame_lines: int = 0


@runtime_checkable
class Output(Protocol):
    """What the loop hands FeatureVectors to (see the module docstring)."""

    name: str

    def start(self, commands: CommandQueue) -> None:
        """Open sockets/ports; raise OutputError with one clear line if impossible."""

    def publish(self, fv: FeatureVector) -> None:
        """Take the vector; never blocks."""

    def publish_frame(self, frame: Frame, fv: FeatureVector) -> None:
        """Take the image too (never blocks either)."""

    def publish_heartbeat(self, fv: FeatureVector) -> None:
        """A tick without a new frame."""

    def set_identity(self, identity: dict[str, Any]) -> None:
        """The identity after a reload (configuration checksum, profiles)."""

    def event(self, name: str, fields: dict[str, Any]) -> None:
        """A service event worth recording."""

    def watch_recording(self, provider: RecordingProvider) -> None:
        """Follow the running recording through ``provider()``."""

    def recording_stats(self) -> RecordingStats | None:
        """This output's recording stats, if it records."""

    def log_health(self) -> LogHealth | None:
        """This output's logging health, if it logs (read on the loop's thread every tick)."""

    def stop(self) -> None:
        """Close everything; idempotent."""


class OutputBase:
    """The defaults of every optional part of the Output protocol."""

    name = "output"

    def start(self, commands: CommandQueue) -> None:
        pass

    def publish(self, fv: FeatureVector) -> None:
        pass

    def publish_frame(self, frame: Frame, fv: FeatureVector) -> None:
        pass

    def publish_heartbeat(self, fv: FeatureVector) -> None:
        self.publish(fv)

    def set_identity(self, identity: dict[str, Any]) -> None:
        pass

    def event(self, name: str, fields: dict[str, Any]) -> None:
        pass

    def watch_recording(self, provider: RecordingProvider) -> None:
        pass

    def recording_stats(self) -> RecordingStats | None:
        return None

    def log_health(self) -> LogHealth | None:
        return None

    def stop(self) -> None:
        pass


def identity(settings: Settings) -> dict[str, Any]:
    """What a PLC reads to know which daemon and configuration it talks to (and the profile
    names, whose index selects a calibration profile over Modbus)."""
    from daemon.registers import identity_from_settings

    return identity_from_settings(settings, __version__)


def _load(module: str, attr: str) -> Any | None:
    """``module.attr``, or None with one WARNING if that module itself does not exist.

    The core no longer loads outputs by module name (``daemon.registry`` finds the drivers);
    kept for code outside that still does, and the test of its rule."""
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name == module:
            log.warning("output %s skipped: module %s is not available", attr, module)
            return None
        raise
    return getattr(mod, attr)


def build_section(
    driver: registry.OutputDriver, settings: Settings, record_dir: str | None = None
) -> Output | None:
    """The output of one section (None: that section does not enable one)."""
    ctx = registry.OutputContext(settings, identity(settings), record_dir)
    return driver.build(getattr(settings, driver.section), ctx)


def build_outputs(settings: Settings) -> list[Output]:
    """The outputs the configuration enables (not started), in start order; recording
    outputs are built only when a recording starts."""
    return [out for _, out in build_sections(settings)]


def build_sections(
    settings: Settings, sections: set[str] | None = None
) -> list[tuple[str, Output]]:
    """(section, output) for every enabled output (of ``sections`` only, if given)."""
    outs: list[tuple[str, Output]] = []
    for d in registry.output_drivers():
        if d.recording or (sections is not None and d.section not in sections):
            continue
        out = build_section(d, settings)
        if out is not None:
            outs.append((d.section, out))
    return outs


def recording_driver() -> registry.OutputDriver | None:
    """The driver that records (StartRecording); None when none is registered."""
    return next((d for d in registry.output_drivers() if d.recording), None)


def claims(cfg: Any) -> frozenset[str]:
    """What a section's output holds exclusively: every non-zero ``port`` or ``device`` of
    its enabled parts (a TCP port, a serial device) and every ``directory`` (a log's folder:
    two writers appending to and rotating the same file would cut each other's lines). Two
    outputs with a claim in common cannot run side by side: the old must close before the
    new can open."""
    out: set[str] = set()

    def walk(m: Any) -> None:
        if getattr(m, "enabled", True) is False:
            return
        for name, value in m:
            if isinstance(value, BaseModel):
                walk(value)
            elif name in ("port", "device") and value not in (0, "", None):
                out.add(f"{name}:{value}")
            elif name == "directory" and isinstance(value, str) and value:
                out.add(f"directory:{os.path.realpath(value)}")

    if isinstance(cfg, BaseModel):
        walk(cfg)
    return frozenset(out)


@dataclass(slots=True)
class OutputPlan:
    """A reload's outputs, built and started beside the running ones (off the loop).

    ``replace``: section -> its new outputs (started; empty: the section is now off), swapped
    in by ``swap`` between two ticks; ``handover``: the sections whose new output needs what
    the old one holds (the same port): the old is closed first, then the new started
    (``hand_over``); ``queued``: of those, the new outputs that queue before they start
    (``OutputDriver.queues_before_start``), built but not started: ``swap`` attaches them at
    once and ``hand_over`` starts them once the old one is closed; ``settings``: what will be
    in force; ``missed``: for the reload's line."""

    settings: Any
    old: Any
    replace: dict[str, list[Output]]
    handover: list[registry.OutputDriver]
    missed: list[str]
    handed: dict[str, list[Output]] = field(default_factory=dict)  # set by ``swap``
    queued: dict[str, Output | None] = field(default_factory=dict)


def plan_outputs(fanout: Fanout, commands: CommandQueue, new: Settings,
                 old: Settings) -> OutputPlan:
    """Build and start the changed sections' outputs beside the old ones. If one that restores
    cannot start, none of the new ones is used (they are stopped) and every such section
    keeps the old settings; one that does not restore keeps its old output and settings."""
    changed = [d for d in registry.output_drivers() if not d.recording
               and getattr(new, d.section) != getattr(old, d.section)]
    replace: dict[str, list[Output]] = {}
    handover: list[registry.OutputDriver] = []
    missed: list[str] = []
    failed, keep_old = False, []
    queued: dict[str, Output | None] = {}
    for d in changed:
        if claims(getattr(new, d.section)) & claims(getattr(old, d.section)) and \
                fanout.of_section(d.section):
            handover.append(d)
            if d.queues_before_start:
                try:
                    queued[d.section] = build_section(d, new)
                except OutputError as err:  # handed over the plain way: it says why there
                    log.debug("output %s not built ahead of its handover: %s", d.section, err)
            continue
        try:
            out = build_section(d, new)
            if out is not None:
                _start(out, commands)
                _check_open(d, out)
            replace[d.section] = [] if out is None else [out]
        except OutputError as err:
            log.error("output %s not restarted with these settings (%s); the old one goes on",
                      d.section, err)
            failed = failed or d.restore_on_failure
            keep_old.append(d)
    if failed:
        _stop_all([o for outs in replace.values() for o in outs])
        replace, handover, queued = {}, [], {}
        restore = [d for d in registry.output_drivers() if d.restore_on_failure and not d.recording]
        keep_old += restore
        missed.append(f"outputs (they keep the old {_listed([d.section for d in restore])} "
                      "settings)")
    for d in keep_old:
        if not d.restore_on_failure:
            missed.append(f"{d.section} output (it keeps the old settings)")
    if keep_old:
        new = new.model_copy(update={d.section: getattr(old, d.section) for d in keep_old})
    return OutputPlan(new, old, replace, handover, missed, queued=queued)


def _check_open(driver: registry.OutputDriver, out: Output) -> None:
    """A section that keeps its old output until the new one is open (the feature log, whose
    ``start`` never fails): a new one that could not open is stopped (OutputError)."""
    if not driver.keep_old_until_open:
        return
    health = out.log_health()
    if health is not None and not health.open:
        _stop_all([out])
        raise OutputError("cannot open")


def swap(fanout: Fanout, plan: OutputPlan) -> list[Output]:
    """Between two ticks (cheap): the new outputs take the old ones' places; the handover
    sections' old outputs leave the fan-out (into ``plan.handed``, for ``hand_over``). Returns
    the replaced old outputs, for ``stop_outputs`` off the loop."""
    gone: list[Output] = []
    for d in plan.handover:
        plan.handed[d.section] = fanout.of_section(d.section)
        for o in plan.handed[d.section]:
            fanout.detach(o)
        new = plan.queued.get(d.section)
        if new is not None:  # it queues what it gets until ``hand_over`` starts it
            fanout.attach(new, d.section)
    for section, outs in plan.replace.items():
        olds = fanout.of_section(section)
        gone += olds
        for o in olds:
            fanout.detach(o)
        for o in outs:
            fanout.attach(o, section)
    return gone


def hand_over(fanout: Fanout, commands: CommandQueue, plan: OutputPlan,
              attach: Callable[[Callable[[], None]], None]) -> tuple[Any, list[str]]:
    """The handover sections (off the loop): close the old output, start the new one; if it
    cannot start, start the old settings again. ``attach(fn)`` runs ``fn`` on the loop between
    ticks (it adds the output to the fan-out). Returns the settings in force and what missed."""
    settings, missed = plan.settings, []
    for d in plan.handover:
        t0_s = time.monotonic()
        stop_outputs(plan.handed.get(d.section, []), fanout)
        if d.section in plan.queued:
            settings, ok = _start_queued(d, fanout, commands, plan, settings, attach)
            if not ok:
                missed.append(f"{d.section} output (it keeps the old settings)")
            log.info("output %s handed over (same claim): the new one started %.0f ms after "
                     "the old one closed, nothing missed", d.section,
                     (time.monotonic() - t0_s) * 1e3)
            continue
        out = _try_start(d, settings, commands, restoring=True)
        if out is False:
            settings = settings.model_copy(update={d.section: getattr(plan.old, d.section)})
            missed.append(f"{d.section} output (it keeps the old settings)")
            out = _try_start(d, settings, commands, restoring=False)
            if out is False:
                log.error("old %s output could not be restored either", d.section)
                continue
        if out is not None:
            attach(lambda out=out, section=d.section: fanout.attach(out, section))
        log.info("output %s handed over (same port): %.0f ms without it", d.section,
                 (time.monotonic() - t0_s) * 1e3)
    return settings, missed


def _start_queued(driver: registry.OutputDriver, fanout: Fanout, commands: CommandQueue,
                  plan: OutputPlan, settings: Settings,
                  attach: Callable[[Callable[[], None]], None]) -> tuple[Any, bool]:
    """Start the section's new output, attached (and queueing) since the swap; if it
    cannot, it leaves the fan-out and the old settings start again. (settings, started)."""
    out = plan.queued[driver.section]
    if out is None:
        return settings, True
    try:
        _start(out, commands)
        return settings, True
    except OutputError as err:
        log.error("output %s not restarted with these settings (%s); restoring the old",
                  driver.section, err)
    attach(lambda: fanout.remove(out))
    settings = settings.model_copy(update={driver.section: getattr(plan.old, driver.section)})
    old = _try_start(driver, settings, commands, restoring=False)
    if old not in (None, False):
        attach(lambda: fanout.attach(old, driver.section))
    return settings, False


def _try_start(driver: registry.OutputDriver, settings: Settings, commands: CommandQueue,
               restoring: bool) -> Output | None | bool:
    """The section's output built and started; None: disabled; False: it could not start."""
    try:
        out = build_section(driver, settings)
        if out is not None:
            _start(out, commands)
        return out
    except OutputError as err:
        log.error("output %s not restarted with these settings (%s)%s", driver.section, err,
                  "; restoring the old" if restoring else "")
        return False


def stop_outputs(outs: list[Output], fanout: Fanout | None = None) -> None:
    """Stop outputs taken out of the fan-out (off the loop: a child process takes a while);
    the lines a logging output lost until it was closed (its final flush included) are added
    to ``fanout``'s life-long count."""
    _stop_all(outs)
    if fanout is not None:
        fanout.settle(outs)


def _listed(items: list[str]) -> str:
    """``a, b and c``."""
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


class Fanout:
    """Hands each vector (and frame) to every output; an output that raises is reported once
    per failure streak and never stops the loop or the other outputs. Each output may belong
    to a configuration section (those a reload restarts) or to none (given by the caller)."""

    def __init__(self, outputs: list[Output] | None = None) -> None:
        self.outputs: list[Output] = list(outputs or [])
        self.sections: dict[int, str] = {}  # id(output) -> its section
        self._failing: set[int] = set()
        # lines (and frame lines) lost by logging outputs stopped since (a reload)
        self._lost_before = 0
        self._lost_frames_before = 0
        #: logging outputs detached but not yet stopped: they may still lose lines (their
        #: final flush on a full disk), counted until ``settle``
        self._retired: list[Output] = []
        self._lock = threading.Lock()

    @property
    def failing(self) -> bool:
        return bool(self._failing)

    def of_section(self, section: str) -> list[Output]:
        return [o for o in self.outputs if self.sections.get(id(o)) == section]

    def start(self, commands: CommandQueue) -> None:
        """Start every output; on failure stop the ones already started and re-raise."""
        started: list[Output] = []
        for out in self.outputs:
            try:
                _start(out, commands)
            except OutputError:
                _stop_all(started)
                raise
            started.append(out)

    def add(self, out: Output, commands: CommandQueue, section: str | None = None) -> None:
        """Start ``out`` and hand it vectors from now on (OutputError if it cannot start)."""
        _start(out, commands)
        self.outputs.append(out)
        if section is not None:
            self.sections[id(out)] = section

    def log_health(self) -> LogHealth:
        """The logging outputs' health together: failing if one is, their lost lines summed
        over the daemon's life (outputs a reload replaced included)."""
        failing = False
        lost, frames = self.lost_before()
        for out in self.outputs:
            h = out.log_health()
            if h is not None:
                failing = failing or h.failing or not h.open
                lost += h.lost_lines
                frames += h.lost_frame_lines
        return LogHealth(failing, lost, lost_frame_lines=frames)

    def lost_before(self) -> tuple[int, int]:
        """(lines, frame lines) lost by the logging outputs no longer in the fan-out."""
        with self._lock:
            lost, frames = self._lost_before, self._lost_frames_before
            for out in self._retired:
                h = out.log_health()
                if h is not None:
                    lost, frames = lost + h.lost_lines, frames + h.lost_frame_lines
        return lost, frames

    def settle(self, outs: list[Output]) -> None:
        """``outs`` are stopped: their final lost counts join the life-long ones."""
        with self._lock:
            for out in outs:
                if any(out is r for r in self._retired):
                    self._retired = [r for r in self._retired if r is not out]
                    self._add_lost(out)

    def _add_lost(self, out: Output) -> None:
        h = out.log_health()
        if h is not None:
            self._lost_before += h.lost_lines
            self._lost_frames_before += h.lost_frame_lines

    def attach(self, out: Output, section: str | None = None) -> None:
        """Hand vectors to ``out`` (already started) from now on."""
        self.outputs.append(out)
        if section is not None:
            self.sections[id(out)] = section

    def detach(self, out: Output) -> None:
        """Stop handing vectors to ``out`` (the caller stops it, with ``stop_outputs(...,
        fanout)``); its lost lines stay counted, those of its final flush too."""
        if out in self.outputs:
            self.outputs.remove(out)
            self._failing.discard(id(out))
            self.sections.pop(id(out), None)
            if out.log_health() is not None:
                with self._lock:
                    self._retired.append(out)

    def remove(self, out: Output) -> None:
        if out in self.outputs:
            self.outputs.remove(out)
            self._failing.discard(id(out))
            self.sections.pop(id(out), None)
        _stop_all([out])
        with self._lock:
            self._add_lost(out)

    def publish(self, fv: FeatureVector, frame: Frame | None, heartbeat: bool = False) -> None:
        for out in self.outputs:
            try:
                if heartbeat:
                    out.publish_heartbeat(fv)
                else:
                    if frame is not None:
                        out.publish_frame(frame, fv)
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

    def each(self, call: Callable[[Output], None], what: str) -> None:
        """``call(output)`` for every output; a failure is logged, the others still get it."""
        for out in list(self.outputs):
            try:
                call(out)
            except Exception as err:
                log.error("output %s: %s failed: %s: %s", _name(out), what,
                          type(err).__name__, err)
                log.debug("%s failure", what, exc_info=True)

    def event(self, name: str, **fields: Any) -> None:
        self.each(lambda o: o.event(name, fields), f"event {name}")

    def set_identity(self, ident: dict[str, Any]) -> None:
        self.each(lambda o: o.set_identity(ident), "set_identity")

    def stop(self) -> None:
        """Stop every output; their final lost counts stay in ``log_health``."""
        _stop_all(self.outputs)
        with self._lock:
            for out in self.outputs:
                self._add_lost(out)
        self.outputs = []
        self.sections = {}


def _start(out: Output, commands: CommandQueue) -> None:
    try:
        out.start(commands)
    except OSError as err:
        raise OutputError(f"output {_name(out)}: cannot start: {err}") from None
    log.info("output %s started", _name(out))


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
