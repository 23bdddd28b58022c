"""Acquisitions off the loop's thread: seeds (Modbus, page), auto-acquisition, re-acquisition.

The tracker splits an acquisition in two (``daemon.tracker.tracker``): a pure ``compute`` on a
job (the frame, the seed, the other targets' contours when it was asked for) that runs in one
worker here, and a cheap ``adopt`` the loop applies between frames (it re-checks that the new
region does not lie on a target acquired or moved meanwhile). The loop goes on tracking the
other targets at its rate while a job runs. Each job has its own budget
(``ACQUIRE_BUDGET_S``): a result that comes later is dropped with one WARNING.

The worker is a thread by default (``WORKER_KIND``; its work is mostly OpenCV and numpy,
which release the interpreter); ``"process"`` runs the same jobs in a process of its own (a
thread takes them until it runs). ``bench/loop_stall.py`` measures both beside acquisitions on
the loop, whole-frame acquisitions (about 28 ms of CPU) while a target is tracked: on a loaded
2-core machine (load average 22-27) the median gap between publications around an
acquisition was 48 ms with the thread, 51 with the process, 95 on the loop (40 is one period,
the baseline without acquisitions 48), the worst frame latency 61, 18 and 60 ms. The process
holds the tail better, but in ``tests/test_loop_deadline.py`` it came with 100-230 ms loop
gaps around reloads in 2 of 4 runs under that load (0 of 4 with the thread; 0 of 3 for
either on a quiet machine, where the medians were 40.6 thread, 43.4 process, 46.0 on the
loop, baseline 41.9): the thread stays the default. A job costs the loop about 0.4 ms to
pickle for the process (the frame, 320 kB); the answer (1.5 MB with the image area) is
unpickled by the pool's own thread.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

from daemon.childproc import lower_priority, mp_context, stop_signals_blocked
from daemon.errors import SonotrackError
from daemon.tracker.tracker import AcquireJob, AcquireOutcome, compute_acquisition

log = logging.getLogger("sonotrack.service")

#: "thread" or "process" (measured in bench/loop_stall.py: see the module docstring)
WORKER_KIND = "thread"
#: the worker process's nice value (the loop's own stays as it is)
WORKER_NICE = 5
#: seconds a job may take, from its submission to its adoption; later results are dropped
ACQUIRE_BUDGET_S = 1.0
#: jobs waiting or running at most (more seeds are refused: the operator clicks again)
MAX_PENDING = 4


def _thread_init() -> None:
    """Run in the worker thread: below the loop's priority."""
    from daemon.autoacquire import yield_to_the_loop

    yield_to_the_loop()


def _process_init() -> None:
    """Run in the worker process: stop signals ignored (the daemon stops it; a Ctrl-C or
    systemd's SIGTERM to the whole group must not print a traceback from it), low priority,
    OpenCV on one thread."""
    import signal

    import cv2

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    lower_priority(WORKER_NICE)
    cv2.setNumThreads(1)


def _warm() -> bool:
    return True


@dataclass(slots=True)
class _Pending:
    future: Future[AcquireOutcome]
    job: AcquireJob
    what: str  # "seed", "auto" or "reacquire"
    t_submit_s: float
    job_id: int = 0  # the n-th job submitted (a recording names it: daemon.journal)


class Acquisitions:
    """One worker, its pending jobs, and their adoption into ``pipeline`` on the loop."""

    def __init__(self, pipeline: Any, kind: str = WORKER_KIND,
                 budget_s: float = ACQUIRE_BUDGET_S) -> None:
        self.pipeline = pipeline
        self.kind = kind
        self.budget_s = budget_s
        self.adopted = 0
        self.dropped = 0
        self._executor: Executor | None = None
        self._thread_pool: Executor | None = None  # meanwhile the process starts
        self._warm: Future[bool] | None = None
        self._pending: list[_Pending] = []
        #: told ``(event, fields)`` of every job submitted, taken, dropped (a recording's
        #: journal, ``daemon.journal``, so a replay adopts each result at the same frame)
        self.on_event: Callable[[str, dict[str, Any]], None] | None = None
        #: an automatic acquisition is moot once this many targets are tracked
        self.auto_targets = 1
        self._jobs = 0

    # ------------------------------------------------------------------ the worker
    def _pool(self) -> Executor:
        if self._executor is None:
            if self.kind == "process":
                ctx = mp_context(["daemon.tracker.tracker"])
                self._executor = ProcessPoolExecutor(1, mp_context=ctx,
                                                     initializer=_process_init)
            else:
                self._executor = ThreadPoolExecutor(1, "acquire", initializer=_thread_init)
        return self._executor

    def start(self) -> None:
        """Start the worker now (a process takes a while to import numpy and OpenCV)."""
        if self._warm is None:
            with stop_signals_blocked():  # the forkserver and the worker start here
                self._warm = self._pool().submit(_warm)

    def _ready_pool(self) -> Executor:
        """The worker process once it runs; until then (seconds on a loaded machine) a
        thread, so the first acquisitions do not wait for it."""
        self.start()
        assert self._warm is not None
        if self.kind != "process" or self._warm.done():
            return self._pool()
        if self._thread_pool is None:
            self._thread_pool = ThreadPoolExecutor(1, "acquire", initializer=_thread_init)
        return self._thread_pool

    def close(self, timeout_s: float = 1.0) -> None:
        """Drop the pending jobs and stop the worker (a running job is not waited for)."""
        for p in self._pending:
            p.future.cancel()
        self._pending = []
        for pool in (self._executor, self._thread_pool):
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
        self._executor = self._thread_pool = self._warm = None

    # ------------------------------------------------------------------ jobs
    def busy(self, what: str | None = None) -> bool:
        return any(what is None or p.what == what for p in self._pending)

    def in_flight(self, target_id: int) -> bool:
        return any(p.job.target_id == target_id for p in self._pending)

    def submit(self, job: AcquireJob, what: str, now_s: float | None = None) -> bool:
        """Hand ``job`` to the worker; False when too many are waiting."""
        if len(self._pending) >= MAX_PENDING:
            log.warning("acquisition refused: %d already under way", len(self._pending))
            return False
        with stop_signals_blocked():  # a worker process (re)started here inherits the mask
            fut = self._ready_pool().submit(compute_acquisition, job)
        self._jobs += 1
        self._pending.append(_Pending(fut, job, what, time.monotonic() if now_s is None
                                      else now_s, self._jobs))
        self._tell("acquire_submit", self._pending[-1])
        return True

    def _tell(self, event: str, p: _Pending) -> None:
        if self.on_event is not None:
            self.on_event(event, {"job": p.job_id, "what": p.what, "target_id": p.job.target_id,
                                  "seed_xy": p.job.seed_xy})

    def cancel(self, target_id: int | None) -> None:
        """Forget the jobs for ``target_id`` (None: all): it was released meanwhile."""
        keep = []
        for p in self._pending:
            if target_id is None or p.job.target_id == target_id:
                p.future.cancel()
            else:
                keep.append(p)
        self._pending = keep

    def reacquire(self, frame: Any) -> None:
        """Start a re-acquisition for every lost target the tracker asked for (one each)."""
        for tid in self.pipeline.take_reacquire_wanted():
            if self.in_flight(tid):
                continue
            job = self.pipeline.reacquire_job(tid, frame)
            if job is not None:
                self.submit(job, "reacquire")

    def adopt_ready(self, now_s: float) -> int:
        """Adopt every finished job (between frames, on the loop); drop those over budget."""
        if not self._pending:
            return 0
        done, keep = [], []
        for p in self._pending:
            (done if p.future.done() else keep).append(p)
            if not p.future.done() and now_s - p.t_submit_s > self.budget_s:
                keep.pop()
                p.future.cancel()
                self.dropped += 1
                self._tell("acquire_dropped", p)
                log.warning("%s acquisition dropped: not done within its %.0f ms budget",
                            p.what, self.budget_s * 1e3)
        self._pending = keep
        for p in done:
            self._adopt(p)
        return len(done)

    def _adopt(self, p: _Pending) -> None:
        self._tell("acquire_taken", p)
        try:
            out = p.future.result()
        except Exception as err:  # a worker that died, or a bug in the pure step: fail safe
            log.error("%s acquisition failed in the worker: %s: %s", p.what,
                      type(err).__name__, err)
            return
        if p.what == "auto" and len(list(self.pipeline.targets)) >= self.auto_targets:
            return  # targets were acquired meanwhile (a seed): the search is moot
        try:
            r = self.pipeline.adopt(p.job, out)
        except (SonotrackError, ValueError) as err:
            log.warning("%s acquisition not adopted: %s", p.what, err)
            return
        self.adopted += 1
        _log_adopted(p, r)


def _log_adopted(p: _Pending, r: Any) -> None:
    if p.what == "seed" and p.job.seed_xy is not None:
        x, y = p.job.seed_xy
        log.info("acquire at (%.1f, %.1f) px: target %d %s", x, y, r.target_id,
                 r.reason or r.status)
    elif p.what == "auto" and r.valid is False and r.reason == "acquired":
        log.info("target %d acquired automatically", r.target_id)
    elif p.what == "reacquire":
        log.debug("target %d: %s", r.target_id, r.reason)
