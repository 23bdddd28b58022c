"""The real-time loop: take the newest frame, track it, publish the FeatureVector.

One ``tick`` per frame: take the newest frame from the feed (waiting at most a little more
than one period), apply queued commands, track within the tracker budget, derive the status
(``daemon.status``), hand the vector to every output (never blocking), and account for the
deadline. When no frame comes the loop still ticks: the heartbeat keeps counting, and once the
data is older than ``loop.stale_periods`` periods every output is told "not valid" (see
``daemon.watchdog`` for latency, misses and staleness).

What the tick keeps off its own path: acquisition jobs submitted in it go to the worker after
the publish (``Acquisitions.hold``); the daemon freezes its start-up heap before the first
frame (``settle_heap``, from ``Service.start``), so the cyclic collector's gen-2 passes skip it.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import time
from typing import TYPE_CHECKING, Any

from daemon.acquirer import Acquisitions
from daemon.autoacquire import AutoAcquirer
from daemon.config import CalibrationProfile
from daemon.control import Control
from daemon.errors import SonotrackError
from daemon.features import FeatureVector, StatusFlags, TargetFeatures, TargetStatus
from daemon.feed import Feed
from daemon.frames import Frame
from daemon.initialtargets import InitialTargets
from daemon.journal import Journal
from daemon.notify import Notifier
from daemon.outputs import Fanout
from daemon.servo import ServoLaw
from daemon.sources import simulated
from daemon.status import LoopStatus, derive, invalid, status_text
from daemon.targetlog import TargetLog
from daemon.watchdog import DeadlineWatchdog

if TYPE_CHECKING:
    from daemon.config import SettingsBase as Settings

log = logging.getLogger("sonotrack.service")

#: kept free before the deadline for building and handing over the vector
PUBLISH_MARGIN_S = 0.003
#: the least budget a late frame still gets (the tracker needs a few iterations)
MIN_BUDGET_S = 0.002
#: seconds between STATUS= updates / INFO summaries
STATUS_INTERVAL_S = 1.0
SUMMARY_INTERVAL_S = 60.0
#: at most one "frame not valid" line this often (a damaged source must not flood the journal)
BAD_FRAME_LOG_INTERVAL_S = 10.0
#: a tick without a frame waits this many periods at most (the heartbeat's cadence)
HEARTBEAT_PERIODS = 1.25
#: the wait for a frame ends this long after the data's expiry, so the not-valid heartbeat
#: goes out at once (the condition variable's timeout is precise to well under a millisecond)
EXPIRY_SLACK_S = 0.0005


def settle_heap() -> int:
    """Collect once, then move every object alive into the collector's permanent generation
    (``gc.freeze``): the start-up heap (modules, settings, the tracker's tables) is never
    scanned again, so the loop's gen-2 collections walk only what came later (a soak's trace:
    one gen-2 collection of the unfrozen heap took 28 ms of the loop's CPU, 108 ms of wall
    time on a busy core). The collection itself is long (30-40 ms of CPU): it runs before the
    first frame, never between two publications. Returns the number of objects frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def calibration_loaded(settings: Settings, profile: str) -> bool:
    """True when the active profile is a configured one, not the built-in placeholder."""
    prof = settings.calibration.profiles.get(profile)
    return prof is not None and prof != CalibrationProfile()


class RealTimeLoop:
    """frame -> track -> publish. The parts it works with are handed to it."""

    def __init__(self, settings: Settings, pipeline: Any, feed: Feed, fanout: Fanout,
                 control: Control, watchdog: DeadlineWatchdog, notifier: Notifier,
                 acquisitions: Acquisitions | None = None) -> None:
        self.settings = settings
        self.pipeline = pipeline
        self.feed = feed
        self.fanout = fanout
        self.control = control
        self.watchdog = watchdog
        self.notifier = notifier
        self.acquisitions = acquisitions if acquisitions is not None else Acquisitions(pipeline)
        if control.acquisitions is None:
            control.acquisitions = self.acquisitions
        self.auto = AutoAcquirer(pipeline, self.acquisitions)
        self.target_log = TargetLog()  # a line when a target is lost and tracked again
        self.journal = Journal(control)  # what a replay of a recording needs to know
        control.journal = self.journal
        self.acquisitions.on_event = self.auto.on_event = self.journal.note
        self.initial = InitialTargets(list(settings.tracking.initial_targets), pipeline,
                                      self.acquisitions, self.journal)
        self._auto_targets(settings)
        self.auto.enabled = settings.loop.auto_acquire
        self.simulated = simulated(settings)  # the source driver's own declaration
        self.servo = ServoLaw(settings.servo, 1.0 / settings.loop.fps)
        control.servo = self.servo  # SetServo switches it
        self.reload_failed = False
        #: hold acquisition jobs submitted in a tick until its vector is out (``Acquisitions
        #: .hold``); False only to measure the difference (bench/loop_stall.py)
        self.hold_jobs = True
        self.heartbeat = 0
        self.ready = False
        self.last_fv: FeatureVector | None = None
        self.last_frame: Frame | None = None  # last good frame (acquire commands use its image)
        self._was_stale = True
        now_s = time.monotonic()
        self._next_status_s = now_s
        self._next_summary_s = now_s + SUMMARY_INTERVAL_S
        self._bad_quiet_until_s = 0.0
        self._bad_unlogged = 0

    @property
    def period_s(self) -> float:
        return 1.0 / self.settings.loop.fps

    def reconfigure(self, settings: Settings) -> None:
        """New settings from the next tick. A heartbeat never repeats targets measured under
        the old ones (their mm values may use another calibration): they go not valid."""
        self.settings = settings
        self.auto.enabled = settings.loop.auto_acquire
        self._auto_targets(settings)
        self.simulated = simulated(settings)
        self.servo.reconfigure(settings.servo, 1.0 / settings.loop.fps)
        if self.last_fv is not None:
            self.last_fv = dataclasses.replace(
                self.last_fv, targets=invalid(self.last_fv.targets, "configuration reloaded"))

    # ------------------------------------------------------------------ one iteration
    def tick(self, stopping: Any = None) -> FeatureVector | None:
        """Wait for a frame (at most ~1.25 periods, or until the data's expiry if sooner),
        process it or publish a heartbeat; ``stopping()`` true after the wait: return at once.
        Between frames: adopt finished acquisitions, apply commands."""
        frame = self.feed.take(self.wait_s(time.monotonic()))
        if stopping is not None and stopping():
            return None
        t_start_s = time.monotonic()
        self.acquisitions.hold = self.hold_jobs  # jobs submitted now go out after the publish
        try:
            self.acquisitions.adopt_ready(t_start_s)
            image = self.last_frame.image if self.last_frame is not None else None
            self.control.handle(image)
            fv = self.process(frame, t_start_s) if frame is not None else self.heartbeat_tick()
        finally:
            self.acquisitions.hold = False
            self.acquisitions.flush()
        self.housekeeping(time.monotonic())
        return fv

    def wait_s(self, now_s: float) -> float:
        """How long to wait for a frame: the heartbeat's cadence, cut short to end just after
        the newest data expires (the not-valid heartbeat then goes out on time)."""
        wait = self.period_s * HEARTBEAT_PERIODS
        expiry = self.watchdog.expiry_s()
        if expiry is not None and not self._was_stale and expiry >= now_s - EXPIRY_SLACK_S:
            wait = min(wait, max(expiry - now_s, 0.0) + EXPIRY_SLACK_S)
        return wait

    def process(self, frame: Frame, t_start_s: float) -> FeatureVector:
        bad = str(frame.meta.get("bad", "")) if frame.meta else ""
        targets: tuple[TargetFeatures, ...] = ()
        if not bad:
            targets, bad = self._track(frame, t_start_s)
        if not bad:
            self.last_frame = frame
        t_publish_s = time.monotonic()
        timing = self.watchdog.frame_done(frame.t_capture_s, t_start_s, t_publish_s)
        stale = timing.latency_ms > self.watchdog.stale_after_s * 1e3
        fv = self.vector(frame.seq, frame.t_capture_s, t_publish_s, timing.proc_ms,
                         timing.latency_ms, targets, stale, bad)
        if bad:
            self._log_bad_frame(frame.seq, bad, t_publish_s)
        self.publish(fv, None if bad else frame, heartbeat=False)
        if not self.ready and not bad:
            self.ready = True
            self.notifier.ready(self.status_text(t_publish_s))
            log.info("ready: first frame processed (latency %.1f ms)", timing.latency_ms)
        return fv

    def _track(self, frame: Frame, t_start_s: float) -> tuple[tuple[TargetFeatures, ...], str]:
        """The targets of a good frame, or why the tracker could not give them."""
        if self.control.paused:
            return self._idle_targets(), ""
        in_loop = self.feed.lossless  # no clock to keep: acquire right here, reproducibly
        if self.initial.pending:
            self.initial.apply(frame.image)
        self.auto.maybe_start(frame.image, t_start_s, in_loop=in_loop)
        if self.auto.busy() and not list(getattr(self.pipeline, "targets", [])):
            self.journal.tick(False, not in_loop)
            return (), ""  # no target yet: the worker is searching for one
        self.journal.tick(True, not in_loop)
        if hasattr(self.pipeline, "defer_reacquire"):
            self.pipeline.defer_reacquire = not in_loop
        try:
            targets = tuple(self.pipeline.process(frame, self._budget_for(frame)))
            self.target_log.note(targets)
            if not in_loop:
                self.acquisitions.reacquire(frame.image)
            return targets, ""
        except SonotrackError as err:  # the pipeline promises not to; fail safe anyway
            return (), str(err)
        except (ValueError, TypeError) as err:
            log.debug("tracking failed", exc_info=True)
            return (), f"{type(err).__name__}: {err}"

    def heartbeat_tick(self) -> FeatureVector:
        now = time.monotonic()
        last = self.last_fv
        stale = self.watchdog.is_stale(now)
        targets = last.targets if last is not None else ()
        t_capture_s = last.t_capture_s if last is not None else now
        latency_ms = (now - t_capture_s) * 1e3 if last is not None else 0.0
        fv = self.vector(last.seq if last is not None else 0, t_capture_s, now, 0.0,
                         latency_ms, targets, stale, "")
        self.publish(fv, None, heartbeat=True)
        return fv

    def vector(self, seq: int, t_capture_s: float, t_publish_s: float, proc_ms: float,
               latency_ms: float, targets: tuple[TargetFeatures, ...], stale: bool,
               bad: str) -> FeatureVector:
        """The FeatureVector of this tick, with the status derived from the loop's state."""
        log_health = self.fanout.log_health()
        d = derive(targets, LoopStatus(
            source_state=self.feed.state, stale=stale, paused=self.control.paused, bad=bad,
            calibration_loaded=calibration_loaded(self.settings, self.control.profile),
            deadline_missed=self.watchdog.missed_recently(t_publish_s),
            deadline_failing=self.watchdog.deadlines_failing(t_publish_s),
            reload_failed=self.reload_failed, outputs_failing=self.fanout.failing,
            simulated=self.simulated, log_failed=log_health.failing,
        ))
        self.heartbeat += 1
        fv = FeatureVector(
            seq=seq, heartbeat=self.heartbeat, t_capture_s=t_capture_s, t_publish_s=t_publish_s,
            wall_time_s=time.time(), flags=d.flags, error_code=d.error, proc_ms=proc_ms,
            latency_ms=latency_ms, dropped_frames=self.feed.dropped_frames,
            deadline_misses=self.watchdog.deadline_misses,
            feature_log_lost_lines=log_health.lost_lines, profile=self.control.profile,
            targets=d.targets, desired={k: dict(v) for k, v in self.control.desired.items()},
            t_expiry_s=t_capture_s + self.watchdog.stale_after_s,  # outputs enforce it
        )
        # the servo command rides on the vector it was computed from (None: disabled)
        if not self.servo.enabled:
            return fv
        return dataclasses.replace(fv, flags=fv.flags | StatusFlags.SERVO_ACTIVE,
                                   servo=self.servo.step(fv))

    def publish(self, fv: FeatureVector, frame: Frame | None, heartbeat: bool) -> None:
        self.fanout.publish(fv, frame, heartbeat=heartbeat)
        actuate = getattr(self.feed.source, "actuate", None)  # a closed-loop simulator's robot
        if actuate is not None:  # takes the published vector as an output does
            actuate(fv)
        self.last_fv = fv
        stale = bool(fv.flags & StatusFlags.DATA_STALE)
        if stale != self._was_stale:
            if stale:
                log.warning("data stale: no frame for %d periods; outputs not valid (%s)",
                            self.watchdog.stale_periods, self.feed.state)
            else:
                log.info("frames flowing")
            self._was_stale = stale

    # ------------------------------------------------------------------ helpers
    def _auto_targets(self, settings: Settings) -> None:
        """Automatic acquisition looks for up to ``tracking.auto_targets`` targets."""
        self.auto.wanted = self.acquisitions.auto_targets = settings.tracking.auto_targets

    def _budget_for(self, frame: Frame) -> float:
        """The tracker budget, shortened for a frame that already waited, so that its result
        still comes out within one period of its capture."""
        age_s = time.monotonic() - frame.t_capture_s
        remaining_s = self.period_s - age_s - PUBLISH_MARGIN_S
        return max(min(self.settings.loop.budget_ms / 1000.0, remaining_s), MIN_BUDGET_S)

    def _idle_targets(self) -> tuple[TargetFeatures, ...]:
        return tuple(
            TargetFeatures(tid, TargetStatus.IDLE, False, reason="not tracked")
            for tid in list(getattr(self.pipeline, "targets", []))
        )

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

    def housekeeping(self, now_s: float) -> None:
        """Pet the systemd watchdog, refresh STATUS=, log a summary now and then."""
        if self.watchdog.should_pet(now_s):
            self.notifier.watchdog()
        if now_s >= self._next_status_s:
            self._next_status_s = now_s + STATUS_INTERVAL_S
            self.notifier.status(self.status_text(now_s))
        if now_s >= self._next_summary_s:
            self._next_summary_s = now_s + SUMMARY_INTERVAL_S
            log.info("running: %s; %d frames, %d deadline misses, %d dropped",
                     self.status_text(now_s), self.watchdog.frames,
                     self.watchdog.deadline_misses, self.feed.dropped_frames)

    def status_text(self, now_s: float) -> str:
        return status_text(self.watchdog.rate_fps(now_s), self.watchdog.recent_latency_ms(now_s),
                           self.last_fv, self.feed.state, self.feed.error, self.control.paused,
                           self.reload_failed)
