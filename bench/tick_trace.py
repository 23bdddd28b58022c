"""Where a slow tick's time goes: a per-tick trace of the daemon, for finding loop stalls.

Installed by ``bench.soak_daemon`` when ``$SONOTRACK_TICK_TRACE`` names a file (JSON lines).
For every published frame whose gap to the previous one exceeds ``SLOW_GAP_MS`` or whose
latency exceeds ``SLOW_LATENCY_MS`` (every frame with ``$SONOTRACK_TICK_TRACE_ALL=1``) one line:
the gap and latency, each phase of the tick (adopt, control, track, reacquire, publish,
housekeeping) as wall and own-CPU ms, every thread's CPU and run-queue wait over the tick (from
``/proc/self/task/TID/schedstat``: a thread that waited on the run queue was runnable but
another task had the core; wall time that is neither CPU nor run-queue wait was spent blocked:
the interpreter lock, a lock, I/O) and the cyclic collector's passes on the loop's thread
(generation, ms). Instrumentation only: it costs the loop about 0.3 ms a tick.
"""

from __future__ import annotations

import gc
import json
import os
import threading
import time
from typing import Any

TRACE_ENV = "SONOTRACK_TICK_TRACE"
SLOW_GAP_MS = 50.0
SLOW_LATENCY_MS = 38.0


def _threads() -> dict[str, tuple[float, float]]:
    """Per thread of this process: (CPU ms, run-queue wait ms) since it started."""
    out = {}
    for t in threading.enumerate():
        try:
            with open(f"/proc/self/task/{t.native_id}/schedstat") as f:
                cpu_ns, wait_ns = f.read().split()[:2]
        except (OSError, TypeError, ValueError):
            continue
        out[t.name] = (int(cpu_ns) / 1e6, int(wait_ns) / 1e6)
    return out


class TickTrace:
    """The state of one trace: the phases and collector passes of the tick under way."""

    def __init__(self, path: str, every: bool) -> None:
        self.out = open(path, "w", buffering=1)  # noqa: SIM115 - open for the daemon's life
        self.every = every
        self.phases: list[tuple[str, float, float]] = []
        self.gc: list[tuple[int, float]] = []
        self._gc_t0 = 0.0
        self._last_publish_s: float | None = None
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        if phase == "start":
            self._gc_t0 = time.perf_counter()
        else:
            self.gc.append((info["generation"], round((time.perf_counter() - self._gc_t0) * 1e3,
                                                      2)))

    def timed(self, cls: type, name: str, label: str) -> None:
        """Wrap ``cls.name`` so each call is noted as phase ``label`` (wall, own CPU)."""
        orig = getattr(cls, name)

        def wrapper(obj: Any, *args: Any, **kwargs: Any) -> Any:
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                return orig(obj, *args, **kwargs)
            finally:
                self.phases.append((label, round((time.perf_counter() - t0) * 1e3, 2),
                                    round((time.thread_time() - c0) * 1e3, 2)))

        setattr(cls, name, wrapper)

    def around_tick(self, tick: Any) -> Any:
        def traced(stopping: Any = None) -> Any:
            self.phases.clear()
            self.gc.clear()
            before = _threads()
            t0_s = time.monotonic()
            fv = tick(stopping)
            if fv is not None and fv.proc_ms > 0:
                self._note(fv, t0_s, before)
            return fv

        return traced

    def _note(self, fv: Any, t0_s: float, before: dict[str, tuple[float, float]]) -> None:
        last, self._last_publish_s = self._last_publish_s, fv.t_publish_s
        gap_ms = (fv.t_publish_s - last) * 1e3 if last is not None else 0.0
        if not (self.every or gap_ms > SLOW_GAP_MS or fv.latency_ms > SLOW_LATENCY_MS):
            return
        threads = {k: [round(v[0] - before[k][0], 1), round(v[1] - before[k][1], 1)]
                   for k, v in _threads().items() if k in before}
        self.out.write(json.dumps({
            "t": round(t0_s, 3), "gap_ms": round(gap_ms, 1), "latency_ms": round(fv.latency_ms, 1),
            "proc_ms": round(fv.proc_ms, 1), "phases": self.phases, "gc": self.gc,
            "threads": {k: v for k, v in threads.items() if v[0] + v[1] > 0.5},
        }) + "\n")


def install(path: str) -> TickTrace:
    """Trace every ``Service.run`` of this process into ``path``."""
    from daemon import loop, service
    from daemon.acquirer import Acquisitions
    from daemon.control import Control
    from daemon.outputs import Fanout
    from daemon.reload import Reloader

    trace = TickTrace(path, bool(os.environ.get(f"{TRACE_ENV}_ALL")))
    for cls, name, label in ((Acquisitions, "adopt_ready", "adopt"), (Control, "handle", "control"),
                             (loop.RealTimeLoop, "_track", "track"),
                             (Acquisitions, "reacquire", "reacquire"),
                             (Acquisitions, "flush", "send_jobs"), (Fanout, "publish", "publish"),
                             (loop.RealTimeLoop, "housekeeping", "housekeeping"),
                             (Reloader, "between_ticks", "between_ticks")):
        trace.timed(cls, name, label)
    run = service.Service.run

    def traced_run(svc: Any, max_ticks: int | None = None) -> None:
        svc.loop.tick = trace.around_tick(svc.loop.tick)
        run(svc, max_ticks)

    service.Service.run = traced_run  # type: ignore[method-assign]
    return trace
