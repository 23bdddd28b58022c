"""``sonotrackd run``: the real-time loop between the frame source and the outputs.

One iteration per frame: take the newest frame from the capture slot (waiting at most a little
more than one period), handle queued commands, track with the tracker budget, build the
FeatureVector, hand it to every output (never blocking), append it to the feature log, and
account for the deadline. When no frame comes the loop still ticks: the heartbeat keeps
counting, and once the data is older than ``loop.stale_periods`` periods every output is told
"not valid" (see ``daemon.watchdog`` for the definitions of latency, misses and staleness).

Auto-acquisition (``loop.auto_acquire``, when no target is tracked) runs in a worker thread so
the loop keeps its deadline while the (slow) search runs; the loop does not touch the tracker
until it is done. With a source read as fast as possible (no clock to keep) it runs in the loop
on the frame at hand. Operator acquisitions (commands) run in the loop, between frames.

Signals: SIGTERM/SIGINT stop the loop (exit 0 within a second); SIGHUP reloads the
configuration file: a file that fails validation is refused with one log line and the running
configuration stays (the ERROR bit and ``CONFIG_RELOAD_FAILED`` stay up until a good reload).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

from daemon import __version__
from daemon import commands as cmd
from daemon.capture import CaptureThread, LatestFrameSlot, SourceState
from daemon.config import (
    REPO_DEFAULT_PATH,
    CalibrationProfile,
    Settings,
    load_settings,
    settings_checksum,
)
from daemon.errors import ConfigError, OutputError, SonotrackError, SourceError
from daemon.featurelog import FeatureLog
from daemon.features import (
    SERVO_FIELDS,
    ErrorCode,
    FeatureVector,
    StatusFlags,
    TargetFeatures,
    TargetStatus,
)
from daemon.frames import Frame, FrameSource
from daemon.logsetup import set_level, setup_logging
from daemon.notify import Notifier, watchdog_interval_s
from daemon.outputs import Fanout, Output, build_outputs, build_recorder, identity
from daemon.watchdog import DeadlineWatchdog

log = logging.getLogger("sonotrack.service")

#: seconds between two background auto-acquisition attempts
AUTO_ACQUIRE_INTERVAL_S = 0.5
#: seconds between STATUS= updates / INFO summaries
STATUS_INTERVAL_S = 1.0
SUMMARY_INTERVAL_S = 60.0
#: default recording folder when StartRecording names none and record.directory is empty
DEFAULT_RECORD_DIR = "out/record"
#: capture read timeout: bounds how long stopping the capture thread can take
CAPTURE_READ_TIMEOUT_S = 0.1
#: kept free before the deadline for building and handing over the vector
PUBLISH_MARGIN_S = 0.003
#: the least budget a late frame still gets (the tracker needs a few iterations)
MIN_BUDGET_S = 0.002
#: at most one "frame not valid" line this often (a damaged source must not flood the journal)
BAD_FRAME_LOG_INTERVAL_S = 10.0


# --------------------------------------------------------------------------- sources
def build_source(
    settings: Settings, origin: str | Path | None = None
) -> tuple[FrameSource, dict[str, Any]]:
    """The configured frame source and the capture-thread options that suit it.

    A source the configuration names wrongly (unknown phantom sequence, missing video file)
    is a ConfigError naming ``origin`` (the configuration file), the key and the value."""
    src = settings.source
    where = f"{origin}: " if origin is not None else ""
    opts: dict[str, Any] = {"read_timeout_s": CAPTURE_READ_TIMEOUT_S}
    if src.kind == "phantom":
        from daemon.drivers.phantom import PhantomSource

        p = src.phantom
        try:
            source: FrameSource = PhantomSource(
                p.sequence, seed=p.seed, loop=p.loop, realtime=p.realtime, fps=settings.loop.fps
            )
        except SourceError as err:
            raise ConfigError(f"{where}source.phantom.sequence = {p.sequence!r}: {err}") from None
        opts["lossless"] = not p.realtime
    elif src.kind == "video":
        from daemon.drivers.video import VideoSource

        v = src.video
        if not Path(v.path).exists():
            raise ConfigError(f"{where}source.video.path = {v.path!r}: no such file or folder")
        source = VideoSource(v.path, realtime=v.realtime, loop=v.loop)
        opts["lossless"] = not v.realtime
    else:
        from daemon.drivers.v4l2 import V4l2Source

        c = src.v4l2
        source = V4l2Source(c)
        opts["backoff_min_s"] = c.reopen_backoff_min_s
        opts["backoff_max_s"] = c.reopen_backoff_max_s
    return source, opts


def calibration_loaded(settings: Settings, profile: str) -> bool:
    """True when the active profile is a configured one, not the built-in placeholder."""
    prof = settings.calibration.profiles.get(profile)
    return prof is not None and prof != CalibrationProfile()


def _yield_to_the_loop() -> None:
    """Lower the calling (worker) thread below the loop: under SCHED_RR/FIFO one step of
    real-time priority (or normal scheduling), otherwise a higher nice value. Best effort."""
    try:
        policy = os.sched_getscheduler(0)  # Linux: 0 is the calling thread
        if policy in (os.SCHED_RR, os.SCHED_FIFO):
            prio = os.sched_getparam(0).sched_priority
            if prio > 1:
                os.sched_setscheduler(0, policy, os.sched_param(prio - 1))
            else:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        else:
            tid = threading.get_native_id()
            os.setpriority(os.PRIO_PROCESS, tid, min(os.getpriority(os.PRIO_PROCESS, tid) + 5, 19))
    except (OSError, AttributeError):
        pass


def _invalid(targets: tuple[TargetFeatures, ...], reason: str) -> tuple[TargetFeatures, ...]:
    return tuple(
        dataclasses.replace(t, valid=False, reason=reason) if t.valid else t for t in targets
    )


# --------------------------------------------------------------------------- the service
class Service:
    """The daemon's wiring and its real-time loop. Build, ``start()``, ``run()``, ``close()``.

    ``pipeline``, ``source``, ``outputs`` and ``notifier`` can be given (tests wrap the real
    ones); by default they are built from ``settings``.
    """

    def __init__(
        self,
        settings: Settings,
        *,
        config_path: str | Path | None = None,
        pipeline: Any = None,
        source: FrameSource | None = None,
        capture_options: dict[str, Any] | None = None,
        outputs: list[Output] | None = None,
        notifier: Notifier | None = None,
        record_dir: str | None = None,
    ) -> None:
        self.settings = settings
        self.config_path = Path(config_path) if config_path is not None else None
        if pipeline is None:
            from daemon.tracking import TrackingPipeline

            pipeline = TrackingPipeline(settings)
        self.pipeline = pipeline
        if source is None:
            source, opts = build_source(settings, self.config_path)
            capture_options = {**opts, **(capture_options or {})}
        self.source = source
        self.capture_options = capture_options or {"read_timeout_s": CAPTURE_READ_TIMEOUT_S}
        self.slot = LatestFrameSlot()
        self.capture = CaptureThread(source, self.slot, **self.capture_options)
        self.fanout = Fanout(build_outputs(settings) if outputs is None else outputs)
        self.notifier = notifier if notifier is not None else Notifier()
        self.commands = cmd.CommandQueue()
        self.feature_log: FeatureLog | None = (
            FeatureLog(settings.feature_log) if settings.feature_log.enabled else None
        )
        self._record_dir = record_dir
        self.recorder: Output | None = None

        now = time.monotonic()
        self.watchdog = DeadlineWatchdog(
            self.period_s, settings.loop.stale_periods, watchdog_interval_s(), now
        )
        self.heartbeat = 0
        self.paused = False
        self.ready = False
        self.profile = getattr(pipeline, "profile", settings.calibration.active)
        self.desired: dict[int, dict[str, float]] = {}
        self.reload_failed = False
        self.last_fv: FeatureVector | None = None
        self._last_frame: Frame | None = None  # last good frame (acquire commands use its image)
        self._dropped_before = 0  # drops of sources replaced by a reload
        self._stop = threading.Event()
        self._reload = threading.Event()
        self._auto: threading.Thread | None = None
        self._auto_next_s = 0.0
        self._next_status_s = now
        self._next_summary_s = now + SUMMARY_INTERVAL_S
        self._was_stale = True
        self._logged_flags: StatusFlags | None = None
        self._started = False
        self._bad_quiet_until_s = 0.0
        self._bad_unlogged = 0

    # ------------------------------------------------------------------ derived
    @property
    def period_s(self) -> float:
        return 1.0 / self.settings.loop.fps

    @property
    def budget_s(self) -> float:
        return self.settings.loop.budget_ms / 1000.0

    @property
    def dropped_frames(self) -> int:
        """Frames lost between source and loop: replaced in the slot, plus those the source
        skipped itself (gaps in ``seq`` seen by the capture thread), over every source so far."""
        return self._dropped_before + self.slot.dropped + self.capture.source_gaps

    # ------------------------------------------------------------------ life
    def start(self) -> None:
        """Open the feature log, start the outputs and the capture thread."""
        log.info(
            "sonotrack %s starting: source %s, %g fps, tracker budget %g ms, config %s "
            "(checksum %08x)",
            __version__, getattr(self.source, "name", "?"), self.settings.loop.fps,
            self.settings.loop.budget_ms, self.config_path or "<built-in default>",
            settings_checksum(self.settings),
        )
        if self.feature_log is not None:
            self.feature_log.start()
            self.feature_log.append_event(
                "start", version=__version__, config=str(self.config_path or ""),
                config_checksum=settings_checksum(self.settings),
            )
        self.fanout.start(self.commands)
        self._started = True
        if self._record_dir:
            self._start_recording(self._record_dir)
        self.notifier.status("starting: waiting for the first frame")
        self.capture.start()

    def request_stop(self) -> None:
        self._stop.set()
        self.slot.wake()

    def request_reload(self) -> None:
        self._reload.set()
        self.slot.wake()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def run(self, max_ticks: int | None = None) -> None:
        """The loop; returns after ``request_stop`` (or ``max_ticks`` iterations)."""
        ticks = 0
        while not self._stop.is_set():
            if self._reload.is_set():
                self._reload.clear()
                self.reload()
            self.tick()
            ticks += 1
            if max_ticks is not None and ticks >= max_ticks:
                break

    def close(self) -> None:
        """Stop everything, in order: notify, capture, worker, outputs, feature log."""
        self.notifier.stopping()
        self._stop.set()
        if not self.capture.stop(1.0):
            log.warning("capture thread did not stop within 1 s")
        if self._auto is not None:
            self._auto.join(1.0)
        if self._started:
            self.fanout.stop()
        if self.feature_log is not None:
            self.feature_log.append_event(
                "stop", frames=self.watchdog.frames, deadline_misses=self.watchdog.deadline_misses,
                dropped_frames=self.dropped_frames, heartbeat=self.heartbeat,
            )
            self.feature_log.close()
        self.notifier.close()
        if self._started:  # a start that failed says why itself (the CLI's error line)
            log.info(
                "stopped after %d frames: %d deadline misses, %d dropped frames",
                self.watchdog.frames, self.watchdog.deadline_misses, self.dropped_frames,
            )

    # ------------------------------------------------------------------ one iteration
    def tick(self) -> FeatureVector | None:
        """Wait for a frame (at most ~1.25 periods), process it or publish a heartbeat."""
        frame = self.slot.take(self.period_s * 1.25)
        if self._stop.is_set():
            return None
        t_start_s = time.monotonic()
        self._handle_commands()
        fv = self._process(frame, t_start_s) if frame is not None else self._heartbeat()
        self._housekeeping(time.monotonic())
        return fv

    def _process(self, frame: Frame, t_start_s: float) -> FeatureVector:
        bad = str(frame.meta.get("bad", "")) if frame.meta else ""
        targets: tuple[TargetFeatures, ...] = ()
        if bad:
            pass
        elif self.paused:
            targets = self._idle_targets()
        elif self._auto_busy():
            pass  # no target yet: the worker is searching for one
        else:
            self._maybe_auto_acquire(frame, t_start_s)
            if not self._auto_busy():
                try:
                    targets = tuple(self.pipeline.process(frame, self._budget_for(frame)))
                except SonotrackError as err:  # the pipeline promises not to; fail safe anyway
                    bad = str(err)
                except (ValueError, TypeError) as err:
                    bad = f"{type(err).__name__}: {err}"
                    log.debug("tracking failed", exc_info=True)
        if not bad:
            self._last_frame = frame
        t_publish_s = time.monotonic()
        timing = self.watchdog.frame_done(frame.t_capture_s, t_start_s, t_publish_s)
        stale = timing.latency_ms > self.watchdog.stale_after_s * 1e3
        fv = self._vector(
            seq=frame.seq, t_capture_s=frame.t_capture_s, t_publish_s=t_publish_s,
            proc_ms=timing.proc_ms, latency_ms=timing.latency_ms, targets=targets,
            stale=stale, bad=bad,
        )
        if bad:
            self._log_bad_frame(frame.seq, bad, t_publish_s)
        self._publish(fv, None if bad else frame, logged=True)
        if not self.ready and not bad:
            self.ready = True
            self.notifier.ready(self._status_text(t_publish_s))
            log.info("ready: first frame processed (latency %.1f ms)", timing.latency_ms)
        return fv

    def _log_bad_frame(self, seq: int, why: str, now_s: float) -> None:
        """One line per ``BAD_FRAME_LOG_INTERVAL_S``; the others are counted in the next."""
        if now_s < self._bad_quiet_until_s:
            self._bad_unlogged += 1
            return
        more = (f" ({self._bad_unlogged} more bad frames since the last report)"
                if self._bad_unlogged else "")
        log.warning("frame %d not valid: %s%s", seq, why, more)
        self._bad_unlogged = 0
        self._bad_quiet_until_s = now_s + BAD_FRAME_LOG_INTERVAL_S

    def _budget_for(self, frame: Frame) -> float:
        """The tracker budget, shortened for a frame that already waited, so that its result
        still comes out within one period of its capture."""
        age_s = time.monotonic() - frame.t_capture_s
        remaining_s = self.period_s - age_s - PUBLISH_MARGIN_S
        return max(min(self.budget_s, remaining_s), MIN_BUDGET_S)

    def _heartbeat(self) -> FeatureVector:
        now = time.monotonic()
        last = self.last_fv
        stale = self.watchdog.is_stale(now)
        targets = last.targets if last is not None else ()
        t_capture_s = last.t_capture_s if last is not None else now
        fv = self._vector(
            seq=last.seq if last is not None else 0, t_capture_s=t_capture_s, t_publish_s=now,
            proc_ms=0.0, latency_ms=(now - t_capture_s) * 1e3 if last is not None else 0.0,
            targets=targets, stale=stale, bad="",
        )
        self._publish(fv, None, logged=False)
        return fv

    def _vector(
        self, *, seq: int, t_capture_s: float, t_publish_s: float, proc_ms: float,
        latency_ms: float, targets: tuple[TargetFeatures, ...], stale: bool, bad: str,
    ) -> FeatureVector:
        state = self.capture.state
        flags = StatusFlags.RUNNING
        source_ok = state == SourceState.OK and not stale
        if source_ok:
            flags |= StatusFlags.SOURCE_OK
        if stale:
            flags |= StatusFlags.DATA_STALE
        if any(t.status in (TargetStatus.TRACKING, TargetStatus.ACQUIRING) for t in targets):
            flags |= StatusFlags.TARGET_ACQUIRED
        if any(t.status == TargetStatus.LOST for t in targets):
            flags |= StatusFlags.TRACKING_LOST
        if self.paused:
            flags |= StatusFlags.PAUSED
        if calibration_loaded(self.settings, self.profile):
            flags |= StatusFlags.CALIBRATION_LOADED
        if self.watchdog.missed_recently(t_publish_s):
            flags |= StatusFlags.DEADLINE_MISSED
        if not source_ok or self.paused or bad:
            why = "paused" if self.paused else ("bad frame" if bad else
                                                 "stale" if stale else str(state))
            targets = _invalid(targets, why)
        if any(t.valid for t in targets):
            flags |= StatusFlags.FEATURES_VALID
        error = ErrorCode.NONE
        if state == SourceState.LOST:
            error = ErrorCode.SOURCE_LOST
        elif bad:
            error = ErrorCode.BAD_FRAME
        elif self.reload_failed:
            error = ErrorCode.CONFIG_RELOAD_FAILED
        elif self.fanout.failing:
            error = ErrorCode.OUTPUT_FAILED
        if error != ErrorCode.NONE:
            flags |= StatusFlags.ERROR
        self.heartbeat += 1
        return FeatureVector(
            seq=seq,
            heartbeat=self.heartbeat,
            t_capture_s=t_capture_s,
            t_publish_s=t_publish_s,
            wall_time_s=time.time(),
            flags=flags,
            error_code=error,
            proc_ms=proc_ms,
            latency_ms=latency_ms,
            dropped_frames=self.dropped_frames,
            deadline_misses=self.watchdog.deadline_misses,
            profile=self.profile,
            targets=targets,
            desired={k: dict(v) for k, v in self.desired.items()},
        )

    def _publish(self, fv: FeatureVector, frame: Frame | None, logged: bool) -> None:
        self.fanout.publish(fv, frame)
        self.last_fv = fv
        # the log keeps every processed frame, and heartbeats only where the state changed
        if self.feature_log is not None and (logged or fv.flags != self._logged_flags):
            self.feature_log.append(fv)
            self._logged_flags = fv.flags
        stale = bool(fv.flags & StatusFlags.DATA_STALE)
        if stale != self._was_stale:
            if stale:
                log.warning("data stale: no frame for %d periods; outputs not valid (%s)",
                            self.watchdog.stale_periods, self.capture.state)
            else:
                log.info("frames flowing")
            self._was_stale = stale

    def _idle_targets(self) -> tuple[TargetFeatures, ...]:
        return tuple(
            TargetFeatures(tid, TargetStatus.IDLE, False, reason="not tracked")
            for tid in list(getattr(self.pipeline, "targets", []))
        )

    # ------------------------------------------------------------------ auto-acquisition
    def _auto_busy(self) -> bool:
        if self._auto is not None and not self._auto.is_alive():
            self._auto = None
        return self._auto is not None

    def _maybe_auto_acquire(self, frame: Frame, now_s: float) -> None:
        if not self.settings.loop.auto_acquire or now_s < self._auto_next_s:
            return
        if list(getattr(self.pipeline, "targets", [])):
            return
        self._auto_next_s = now_s + AUTO_ACQUIRE_INTERVAL_S
        image = frame.image
        if self.capture.lossless:  # no clock to keep: acquire on this very frame
            self._auto_acquire(image)
            return
        self._auto = threading.Thread(
            target=self._auto_acquire, args=(image,), name="auto-acquire", daemon=True
        )
        self._auto.start()

    def _auto_acquire(self, image: Any) -> None:
        _yield_to_the_loop()
        try:
            found = self.pipeline.auto_acquire(image)
        except (SonotrackError, ValueError) as err:
            log.warning("auto-acquisition failed: %s", err)
            return
        if found is not None:
            log.info("target %d acquired automatically", found.target_id)

    # ------------------------------------------------------------------ commands
    def _handle_commands(self) -> None:
        if self._auto_busy():
            return  # the tracker is busy acquiring; commands wait for the next frame
        for c in self.commands.drain():
            try:
                self._apply(c)
            except (SonotrackError, ValueError, TypeError) as err:
                log.warning("command %s refused: %s", type(c).__name__, err)

    def _apply(self, c: cmd.Command) -> None:
        image = self._last_frame.image if self._last_frame is not None else None
        if isinstance(c, cmd.AcquireSeed):
            if image is None:
                raise ValueError("no frame yet to acquire on")
            r = self.pipeline.acquire_seed(image, c.x_px, c.y_px, c.target_id)
            log.info("acquire at (%.1f, %.1f) px: target %d %s", c.x_px, c.y_px, r.target_id,
                     r.reason or r.status)
        elif isinstance(c, cmd.AcquireEllipse):
            r = self.pipeline.acquire_ellipse(
                image, c.cx_px, c.cy_px, c.a_px, c.b_px, c.theta_deg, c.target_id
            )
            log.info("acquire ellipse at (%.1f, %.1f) px: target %d %s", c.cx_px, c.cy_px,
                     r.target_id, r.reason or r.status)
        elif isinstance(c, cmd.Release):
            self.pipeline.release(c.target_id)
            log.info("released %s", "all targets" if c.target_id is None else
                     f"target {c.target_id}")
        elif isinstance(c, cmd.SelectProfile):
            self.pipeline.select_profile(c.name)
            self.profile = c.name
            log.info("calibration profile %r selected", c.name)
        elif isinstance(c, cmd.SetDesired):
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
        elif isinstance(c, cmd.Pause):
            self.paused = True
            log.info("paused: tracking suspended, outputs not valid")
        elif isinstance(c, cmd.Resume):
            self.paused = False
            log.info("resumed")
        elif isinstance(c, cmd.StartRecording):
            self._start_recording(c.directory)
        elif isinstance(c, cmd.StopRecording):
            self._stop_recording()
        else:
            raise ValueError(f"unknown command {c!r}")

    def _start_recording(self, directory: str | None) -> None:
        if self.recorder is not None:
            raise ValueError("already recording")
        where = directory or self.settings.record.directory or DEFAULT_RECORD_DIR
        rec = build_recorder(self.settings, where)
        if rec is None:
            return
        self.fanout.add(rec, self.commands)
        self.recorder = rec
        self._watch_recording()
        log.info("recording into %s", where)

    def _watch_recording(self) -> None:
        """Let outputs that show the recording (the status page) follow the running one."""
        stats = getattr(self.recorder, "stats", None)
        if not callable(stats):
            return
        for out in self.fanout.outputs:
            watch = getattr(out, "watch_recording", None)
            if callable(watch):
                watch(stats)

    def _stop_recording(self) -> None:
        if self.recorder is None:
            raise ValueError("not recording")
        self.fanout.remove(self.recorder)
        self.recorder = None
        log.info("recording stopped")

    # ------------------------------------------------------------------ status, watchdog
    def _housekeeping(self, now_s: float) -> None:
        if self.watchdog.should_pet(now_s):
            self.notifier.watchdog()
        if now_s >= self._next_status_s:
            self._next_status_s = now_s + STATUS_INTERVAL_S
            self.notifier.status(self._status_text(now_s))
        if now_s >= self._next_summary_s:
            self._next_summary_s = now_s + SUMMARY_INTERVAL_S
            log.info("running: %s; %d frames, %d deadline misses, %d dropped",
                     self._status_text(now_s), self.watchdog.frames,
                     self.watchdog.deadline_misses, self.dropped_frames)

    def _status_text(self, now_s: float) -> str:
        rate = self.watchdog.rate_fps(now_s)
        lat = self.watchdog.recent_latency_ms(now_s)
        fv = self.last_fv
        if fv is None or not fv.targets:
            targets = "no target"
        else:
            targets = ", ".join(
                f"target {t.target_id} {t.status}{'' if t.valid else ' (not valid)'}"
                for t in fv.targets
            )
        parts = [f"{rate:.1f} fps", f"latency {lat:.1f} ms" if lat is not None else "no frames"]
        parts.append(targets)
        state = self.capture.state
        if state != SourceState.OK:
            parts.append(f"{state}: {self.capture.error}" if self.capture.error else str(state))
        if self.paused:
            parts.append("paused")
        if self.reload_failed:
            parts.append("config reload refused")
        return "; ".join(parts)

    # ------------------------------------------------------------------ reload (SIGHUP)
    def reload(self) -> bool:
        """Re-read the configuration file; refuse a bad one (one line), keep the old one."""
        self.notifier.reloading()
        try:
            ok = self._reload_from(self.config_path)
        finally:
            self.notifier.ready(self._status_text(time.monotonic()))
        return ok

    def _reload_from(self, path: Path | None) -> bool:
        old = self.settings
        try:
            new = load_settings(path)
            source_change = new.source != old.source or new.loop.fps != old.loop.fps
            new_source = build_source(new, path) if source_change else None
            self.pipeline.reconfigure(new)
        except SonotrackError as err:
            self._refuse(err)
            return False
        if new.calibration.active != old.calibration.active:
            self.pipeline.select_profile(new.calibration.active)
        self.profile = getattr(self.pipeline, "profile", new.calibration.active)
        self.settings = new
        set_level(new.logging.level)
        self.watchdog.reconfigure(self.period_s, new.loop.stale_periods)
        # parts that could not take the new settings: the reload counts as failed (ERROR bit,
        # CONFIG_RELOAD_FAILED) until a good one, and the settings say what really runs
        missed: list[str] = []
        if new.feature_log != old.feature_log and not self._restart_feature_log(new):
            missed.append("feature log (not writing)")
        if new_source is not None:
            self._restart_source(*new_source)
        if (new.modbus, new.serial, new.http) != (old.modbus, old.serial, old.http):
            if not self._restart_outputs(new, old):
                new = new.model_copy(
                    update={"modbus": old.modbus, "serial": old.serial, "http": old.http}
                )
                self.settings = new
                missed.append("outputs (they keep the old modbus, serial and http settings)")
                self._set_identity(new)
        else:  # outputs that publish the configuration checksum learn the new one
            self._set_identity(new)
        self.reload_failed = bool(missed)
        checksum = settings_checksum(new)
        if missed:
            log.error("configuration reloaded from %s except the %s (checksum %08x, profile %r)",
                      path or "<built-in default>", " and the ".join(missed), checksum,
                      self.profile)
        else:
            log.info("configuration reloaded from %s (checksum %08x, profile %r)",
                     path or "<built-in default>", checksum, self.profile)
        if self.feature_log is not None:
            self.feature_log.append_event("reload", config=str(path or ""),
                                          config_checksum=checksum, profile=self.profile)
        return True

    def _refuse(self, err: Exception) -> None:
        self.reload_failed = True
        log.error("configuration reload refused, the running configuration stays: %s", err)
        if self.feature_log is not None:
            self.feature_log.append_event("reload_refused", error=str(err))

    def _set_identity(self, settings: Settings) -> None:
        for out in self.fanout.outputs:
            set_identity = getattr(out, "set_identity", None)
            if callable(set_identity):
                set_identity(identity(settings))

    def _restart_feature_log(self, new: Settings) -> bool:
        """False when the new feature log could not be opened (then none is written)."""
        if self.feature_log is not None:
            self.feature_log.close()
            self.feature_log = None
        if new.feature_log.enabled:
            fl = FeatureLog(new.feature_log)
            try:
                fl.start()
            except OutputError as err:
                log.error("feature log not restarted: %s", err)
                return False
            self.feature_log = fl
        return True

    def _restart_source(self, source: FrameSource, opts: dict[str, Any]) -> None:
        self.capture.stop(1.0)
        self._dropped_before = self.dropped_frames
        self.source = source
        self.capture_options = opts
        self.slot = LatestFrameSlot()
        self.capture = CaptureThread(source, self.slot, **opts)
        self.capture.start()
        log.info("source changed to %s", getattr(source, "name", "?"))

    def _restart_outputs(self, new: Settings, old: Settings) -> bool:
        """False when the new outputs could not start (the old ones run again, if they can)."""
        ok = True
        keep = [self.recorder] if self.recorder is not None else []
        for out in list(self.fanout.outputs):
            if out not in keep:
                self.fanout.remove(out)
        try:
            fresh = Fanout(build_outputs(new))
            fresh.start(self.commands)
        except OutputError as err:
            log.error("outputs not restarted with the new settings (%s); restoring the old", err)
            ok = False
            fresh = Fanout(build_outputs(old))
            try:
                fresh.start(self.commands)
            except OutputError as err2:
                log.error("old outputs could not be restored either: %s", err2)
                fresh = Fanout()
        fresh.outputs.extend(keep)
        self.fanout = fresh
        self._watch_recording()
        return ok


# --------------------------------------------------------------------------- CLI
def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", metavar="FILE",
        help=f"configuration file (TOML); default: {REPO_DEFAULT_PATH}",
    )
    parser.add_argument(
        "--record", metavar="DIR", help="record the frames and features into DIR from the start"
    )


def run(args: argparse.Namespace) -> int:
    path = Path(args.config) if args.config else (
        REPO_DEFAULT_PATH if REPO_DEFAULT_PATH.exists() else None
    )
    settings = load_settings(path)
    setup_logging(settings.logging.level)
    service = Service(settings, config_path=path, record_dir=args.record)

    def on_stop(signum: int, _frame: Any) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        service.request_stop()

    def on_hup(_signum: int, _frame: Any) -> None:
        service.request_reload()

    previous = {
        s: signal.signal(s, h)
        for s, h in ((signal.SIGTERM, on_stop), (signal.SIGINT, on_stop), (signal.SIGHUP, on_hup))
    }
    try:
        service.start()
        service.run()
    finally:
        service.close()
        for s, h in previous.items():
            signal.signal(s, h)
    return 0
