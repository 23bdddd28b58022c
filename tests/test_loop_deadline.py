"""The loop's deadline is the loop's alone: acquisitions run in a worker and reloads are
prepared off the loop, so neither stalls the ticks; staleness is noticed at the expiry.

Real threads (``Service.run`` in a thread), the real phantom, real outputs (the status page
on loopback). Gaps are measured on the loop's own timestamps (``t_publish_s``) against two
periods plus what the machine's load alone costs (the worst gap of an equal window just
before, less one period: a shared CI machine preempts the loop whatever it does); the loop
thread's own CPU time per tick must stay under one period. The real figures are in
``bench/loop_stall.py``.
"""

from __future__ import annotations

import json
import socket
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from daemon import commands as cmd
from daemon.config import load_settings
from daemon.features import ErrorCode, FeatureVector, TargetStatus
from daemon.frames import Frame
from daemon.outputs import OutputBase
from daemon.service import Service

pytestmark = pytest.mark.integration
PERIOD_S = 0.04
GAP_BOUND_S = 2 * PERIOD_S  # generous: the loop's own gaps are well under one period
QUIET_MIN_S = 2.0  # the load's own gaps are taken over this long at least
STEADY_TICKS = 60  # ticks a test waits for first: the window before is past the start-up


class Watch(OutputBase):
    """Keeps every vector and the last frame; ``wait_for`` waits on a condition, bounded."""

    name = "watch"

    def __init__(self) -> None:
        self.fvs: list[FeatureVector] = []
        self.frame: Frame | None = None
        self._cv = threading.Condition()

    def publish_frame(self, frame: Frame, fv: FeatureVector) -> None:
        self.frame = frame

    def publish(self, fv: FeatureVector) -> None:
        with self._cv:
            self.fvs.append(fv)
            self._cv.notify_all()

    def wait_for(self, pred, timeout_s: float) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: bool(self.fvs) and pred(), timeout_s)

    def bound_s(self, t0_s: float, t1_s: float, quiet_from_s: float | None = None) -> float:
        """Two periods, plus the load's own excess over one period in the window before
        (from ``quiet_from_s``; by default as long as the one measured, and QUIET_MIN_S at
        least: a shorter one samples too few of a shared machine's preemptions)."""
        start_s = (t0_s - max(t1_s - t0_s, QUIET_MIN_S) if quiet_from_s is None
                   else quiet_from_s)
        quiet = self.max_gap_s(start_s, t0_s)
        return GAP_BOUND_S + max(quiet - PERIOD_S, 0.0)

    def max_gap_s(self, t0_s: float, t1_s: float) -> float:
        ts = [fv.t_publish_s for fv in list(self.fvs) if t0_s <= fv.t_publish_s <= t1_s]
        return max((b - a for a, b in zip(ts, ts[1:], strict=False)), default=0.0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _config(path: Path, http_port: int, sequence: str = "distractor", extra: str = "") -> Path:
    path.write_text(
        f'[source.phantom]\nsequence = "{sequence}"\n[loop]\nauto_acquire = false\n'
        "[feature_log]\nenabled = false\n[modbus.tcp]\nenabled = false\n"
        f'[http]\nhost = "127.0.0.1"\nport = {http_port}\n' + extra
    )
    return path


class Running:
    """``Service.run`` in a thread, stopped and closed on exit."""

    def __init__(self, cfg: Path) -> None:
        self.watch = Watch()
        self.svc = Service(load_settings(cfg), config_path=cfg)
        self.svc.fanout.outputs.append(self.watch)
        self.ticks: list[tuple[float, float]] = []  # (end, the loop thread's CPU s) per tick
        tick = self.svc.tick

        def timed_tick():
            c0 = time.thread_time()
            fv = tick()
            self.ticks.append((time.monotonic(), time.thread_time() - c0))
            return fv

        self.svc.tick = timed_tick  # run() calls self.tick(): the loop's own CPU per tick

    def __enter__(self) -> Running:
        self.svc.start()
        self.thread = threading.Thread(target=self.svc.run, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.svc.request_stop()
        self.thread.join(5.0)
        self.svc.close()

    def max_tick_cpu_s(self, t0_s: float, t1_s: float) -> float:
        return max((c for t, c in list(self.ticks) if t0_s <= t <= t1_s), default=0.0)

    def check_no_stall(self, t0_s: float, t1_s: float, what: str,
                       quiet_from_s: float | None = None) -> None:
        gap = self.watch.max_gap_s(t0_s, t1_s)
        bound = self.watch.bound_s(t0_s, t1_s, quiet_from_s)
        assert gap < bound, f"loop stalled {gap * 1e3:.0f} ms {what} (bound {bound * 1e3:.0f})"
        cpu = self.max_tick_cpu_s(t0_s, t1_s)
        assert cpu < PERIOD_S, f"a tick took {cpu * 1e3:.0f} ms of the loop's CPU {what}"

    def seed_on(self, kind: str, target_id: int) -> None:
        frame = self.watch.frame
        assert frame is not None
        t = next(t for t in frame.truth if t.kind == kind)
        self.svc.commands.submit(cmd.AcquireSeed(t.cx_px, t.cy_px, target_id))


def _valid(fv: FeatureVector, tid: int) -> bool:
    return any(t.target_id == tid and t.valid for t in fv.targets)


def test_the_loop_keeps_ticking_while_a_second_target_is_acquired(tmp_path: Path) -> None:
    with Running(_config(tmp_path / "c.toml", 0)) as r:
        w = r.watch
        assert w.wait_for(lambda: w.frame is not None, 10.0), "no frame"
        r.seed_on("target", 0)
        assert w.wait_for(lambda: _valid(w.fvs[-1], 0), 10.0), "target 0 never valid"
        # the worker process, not the thread that stands in while it starts (seconds on a
        # loaded machine; its interpreter lock is what the loop would wait on)
        assert w.wait_for(r.svc.acquisitions.worker_ready, 60.0), "the worker never started"
        n = len(w.fvs)  # the load's own gaps: QUIET_MIN_S of ticks before the acquisitions
        assert w.wait_for(lambda: len(w.fvs) >= n + round(QUIET_MIN_S / PERIOD_S), 15.0)
        quiet_from = w.fvs[n].t_publish_s
        adopted = r.svc.acquisitions.adopted
        t0 = time.monotonic()
        for _ in range(3):  # three acquisitions in a row: the worker busy for a while
            r.seed_on("distractor", 1)
        assert w.wait_for(lambda: r.svc.acquisitions.adopted >= adopted + 3
                          and not r.svc.acquisitions.busy(), 10.0), "not adopted"
        assert w.wait_for(lambda: _valid(w.fvs[-1], 1) and _valid(w.fvs[-1], 0), 10.0), \
            "the acquired target does not track"
        t1 = time.monotonic()
        r.check_no_stall(t0, t1, "while acquiring", quiet_from)
        # target 0 stayed tracked through it: no frame of it lost to the acquisition
        during = [fv for fv in w.fvs if t0 <= fv.t_publish_s <= t1]
        assert all(any(t.target_id == 0 and t.status == TargetStatus.TRACKING
                       for t in fv.targets) for fv in during)
        # the two targets are apart: the adopt step never lets a target take another's region
        last = w.fvs[-1]
        a, b = (next(t for t in last.targets if t.target_id == k) for k in (0, 1))
        assert abs(a.cx_px - b.cx_px) + abs(a.cy_px - b.cy_px) > 20


def test_a_seed_on_a_region_another_target_took_meanwhile_is_refused(tmp_path: Path) -> None:
    with Running(_config(tmp_path / "c.toml", 0)) as r:
        w = r.watch
        assert w.wait_for(lambda: w.frame is not None, 10.0), "no frame"
        r.seed_on("target", 0)
        assert w.wait_for(lambda: _valid(w.fvs[-1], 0), 10.0)
        n = r.svc.acquisitions.adopted
        r.seed_on("target", 5)  # the same region under another id
        assert w.wait_for(lambda: r.svc.acquisitions.adopted > n, 10.0)
        assert w.wait_for(lambda: True, 1.0)
        assert 5 not in r.svc.pipeline.targets


def _get(port: int) -> dict:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/status", timeout=5) as resp:
        return json.loads(resp.read())


def _reload_and_wait(r: Running, expect) -> tuple[float, float]:
    w = r.watch
    t0 = time.monotonic()
    r.svc.request_reload()
    assert w.wait_for(lambda: expect() and r.svc.reloader._reload_thread is None, 15.0), \
        "reload not done"
    n = len(w.fvs)
    assert w.wait_for(lambda: len(w.fvs) >= n + 5, 5.0)
    return t0, time.monotonic()


@pytest.mark.parametrize("same_port", [False, True], ids=["new port", "same port"])
def test_a_reload_with_changed_outputs_does_not_stall_the_loop(tmp_path: Path,
                                                               same_port: bool) -> None:
    a = _free_port()
    cfg = _config(tmp_path / "c.toml", a, "lateral")
    with Running(cfg) as r:
        w = r.watch
        assert w.wait_for(lambda: len(w.fvs) > STEADY_TICKS, 15.0)
        assert _get(a)
        b = a if same_port else _free_port()
        _config(cfg, b, "lateral", "stream_fps = 5.0\n")
        t0, t1 = _reload_and_wait(r, lambda: r.svc.settings.http.stream_fps == 5.0)
        r.check_no_stall(t0, t1, "by the reload")
        assert _get(b), "the new page does not answer"
        assert w.fvs[-1].error_code == ErrorCode.NONE


def test_a_reload_whose_new_port_is_taken_leaves_the_old_page_serving(tmp_path: Path) -> None:
    a = _free_port()
    cfg = _config(tmp_path / "c.toml", a, "lateral")
    with Running(cfg) as r, socket.socket() as busy:
        w = r.watch
        assert w.wait_for(lambda: len(w.fvs) > STEADY_TICKS, 15.0)
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        b = busy.getsockname()[1]
        cfg.write_text(cfg.read_text().replace(f"port = {a}\n", f"port = {b}\n"))
        t0, t1 = _reload_and_wait(r, lambda: r.svc.loop.reload_failed)
        r.check_no_stall(t0, t1, "by the failing reload")
        assert _get(a), "the old page stopped serving"
        assert r.svc.settings.http.port == a  # the settings say what really runs
        assert w.wait_for(lambda: w.fvs[-1].error_code == ErrorCode.CONFIG_RELOAD_FAILED, 5.0)


def test_the_not_valid_heartbeat_goes_out_at_the_expiry(tmp_path: Path) -> None:
    """The source goes silent (stopped): the stale heartbeat comes at capture + 3 periods,
    not on the next 1.25-period heartbeat tick after it."""
    cfg = _config(tmp_path / "c.toml", 0, "lateral")
    with Running(cfg) as r:
        w = r.watch
        assert w.wait_for(lambda: len(w.fvs) > 10, 10.0)
        r.svc.feed.capture.stop(2.0)
        assert w.wait_for(lambda: not w.fvs[-1].valid and w.fvs[-1].proc_ms == 0.0
                          and r.svc.watchdog.is_stale(w.fvs[-1].t_publish_s), 5.0)
        last_capture = r.svc.watchdog.last_capture_s
        stale = next(fv for fv in w.fvs if fv.t_publish_s > last_capture + 3 * PERIOD_S)
        late_s = stale.t_publish_s - (last_capture + 3 * PERIOD_S)
        assert late_s < PERIOD_S, f"stale heartbeat {late_s * 1e3:.1f} ms after the expiry"


def test_a_reload_that_changes_the_source_does_not_stall_the_loop(tmp_path: Path) -> None:
    """The old capture is stopped and the new one started off the loop: it ticks on (without
    frames for that while: heartbeats), then takes the new source's frames."""
    cfg = _config(tmp_path / "c.toml", 0, "lateral")
    with Running(cfg) as r:
        w = r.watch
        assert w.wait_for(lambda: w.frame is not None and w.frame.seq > STEADY_TICKS, 15.0)
        old_source = r.svc.feed.source
        cfg.write_text(cfg.read_text().replace('"lateral"', '"axial"'))
        t0, t1 = _reload_and_wait(r, lambda: r.svc.feed.source is not old_source)
        assert w.wait_for(lambda: w.frame is not None and w.frame.seq < 20
                          and w.fvs[-1].proc_ms > 0, 10.0), "no frame of the new source"
        r.check_no_stall(t0, t1, "by the source change")
        assert r.svc.settings.source.phantom.sequence == "axial"
