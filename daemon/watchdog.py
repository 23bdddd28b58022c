"""Deadline accounting, staleness and the decision to pet the systemd watchdog.

Definitions (the same in logs, FeatureVector, STATUS and the soak benchmark):

- processing time ``proc_ms``: from the moment the loop takes a frame to the moment its
  FeatureVector is handed to the outputs (commands, tracking, building the vector);
- latency ``latency_ms``: from the frame's capture (``Frame.t_capture_s``) to that hand-over;
- a deadline miss: a frame whose latency exceeds one frame period, i.e. its result came out
  after the next frame was due;
- stale: no frame captured within ``stale_periods`` frame periods of now (or none yet);
- ``WATCHDOG=1`` is due every ``interval_s`` (half of ``WATCHDOG_USEC``) and is sent only if,
  since the last one, at least one frame met its deadline and the data is not stale now. A loop
  that hangs, a source that stops and a loop that misses every deadline all stop the pings, so
  systemd restarts the daemon.

All times are ``time.monotonic()`` seconds; nothing here reads a clock itself.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class FrameTiming:
    proc_ms: float
    latency_ms: float
    missed: bool


class DeadlineWatchdog:
    """Per-frame deadline accounting for a loop running at ``1 / period_s`` frames a second."""

    #: how long a deadline miss keeps the DEADLINE_MISSED flag raised
    MISS_FLAG_S = 1.0
    #: window of the frame rate and latency shown in STATUS
    RATE_WINDOW_S = 1.0
    #: deadlines "are being missed" (the DEADLINE error code) when at least this share of the
    #: frames of the last RATE_WINDOW_S missed, and at least DEADLINE_ERROR_MIN_MISSES of them
    #: (or all, when fewer were processed): a lone miss only raises DEADLINE_MISSED
    DEADLINE_ERROR_SHARE = 0.25
    DEADLINE_ERROR_MIN_MISSES = 2

    def __init__(
        self, period_s: float, stale_periods: int, interval_s: float | None, now_s: float
    ) -> None:
        self.period_s = period_s
        self.stale_periods = stale_periods
        self.interval_s = interval_s
        self.frames = 0
        self.deadline_misses = 0
        self.last_capture_s: float | None = None
        self._last_miss_s: float | None = None
        self._on_time_since_pet = 0
        self._next_pet_s = now_s + (interval_s or 0.0)
        self._recent: deque[tuple[float, float]] = deque()  # (t_publish_s, latency_ms)

    def reconfigure(self, period_s: float, stale_periods: int) -> None:
        self.period_s = period_s
        self.stale_periods = stale_periods

    @property
    def stale_after_s(self) -> float:
        return self.stale_periods * self.period_s

    def frame_done(self, t_capture_s: float, t_start_s: float, t_publish_s: float) -> FrameTiming:
        """Account one processed frame; returns its timing and whether it missed."""
        proc_ms = (t_publish_s - t_start_s) * 1e3
        latency_ms = (t_publish_s - t_capture_s) * 1e3
        missed = latency_ms > self.period_s * 1e3
        self.frames += 1
        if missed:
            self.deadline_misses += 1
            self._last_miss_s = t_publish_s
        else:
            self._on_time_since_pet += 1
        if self.last_capture_s is None or t_capture_s > self.last_capture_s:
            self.last_capture_s = t_capture_s
        self._recent.append((t_publish_s, latency_ms))
        self._trim(t_publish_s)
        return FrameTiming(proc_ms, latency_ms, missed)

    def is_stale(self, now_s: float) -> bool:
        """True when no frame was captured within ``stale_periods`` periods (or none ever)."""
        if self.last_capture_s is None:
            return True
        return now_s - self.last_capture_s > self.stale_after_s

    def expiry_s(self) -> float | None:
        """When the newest frame's data goes stale (None: no frame yet, stale already)."""
        if self.last_capture_s is None:
            return None
        return self.last_capture_s + self.stale_after_s

    def missed_recently(self, now_s: float) -> bool:
        return self._last_miss_s is not None and now_s - self._last_miss_s <= self.MISS_FLAG_S

    def should_pet(self, now_s: float) -> bool:
        """Whether to send ``WATCHDOG=1`` now (and, if so, start the next interval)."""
        if self.interval_s is None or now_s < self._next_pet_s:
            return False
        healthy = self._on_time_since_pet > 0 and not self.is_stale(now_s)
        if not healthy:
            return False
        self._on_time_since_pet = 0
        self._next_pet_s = now_s + self.interval_s
        return True

    def rate_fps(self, now_s: float) -> float:
        """Frames processed per second over the last second."""
        self._trim(now_s)
        return len(self._recent) / self.RATE_WINDOW_S

    def recent_latency_ms(self, now_s: float) -> float | None:
        """Median capture-to-publish latency over the last second (None if no frames)."""
        self._trim(now_s)
        if not self._recent:
            return None
        lat = sorted(v for _, v in self._recent)
        return lat[len(lat) // 2]

    def deadlines_failing(self, now_s: float) -> bool:
        """Whether frame deadlines are being missed (see DEADLINE_ERROR_SHARE)."""
        self._trim(now_s)
        limit_ms = self.period_s * 1e3
        missed = sum(1 for _, latency_ms in self._recent if latency_ms > limit_ms)
        least = min(self.DEADLINE_ERROR_MIN_MISSES, len(self._recent))
        return missed >= max(least, 1) and missed >= self.DEADLINE_ERROR_SHARE * len(self._recent)

    def _trim(self, now_s: float) -> None:
        while self._recent and now_s - self._recent[0][0] > self.RATE_WINDOW_S:
            self._recent.popleft()
