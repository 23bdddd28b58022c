"""Loop stall: the worst gap between two of the loop's publications (``t_publish_s``) while
acquisitions run and while reloads change the outputs, before (in the loop) and after (worker
thread or process; reload prepared off the loop and swapped between ticks); and how late the
not-valid heartbeat comes after the data's expiry when the source goes silent.

``Service.run`` in a thread on the phantom (25 fps, the "distractor" sequence), the status
page and the Modbus TCP server (child process) on loopback. ``SONOTRACK_STALL_N`` sets the
repetitions (default 5); ``SONOTRACK_STALL_LOAD`` starts that many CPU-bound processes (one per
core is "loaded": what the suite must pass under) for the whole run; ``SONOTRACK_STALL_ONLY=
acquire`` runs the acquisition cases alone, ``=seed`` the seed commands (the job handed to
the worker after the tick's publish, and inside the tick as before:
``RealTimeLoop.hold_jobs``) beside the baseline, ``=gc`` times a full collection of the
cyclic collector in a running service's process before and after ``settle_heap`` (the
daemon's ``gc.freeze``), ``=flood`` stops after the Modbus flood (8 clients in another
process, this process on one core as the soak pins the daemon, the server on it or off it
with ``modbus.server_cpus``). The stall of a case is its gap less one period.
"""

from __future__ import annotations

import functools
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from daemon import commands as cmd
from daemon.acquirer import WORKER_KIND
from daemon.config import load_settings
from daemon.outputs import OutputBase
from daemon.service import Service

N = int(os.environ.get("SONOTRACK_STALL_N", "5"))
LOAD = int(os.environ.get("SONOTRACK_STALL_LOAD", "0"))
ONLY = os.environ.get("SONOTRACK_STALL_ONLY", "")
#: acquisitions not adopted (over their budget on a loaded machine), per case
DROPPED: dict[str, int] = {}


class _Watch(OutputBase):
    name = "watch"

    def __init__(self) -> None:
        self.ts: list[float] = []
        self.lat: list[tuple[float, float]] = []  # (t_publish_s, latency_ms) of frames
        self.frame = None
        self.cv = threading.Condition()

    def publish_frame(self, frame, fv) -> None:
        self.frame = frame

    def publish(self, fv) -> None:
        with self.cv:
            self.ts.append(fv.t_publish_s)
            if fv.proc_ms > 0:
                self.lat.append((fv.t_publish_s, fv.latency_ms))
            self.cv.notify_all()

    def wait(self, pred, timeout_s: float) -> bool:
        with self.cv:
            return self.cv.wait_for(pred, timeout_s)

    def gap_ms(self, t0: float, t1: float) -> tuple[float, float]:
        """The worst gap between publications and the worst frame latency in [t0, t1]."""
        ts = [t for t in self.ts if t0 <= t <= t1]
        gap = max((b - a for a, b in zip(ts, ts[1:], strict=False)), default=0.0) * 1e3
        return gap, max((v for t, v in self.lat if t0 <= t <= t1), default=0.0)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _write(cfg: Path, http: int, modbus: int) -> None:
    cfg.write_text(
        '[source.phantom]\nsequence = "distractor"\n[loop]\nauto_acquire = false\n'
        "[feature_log]\nenabled = false\n"
        f'[modbus.tcp]\nhost = "127.0.0.1"\nport = {modbus}\n'
        f'[http]\nhost = "127.0.0.1"\nport = {http}\n'
    )


def _start(cfg: Path, kind: str, nice: int | None = None):
    w = _Watch()
    svc = Service(load_settings(cfg), config_path=cfg)
    svc.acquisitions.kind = kind
    if nice is not None:
        svc.acquisitions.nice = nice
    svc.fanout.outputs.append(w)
    svc.start()
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    w.wait(lambda: w.frame is not None and len(w.ts) > 25, 20.0)
    return svc, w, th


def _stop(svc, th) -> None:
    svc.request_stop()
    th.join(5.0)
    svc.close()


def _adopted_more(svc: Service, n: int) -> bool:
    return svc.acquisitions.adopted > n


def _acquisitions(kind: str, n: int = N) -> list[tuple[float, float]]:
    """Worst gap and latency around each whole-frame acquisition (the costliest kind: the
    automatic search) while target 0 is tracked; ``kind`` "loop": computed on the loop's
    thread between two ticks (as before), "none": no acquisition (the baseline)."""
    with tempfile.TemporaryDirectory() as d:
        cfg = Path(d) / "c.toml"
        _write(cfg, 0, _port())
        worker = ("thread" if kind in ("loop", "none") else "process" if kind.startswith("seed")
                  else kind.rstrip("0123456789"))
        # "process10": the worker process at that nice value
        nice = (int(kind.removeprefix(worker)) if kind.startswith("process") and kind != worker
                else None)
        svc, w, th = _start(cfg, worker, nice)
        svc.loop.hold_jobs = kind != "seed-nohold"
        t = next(t for t in w.frame.truth if t.kind == "target")
        svc.commands.submit(cmd.AcquireSeed(t.cx_px, t.cy_px, 0))
        w.wait(lambda: 0 in svc.pipeline.targets and len(w.ts) > 0, 5.0)
        svc.acquisitions.start()
        warm = svc.acquisitions._warm
        w.wait(lambda: warm is not None and warm.done(), 60.0)  # the worker (process) runs
        out = []
        try:
            for _ in range(n):
                img = w.frame.image
                t0 = time.monotonic()
                done = threading.Event()
                if kind == "loop":
                    tracker = svc.pipeline.tracker
                    svc.reloader._between.append(
                        lambda img=img, done=done, tr=tracker: (tr.acquire_seed(img, None, 7),
                                                                done.set()))
                    cond = done.is_set
                elif kind == "none":
                    done.set()
                    cond = done.is_set
                elif kind.startswith("seed"):  # a seed command: submitted inside a tick
                    d = next(t for t in w.frame.truth if t.kind == "distractor")
                    n = svc.acquisitions.adopted
                    svc.commands.submit(cmd.AcquireSeed(d.cx_px, d.cy_px, 7))
                    cond = functools.partial(_adopted_more, svc, n)
                else:
                    n = svc.acquisitions.adopted
                    svc.acquisitions.submit(svc.pipeline.seed_job(img, None, 7), "seed")
                    cond = functools.partial(_adopted_more, svc, n)
                if not w.wait(cond, 5.0):
                    DROPPED[kind] = DROPPED.get(kind, 0) + 1  # over budget: not adopted
                k = len(w.ts)
                w.wait(lambda k=k: len(w.ts) > k + 5, 5.0)
                out.append(w.gap_ms(t0, time.monotonic()))
                svc.commands.submit(cmd.Release(7))
                k = len(w.ts)
                w.wait(lambda k=k: len(w.ts) > k + 5 and 7 not in svc.pipeline.targets, 5.0)
        finally:
            _stop(svc, th)
        return out


def _reloads(how: str, same_port: bool, section: str) -> list[tuple[float, float]]:
    """Worst gap around each reload changing ``section``'s output; ``how`` "loop": the
    reload done on the loop's thread between two ticks (as before), "run": SIGHUP's path."""
    with tempfile.TemporaryDirectory() as d:
        cfg = Path(d) / "c.toml"
        ports = {"http": _port(), "modbus": _port()}
        _write(cfg, ports["http"], ports["modbus"])
        svc, w, th = _start(cfg, WORKER_KIND)
        gaps = []
        try:
            for _ in range(N):
                if not same_port:
                    ports[section] = _port()
                text = cfg.read_text()
                _write(cfg, ports["http"], ports["modbus"])
                if same_port:  # another setting of the section, same port
                    key = "stream_fps" if section == "http" else "unit_id"
                    val = 5 + len(gaps) % 2 if section == "http" else 2 + len(gaps) % 2
                    head = "[http]\n" if section == "http" else "[modbus]\n"
                    cfg.write_text(cfg.read_text().replace(head, f"{head}{key} = {val}\n", 1)
                                   if section == "http" else
                                   cfg.read_text() + f"[modbus]\n{key} = {val}\n")
                del text
                t0 = time.monotonic()
                if how == "loop":
                    done = threading.Event()
                    svc.reloader._between.append(lambda done=done: (svc.reload(), done.set()))
                    done.wait(15.0)
                else:
                    svc.request_reload()
                    time.sleep(0.05)
                    w.wait(lambda: svc.reloader._reload_thread is None, 15.0)
                k = len(w.ts)
                w.wait(lambda k=k: len(w.ts) > k + 10, 5.0)
                gaps.append(w.gap_ms(t0, time.monotonic()))
        finally:
            _stop(svc, th)
        return gaps


FLOOD_S = 3.0
_FLOOD = ("import sys, time; from bench.faults import Flood; f = Flood(int(sys.argv[1])); "
          "f.start(); time.sleep(float(sys.argv[2])); f.halt.set(); f.join(5)")


def _floods(server_cpu: int | None) -> tuple[list, list]:
    """Worst gap in a window of ``FLOOD_S`` with 8 Modbus clients (another process) reading
    the block back to back, and in the same window just before (no flood); ``server_cpu``:
    the Modbus server process kept there, off the loop's core (``modbus.server_cpus``)."""
    with tempfile.TemporaryDirectory() as d:
        cfg = Path(d) / "c.toml"
        port = _port()
        _write(cfg, 0, port)
        if server_cpu is not None:
            cfg.write_text(cfg.read_text() + f"[modbus]\nserver_cpus = [{server_cpu}]\n")
        svc, w, th = _start(cfg, WORKER_KIND)
        quiet, flood = [], []
        try:
            for _ in range(N):
                t0 = time.monotonic()
                time.sleep(FLOOD_S)
                quiet.append(w.gap_ms(t0, time.monotonic()))
                t0 = time.monotonic()
                subprocess.run([sys.executable, "-c", _FLOOD, str(port), str(FLOOD_S)],
                               check=False, timeout=FLOOD_S + 30)
                flood.append(w.gap_ms(t0, time.monotonic()))
        finally:
            _stop(svc, th)
        return quiet, flood


def _flood_rows() -> list[str]:
    """Both cases with this process (the loop) on one core, as the soak pins the daemon."""
    rows = []
    old = os.sched_getaffinity(0)
    other = max(old) if len(old) >= 2 else None
    os.sched_setaffinity(0, {min(old)})
    try:
        got = {pinned: _floods(other if pinned else None) for pinned in (False, True)}
    finally:
        os.sched_setaffinity(0, old)
    for pinned, (quiet, flood) in got.items():
        where = "server off the loop's core" if pinned else "server inherits the affinity"
        rows += [_row(f"no flood, the window before ({where})", quiet),
                 _row(f"Modbus flood, 8 clients ({where})", flood)]
    return rows


def _gc_pass_ms() -> tuple[list[float], list[float], int]:
    """A full collection's time (ms) in a running service's process, before and after
    ``settle_heap`` (the daemon's ``gc.freeze`` once ready), and the objects frozen."""
    import gc

    from daemon.loop import settle_heap

    def passes() -> list[float]:
        out = []
        for _ in range(max(N, 5)):
            t0 = time.perf_counter()
            gc.collect()
            out.append((time.perf_counter() - t0) * 1e3)
        return out

    with tempfile.TemporaryDirectory() as d:
        cfg = Path(d) / "c.toml"
        _write(cfg, 0, _port())
        svc, _w, th = _start(cfg, WORKER_KIND)
        try:
            before = passes()
            frozen = settle_heap()
            after = passes()
        finally:
            gc.unfreeze()
            _stop(svc, th)
    return before, after, frozen


def _gc_rows() -> list[str]:
    before, after, frozen = _gc_pass_ms()
    return ["", "| case | n | median | worst |", "|---|---|---|---|",
            _row("full collection, heap not frozen (ms)", before),
            _row(f"full collection after settle_heap ({frozen} objects frozen) (ms)", after)]


def _stale_late() -> list[float]:
    """ms from the data's expiry to the first not-valid heartbeat, the source stopped."""
    out = []
    for _ in range(N):
        with tempfile.TemporaryDirectory() as d:
            cfg = Path(d) / "c.toml"
            _write(cfg, 0, _port())
            svc, w, th = _start(cfg, WORKER_KIND)
            try:
                svc.feed.capture.stop(2.0)
                expiry = svc.watchdog.expiry_s()
                w.wait(lambda svc=svc, w=w: svc.watchdog.is_stale(w.ts[-1]), 5.0)
                first = next(t for t in w.ts if t > expiry)
                out.append((first - expiry) * 1e3)
            finally:
                _stop(svc, th)
    return out


def _row(name: str, v: list) -> str:
    a = np.asarray(v, float).reshape(len(v), -1)
    cells = " | ".join(f"{np.median(a[:, k]):.1f} | {a[:, k].max():.1f}" for k in range(a.shape[1]))
    return f"| {name} | {len(a)} | {cells} |"


def _load_avg() -> str:
    with open("/proc/loadavg") as f:
        return " ".join(f.read().split()[:3])


def run() -> str:
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(LOAD)]
    try:
        return _run()
    finally:
        for h in hogs:
            h.kill()
            h.wait()


def _run() -> str:
    lines = ["## loop stall (ms; period 40 ms: a gap of 40 is no stall)", "",
             f"{LOAD} CPU-bound processes beside it on {os.cpu_count()} cores; load average "
             f"{_load_avg()} at the start.", "",
             "gap: the worst gap between two publications around the event; latency: the worst "
             "capture-to-publish latency of a frame then (a deadline miss is over 40)", "",
             "| case | n | gap median | gap worst | latency median | latency worst |",
             "|---|---|---|---|---|---|"]
    # side by side, interleaved: each repetition runs every case once, so a change of the
    # machine's load meanwhile falls on all of them
    cases = {"none": "no acquisition (baseline)", "loop": "acquisition on the loop (before)",
             "thread": "acquisition in a worker thread",
             "process": "acquisition in a worker process (nice 5, the default)",
             **({"process10": "acquisition in a worker process at nice 10"}
                if os.environ.get("SONOTRACK_STALL_NICE10") else {}),
             "seed": "seed command (worker process; the job sent after the tick's publish)",
             "seed-nohold": "seed command, the job sent inside the tick (before)"}
    if ONLY == "gc":
        return "\n".join(lines[:3] + _gc_rows())
    if ONLY == "flood":
        return "\n".join(lines[:3] + ["| case | n | gap median | gap worst | latency median | "
                                       "latency worst |", "|---|---|---|---|---|---|",
                                       *_flood_rows()])
    if ONLY == "seed":
        cases = {k: v for k, v in cases.items() if k in ("none", "seed", "seed-nohold")}
    got: dict[str, list] = {k: [] for k in cases}
    for _ in range(max(N // 3, 1)):
        for k in cases:
            got[k] += _acquisitions(k, n=3 if N >= 3 else N)
    lines += [_row(name, got[k]) for k, name in cases.items()]
    lines += ["", "every gap (ms), sorted; acquisitions not adopted within their budget:"]
    lines += [f"- {k}: {sorted(round(g) for g, _lat in got[k])}; {DROPPED.get(k, 0)}"
              for k in cases]
    lines.append(f"\nload average at the end of the acquisitions: {_load_avg()}")
    lines += _gc_rows()
    if ONLY in ("acquire", "seed"):
        return "\n".join(lines)
    lines += ["", "| case | n | gap median | gap worst | latency median | latency worst |",
              "|---|---|---|---|---|---|", *_flood_rows()]
    lines += ["", "| case | n | gap median | gap worst | latency median | latency worst |",
              "|---|---|---|---|---|---|"]
    for section in ("modbus", "http"):
        for same in (False, True):
            port = "same port" if same else "new port"
            lines.append(_row(f"reload {section} {port}, on the loop (before)",
                              _reloads("loop", same, section)))
            lines.append(_row(f"reload {section} {port}, prepared off the loop",
                              _reloads("run", same, section)))
    lines += ["", "| case | n | median | worst |", "|---|---|---|---|",
              _row("not-valid heartbeat after the expiry (ms)", _stale_late())]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
