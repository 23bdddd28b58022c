"""The control side: commands from the outputs (Modbus holding registers, the status page)
and recording control. Applied by the loop between frames, on its thread.

Holds the operator's state the loop reads: ``paused``, ``desired`` (s* per target) and the
calibration ``profile`` in use.

Every command ends in an ``Outcome`` reported to its producer (``Submitted.report``; the
Modbus handshake shows it as DONE or FAILED with a reason): at once for what is done between
two frames, and for a seed acquisition handed to the worker when its result is adopted (the
slot is chosen at submission, so its adoption is recognised), dropped or over
``PENDING_TIMEOUT_S``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from daemon import commands as cmd
from daemon.commands import DONE, Failure, Outcome
from daemon.errors import ConfigError, SonotrackError
from daemon.features import SERVO_FIELDS
from daemon.outputs import Fanout, Output, build_section, recording_driver

if TYPE_CHECKING:
    from daemon.config import SettingsBase as Settings

log = logging.getLogger("sonotrack.service")

#: a seed acquisition not reported within this long fails with TIMEOUT (the worker drops its
#: results after ``acquirer.ACQUIRE_BUDGET_S``, 1 s; this only catches what got lost)
PENDING_TIMEOUT_S = 5.0


class CommandFailedError(ValueError):
    """A command that cannot be carried out, and why (``reason``: the handshake's code)."""

    def __init__(self, reason: Failure, text: str) -> None:
        super().__init__(text)
        self.reason = reason


@dataclass(slots=True)
class _PendingSeed:
    """A seed acquisition under way in the worker, in slot ``target_id`` (``before``: the
    slot's target when it was asked for, see ``_slot_token``)."""

    item: cmd.Submitted
    target_id: int
    t_submit_s: float
    before: object | None = None


def _slot_token(pipeline: Any, slot: int) -> object | None:
    """What holds slot ``slot`` now: the tracker's target object (an adopted acquisition makes
    a new one, so a seed into a lost target's slot is told from the lost target), or for a
    pipeline without a tracker whether the slot is taken."""
    tracker = getattr(pipeline, "tracker", None)
    targets = getattr(tracker, "_targets", None)
    if isinstance(targets, dict):
        return targets.get(slot)
    return True if slot in pipeline.targets else None


def _failure(err: Exception) -> Failure:
    if isinstance(err, CommandFailedError):
        return err.reason
    if isinstance(err, ConfigError):
        return Failure.NO_SUCH_PROFILE
    return Failure.ERROR


class Control:
    """Drains the command queue and applies each command; starts and stops recordings."""

    def __init__(self, settings: Settings, pipeline: Any, fanout: Fanout) -> None:
        self.settings = settings
        self.pipeline = pipeline
        self.fanout = fanout
        self.commands = cmd.CommandQueue()
        self.paused = False
        self.desired: dict[int, dict[str, float]] = {}
        self.profile: str = getattr(pipeline, "profile", settings.calibration.active)
        self.recorder: Output | None = None
        #: the acquisition worker (``daemon.acquirer.Acquisitions``); None: acquire right here
        self.acquisitions: Any = None
        self._pending: list[_PendingSeed] = []
        #: told every command applied (``daemon.journal.Journal``: the recording's journal)
        self.journal: Any = None
        #: the loop's servo law (``daemon.servo.ServoLaw``), which SetServo switches
        self.servo: Any = None

    def handle(self, image: Any, now_s: float | None = None) -> None:
        """Apply every queued command (``image``: the last good frame's, for acquisitions)
        and report how each ended; a command that cannot be applied is refused with one
        WARNING. Seed acquisitions finished since the last call are reported too."""
        now_s = time.monotonic() if now_s is None else now_s
        self._report_pending(now_s)
        for item in self.commands.take():
            c = item.command
            try:
                outcome = self.apply(c, image, item, now_s)
            except (SonotrackError, ValueError, TypeError) as err:
                log.warning("command %s refused: %s", type(c).__name__, err)
                outcome = Outcome(False, _failure(err), str(err))
            else:
                if self.journal is not None:
                    self.journal.command(c)
            if outcome is not None:
                item.report(outcome)

    def apply(self, c: cmd.Command, image: Any, item: cmd.Submitted | None = None,
              now_s: float = 0.0) -> Outcome | None:
        """Carry ``c`` out; its Outcome, or None when it is reported later (a seed
        acquisition in the worker, reported to ``item``). Raises for a refusal."""
        if isinstance(c, cmd.AcquireSeed | cmd.AcquireEllipse | cmd.Release):
            return self._target_command(c, image, item, now_s)
        if isinstance(c, cmd.SelectProfile):
            self.pipeline.select_profile(c.name)
            self.profile = c.name
            log.info("calibration profile %r selected", c.name)
        elif isinstance(c, cmd.SetDesired):
            self._set_desired(c)
        elif isinstance(c, cmd.Pause):
            self.paused = True
            log.info("paused: tracking suspended, outputs not valid")
        elif isinstance(c, cmd.Resume):
            self.paused = False
            log.info("resumed")
        elif isinstance(c, cmd.StartRecording):
            if not self.start_recording(c.directory):
                raise CommandFailedError(Failure.UNAVAILABLE, "recording is not available")
        elif isinstance(c, cmd.StopRecording):
            self.stop_recording()
        elif isinstance(c, cmd.SetServo):
            self._set_servo(c.enabled)
        else:
            raise ValueError(f"unknown command {c!r}")
        return DONE

    # ------------------------------------------------------------------ targets
    def _free_slot(self) -> int:
        """The lowest slot with no target and no acquisition under way."""
        busy = set(self.pipeline.targets) | {p.target_id for p in self._pending}
        slot = 0
        while slot in busy or self.acquisitions.in_flight(slot):
            slot += 1
        return slot

    def _seed(self, c: cmd.AcquireSeed, image: Any, item: cmd.Submitted | None,
              now_s: float) -> Outcome | None:
        if image is None:
            raise CommandFailedError(Failure.NO_FRAME, "no frame yet to acquire on")
        if self.acquisitions is None:
            r = self.pipeline.acquire_seed(image, c.x_px, c.y_px, c.target_id)
            log.info("acquire at (%.1f, %.1f) px: target %d %s", c.x_px, c.y_px, r.target_id,
                     r.reason or r.status)
            return DONE if r.target_id >= 0 and r.reason == "acquired" else Outcome(
                False, Failure.NOT_FOUND, r.reason)
        # the loop adopts the result when it is ready; the slot is chosen here, so that
        # adoption is recognised (``_report_pending``)
        slot = self._free_slot() if c.target_id is None else c.target_id
        job = self.pipeline.seed_job(image, (c.x_px, c.y_px), slot)
        if self.acquisitions.submit(job, "seed") is False:
            raise CommandFailedError(Failure.BUSY, "too many acquisitions under way")
        if item is None:
            return DONE
        self._pending.append(_PendingSeed(item, slot, now_s, _slot_token(self.pipeline, slot)))
        return None

    def _report_pending(self, now_s: float) -> None:
        """Report the seed acquisitions that are no longer under way: DONE when their slot
        now holds a new target, else NOT_FOUND; TIMEOUT past PENDING_TIMEOUT_S."""
        keep = []
        for p in self._pending:
            if now_s - p.t_submit_s > PENDING_TIMEOUT_S:
                p.item.report(Outcome(False, Failure.TIMEOUT, "acquisition not done in time"))
            elif self.acquisitions is not None and self.acquisitions.in_flight(p.target_id):
                keep.append(p)
            elif (held := _slot_token(self.pipeline, p.target_id)) is not None and (
                    held is not p.before):
                p.item.report(DONE)
            else:
                p.item.report(Outcome(False, Failure.NOT_FOUND, "no target acquired there"))
        self._pending = keep

    def _target_command(self, c: cmd.Command, image: Any, item: cmd.Submitted | None,
                        now_s: float) -> Outcome | None:
        if isinstance(c, cmd.AcquireSeed):
            return self._seed(c, image, item, now_s)
        if isinstance(c, cmd.AcquireEllipse):
            if self.acquisitions is not None and c.target_id is not None:
                self.acquisitions.cancel(c.target_id)  # the ellipse replaces a pending seed
            r = self.pipeline.acquire_ellipse(
                image, c.cx_px, c.cy_px, c.a_px, c.b_px, c.theta_deg, c.target_id
            )
            log.info("acquire ellipse at (%.1f, %.1f) px: target %d %s", c.cx_px, c.cy_px,
                     r.target_id, r.reason or r.status)
        elif isinstance(c, cmd.Release):
            if self.acquisitions is not None:
                self.acquisitions.cancel(c.target_id)
            self.pipeline.release(c.target_id)
            log.info("released %s", "all targets" if c.target_id is None else
                     f"target {c.target_id}")
        return DONE

    def _set_desired(self, c: cmd.SetDesired) -> None:
        values = {}
        for name, value in c.values:
            if name not in SERVO_FIELDS:
                raise ValueError(f"desired {name!r}: not one of {', '.join(SERVO_FIELDS)}")
            if not math.isfinite(value):
                raise ValueError(f"desired {name} = {value!r}: not a finite number")
            values[name] = float(value)
        # the complete set of s* for that target (what a PLC writes as one block);
        # an empty set clears them
        if values:
            self.desired[c.target_id] = values
        else:
            self.desired.pop(c.target_id, None)
        log.info("desired features of target %d: %s", c.target_id, values)

    def _set_servo(self, on: bool) -> None:
        if self.servo is None:
            raise CommandFailedError(Failure.UNAVAILABLE, "no servo law in this daemon")
        was = self.servo.enabled
        self.servo.set_enabled(on)
        if was != on:
            log.warning("servo %s by command", "ENABLED" if on else "disabled")

    # ------------------------------------------------------------------ recording
    def start_recording(self, directory: str | None) -> bool:
        """Start a recording; False (and a WARNING) when none is available."""
        if self.recorder is not None:
            raise CommandFailedError(Failure.WRONG_STATE, "already recording")
        driver = recording_driver()
        if driver is None:
            log.warning("recording not available: no recording output is registered")
            return False
        rec = build_section(driver, self.settings, record_dir=directory)
        if rec is None:
            return False
        self.fanout.add(rec, self.commands)
        self.recorder = rec
        self.watch_recording()
        stats = rec.recording_stats()
        log.info("recording into %s", stats.directory if stats else directory)
        return True

    def watch_recording(self) -> None:
        """Let outputs that show the recording (the status page) follow the running one."""
        rec = self.recorder
        if rec is None:
            return
        self.fanout.each(lambda o: o.watch_recording(rec.recording_stats), "watch_recording")

    def stop_recording(self) -> None:
        if self.recorder is None:
            raise CommandFailedError(Failure.WRONG_STATE, "not recording")
        self.fanout.remove(self.recorder)
        self.recorder = None
        log.info("recording stopped")
