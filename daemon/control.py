"""The control side: commands from the outputs (Modbus holding registers, the status page)
and recording control. Applied by the loop between frames, on its thread.

Holds the operator's state the loop reads: ``paused``, ``desired`` (s* per target) and the
calibration ``profile`` in use.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any

from daemon import commands as cmd
from daemon.errors import SonotrackError
from daemon.features import SERVO_FIELDS
from daemon.outputs import Fanout, Output, build_section, recording_driver

if TYPE_CHECKING:
    from daemon.config import SettingsBase as Settings

log = logging.getLogger("sonotrack.service")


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
        #: told every command applied (``daemon.journal.Journal``: the recording's journal)
        self.journal: Any = None

    def handle(self, image: Any) -> None:
        """Apply every queued command (``image``: the last good frame's, for acquisitions);
        a command that cannot be applied is refused with one WARNING."""
        for c in self.commands.drain():
            try:
                self.apply(c, image)
            except (SonotrackError, ValueError, TypeError) as err:
                log.warning("command %s refused: %s", type(c).__name__, err)
                continue
            if self.journal is not None:
                self.journal.command(c)

    def apply(self, c: cmd.Command, image: Any) -> None:
        if isinstance(c, cmd.AcquireSeed | cmd.AcquireEllipse | cmd.Release):
            self._target_command(c, image)
        elif isinstance(c, cmd.SelectProfile):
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
            self.start_recording(c.directory)
        elif isinstance(c, cmd.StopRecording):
            self.stop_recording()
        else:
            raise ValueError(f"unknown command {c!r}")

    def _target_command(self, c: cmd.Command, image: Any) -> None:
        if isinstance(c, cmd.AcquireSeed):
            if image is None:
                raise ValueError("no frame yet to acquire on")
            if self.acquisitions is not None:  # the loop adopts the result when it is ready
                job = self.pipeline.seed_job(image, (c.x_px, c.y_px), c.target_id)
                self.acquisitions.submit(job, "seed")
                return
            r = self.pipeline.acquire_seed(image, c.x_px, c.y_px, c.target_id)
            log.info("acquire at (%.1f, %.1f) px: target %d %s", c.x_px, c.y_px, r.target_id,
                     r.reason or r.status)
        elif isinstance(c, cmd.AcquireEllipse):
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

    # ------------------------------------------------------------------ recording
    def start_recording(self, directory: str | None) -> None:
        if self.recorder is not None:
            raise ValueError("already recording")
        driver = recording_driver()
        if driver is None:
            log.warning("recording not available: no recording output is registered")
            return
        rec = build_section(driver, self.settings, record_dir=directory)
        if rec is None:
            return
        self.fanout.add(rec, self.commands)
        self.recorder = rec
        self.watch_recording()
        stats = rec.recording_stats()
        log.info("recording into %s", stats.directory if stats else directory)

    def watch_recording(self) -> None:
        """Let outputs that show the recording (the status page) follow the running one."""
        rec = self.recorder
        if rec is None:
            return
        self.fanout.each(lambda o: o.watch_recording(rec.recording_stats), "watch_recording")

    def stop_recording(self) -> None:
        if self.recorder is None:
            raise ValueError("not recording")
        self.fanout.remove(self.recorder)
        self.recorder = None
        log.info("recording stopped")
