"""Prometheus metrics of one daemon: frames, drops, deadlines, timings, targets, source.

Each ``Metrics`` owns its own ``CollectorRegistry`` (not the process-global one) so that
several daemons or servers in one process (tests) never collide. ``observe`` is called from
the real-time loop with each FeatureVector: it only bumps counters and sets gauges (a few
short-lived locks inside prometheus-client), never I/O. Scrapes render the registry in the
HTTP server's threads.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Enum,
    Gauge,
    Histogram,
    Info,
    generate_latest,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from daemon.features import FeatureVector, StatusFlags, TargetStatus
from daemon.outputs import RecordingStats

CONTENT_TYPE = CONTENT_TYPE_LATEST

#: seconds; the loop's budget is 40 ms at 25 fps, so resolution is finest below that
TIME_BUCKETS_S: tuple[float, ...] = (
    0.001,
    0.0025,
    0.005,
    0.0075,
    0.01,
    0.015,
    0.02,
    0.025,
    0.03,
    0.04,
    0.05,
    0.075,
    0.1,
    0.25,
    0.5,
    1.0,
)


class _RecordingCollector(Collector):
    """Reads the recorder's counters at scrape time (the recorder knows nothing of Prometheus)."""

    def __init__(self, provider: Callable[[], RecordingStats | None]) -> None:
        self._provider = provider

    def collect(self) -> Iterable[CounterMetricFamily | GaugeMetricFamily]:
        stats = self._provider()
        active = GaugeMetricFamily("sonotrack_recording_active", "1 while frames are recorded")
        written = CounterMetricFamily(
            "sonotrack_recorded_frames", "frames written to the recording (this session)"
        )
        dropped = CounterMetricFamily(
            "sonotrack_recording_dropped_frames",
            "frames left out of the recording because the disk was slow or full",
        )
        active.add_metric([], 1.0 if stats is not None and stats.active else 0.0)
        written.add_metric([], float(stats.frames_written if stats else 0))
        dropped.add_metric([], float(stats.frames_dropped if stats else 0))
        return [active, written, dropped]

    def describe(self) -> Iterable[CounterMetricFamily | GaugeMetricFamily]:
        return []  # collected lazily; nothing to check at registration


class Metrics:
    """The daemon's metrics, updated from FeatureVectors."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.frames = Counter("sonotrack_frames", "frames processed by the loop", registry=r)
        self.heartbeats = Counter(
            "sonotrack_heartbeats", "loop ticks that published, with or without a frame", registry=r
        )
        self.dropped = Counter(
            "sonotrack_dropped_frames",
            "frames the capture dropped because the loop was busy (latest frame wins)",
            registry=r,
        )
        self.deadline_misses = Counter(
            "sonotrack_deadline_misses", "frames that missed the loop deadline", registry=r
        )
        self.log_lost = Counter(
            "sonotrack_feature_log_lost_lines",
            "feature-log lines that could not be written (disk full, read-only, vanished)",
            registry=r,
        )
        self.processing = Histogram(
            "sonotrack_processing_seconds",
            "tracker time per frame",
            buckets=TIME_BUCKETS_S,
            registry=r,
        )
        self.latency = Histogram(
            "sonotrack_latency_seconds",
            "capture to publish, per frame",
            buckets=TIME_BUCKETS_S,
            registry=r,
        )
        self.target_valid = Gauge(
            "sonotrack_target_valid",
            "1 when the target's features are valid",
            ["target"],
            registry=r,
        )
        self.target_status = Enum(
            "sonotrack_target_status",
            "state of each target slot",
            ["target"],
            states=[s.value for s in TargetStatus],
            registry=r,
        )
        self.target_area_mm2 = Gauge(
            "sonotrack_target_area_mm2", "target area (0 when not valid)", ["target"], registry=r
        )
        self.source_ok = Gauge(
            "sonotrack_source_ok", "1 while the frame source delivers", registry=r
        )
        self.data_stale = Gauge(
            "sonotrack_data_stale", "1 when no fresh frame is behind the data", registry=r
        )
        self.flag = Gauge("sonotrack_status_flag", "status bits as published", ["flag"], registry=r)
        self.error_code = Gauge(
            "sonotrack_error_code", "error code beside the ERROR bit", registry=r
        )
        self.last_publish = Gauge(
            "sonotrack_last_publish_timestamp_seconds", "wall time of the last publish", registry=r
        )
        self.servo_valid = Gauge(
            "sonotrack_servo_valid", "1 when the servo command is valid (0 past its expiry)",
            registry=r,
        )
        self.servo_velocity = Gauge(
            "sonotrack_servo_velocity_mm_per_second",
            "commanded probe velocity in the probe frame (0 when not valid)", ["axis"],
            registry=r,
        )
        self.servo_turn = Gauge(
            "sonotrack_servo_turn_rate_deg_per_second",
            "commanded probe turn rate wz, clockwise on screen (0 when not valid)", registry=r,
        )
        self.viewers = Gauge("sonotrack_http_viewers", "open MJPEG streams", registry=r)
        self.stream_frames = Counter(
            "sonotrack_http_stream_frames", "JPEG frames sent to viewers", registry=r
        )
        self.refused = Counter(
            "sonotrack_http_refused",
            "requests refused by the page's guard (401 token, 403 host or origin, 4xx body)",
            ["code"],
            registry=r,
        )
        self._last: FeatureVector | None = None
        self._last_seq: int | None = None
        self._last_dropped = 0
        self._last_misses = 0
        self._last_log_lost = 0
        self._targets_seen: set[int] = set()
        self._recording: Callable[[], RecordingStats | None] | None = None
        self._info: Info | None = None

    # ------------------------------------------------------------------ updates
    def observe(self, fv: FeatureVector) -> None:
        """Account one published FeatureVector (the same object twice counts once)."""
        if fv is self._last:
            return
        self._last = fv
        self.heartbeats.inc()
        if fv.seq != self._last_seq:  # a new frame (a heartbeat repeats the seq)
            self.frames.inc()
            self.processing.observe(fv.proc_ms / 1000.0)
            self.latency.observe(max(fv.latency_ms, 0.0) / 1000.0)
        self._last_seq = fv.seq
        self._last_dropped = self._count(self.dropped, fv.dropped_frames, self._last_dropped)
        self._last_misses = self._count(self.deadline_misses, fv.deadline_misses, self._last_misses)
        self._last_log_lost = self._count(self.log_lost, fv.feature_log_lost_lines,
                                          self._last_log_lost)
        self._show(fv)

    def _show(self, fv: FeatureVector) -> None:
        """The gauges of what ``fv`` says (flags, error, per-target validity and area)."""
        flags = fv.flags
        self.source_ok.set(1.0 if flags & StatusFlags.SOURCE_OK else 0.0)
        self.data_stale.set(1.0 if flags & StatusFlags.DATA_STALE else 0.0)
        for f in StatusFlags:
            self.flag.labels(flag=f.name).set(1.0 if f in flags else 0.0)
        self.error_code.set(fv.error_code)
        self.last_publish.set(fv.wall_time_s)
        cmd = fv.servo
        valid = cmd is not None and cmd.valid and fv.valid
        vx, vy, wz = cmd.velocity if valid and cmd is not None else (0.0, 0.0, 0.0)
        self.servo_valid.set(1.0 if valid else 0.0)
        self.servo_velocity.labels(axis="vx").set(vx)
        self.servo_velocity.labels(axis="vy").set(vy)
        self.servo_turn.set(wz)
        present = set()
        for t in fv.targets:
            label = str(t.target_id)
            present.add(t.target_id)
            self.target_valid.labels(target=label).set(1.0 if t.valid else 0.0)
            self.target_status.labels(target=label).state(TargetStatus(t.status).value)
            self.target_area_mm2.labels(target=label).set(t.area_mm2 if t.valid else 0.0)
        for gone in self._targets_seen - present:  # released slots read idle, not stale values
            label = str(gone)
            self.target_valid.labels(target=label).set(0.0)
            self.target_status.labels(target=label).state(TargetStatus.IDLE.value)
            self.target_area_mm2.labels(target=label).set(0.0)
        self._targets_seen |= present

    @staticmethod
    def _count(counter: Counter, total: int, last: int) -> int:
        """Feed a cumulative total into a counter; a total that went down restarted at 0."""
        delta = total - last if total >= last else total
        if delta > 0:
            counter.inc(delta)
        return total

    def watch_recording(self, provider: Callable[[], RecordingStats | None]) -> None:
        """Expose a recorder's counters, read at scrape time (once per Metrics)."""
        if self._recording is None:
            self._recording = provider
            self.registry.register(_RecordingCollector(lambda: self._recording_stats()))
        else:
            self._recording = provider

    def _recording_stats(self) -> RecordingStats | None:
        return self._recording() if self._recording is not None else None

    def set_identity(self, identity: dict[str, object]) -> None:
        """``sonotrack_info``: version and configuration checksum, for dashboards."""
        info = {
            k: (f"{v:08x}" if k == "config_checksum" and isinstance(v, int) else str(v))
            for k, v in identity.items()
        }
        if self._info is None:
            self._info = Info("sonotrack", "daemon identity", registry=self.registry)
        self._info.info(info)

    # ------------------------------------------------------------------ output
    def render(self) -> bytes:
        """The text exposition format, for GET /metrics; the newest vector's gauges as they
        stand at the scrape (past its expiry: not valid, stale), like every other output."""
        last = self._last
        live = last.live(time.monotonic()) if last is not None else None
        if live is not None and live is not last:  # expired, or its servo command
            self._show(live)
        return generate_latest(self.registry)
