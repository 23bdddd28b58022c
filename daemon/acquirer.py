"""Acquisitions off the loop's thread: seeds (Modbus, page), auto-acquisition, re-acquisition.

The tracker splits an acquisition in two (``daemon.tracker.tracker``): a pure ``compute`` on a
job (the frame, the seed, the other targets' contours when it was asked for) that runs in one
worker here, and a cheap ``adopt`` the loop applies between frames (it re-checks that the new
region does not lie on a target acquired or moved meanwhile). The loop goes on tracking the
other targets at its rate while a job runs. Each job has its own budget
(``ACQUIRE_BUDGET_S``): a result that comes later is dropped with one WARNING.

The worker is a process by default (``WORKER_KIND``; ``"thread"`` runs the same jobs in a
thread of the daemon; a thread takes them until the process runs, which takes seconds on a
loaded machine). ``bench/loop_stall.py`` measures both side by side (interleaved, one run),
with acquisitions on the loop as before and a baseline without: whole-frame acquisitions
(40-60 ms of CPU) while a target is tracked, with a CPU-bound process per core beside it. The
worst gap between publications around an acquisition, median over 9-12 (40 ms is one period;
the machine's other users made the load average 7-21): baseline 70 / 60 / 73 ms, on the loop
198 / 226 / 214, thread 88 / 144 / 126, process 72 / 94 / 134; the worst frame latency, median,
thread 59 / 71 / 115, process 40 / 52 / 71 ms (on a quieter machine, load 3-4: gap 41 baseline,
47 loop, 44 thread, 43 process). Why the thread costs the loop: its numpy and Python hold the
interpreter lock, and at its lower priority it is preempted while holding it, so the loop waits
for a thread that does not run; the process shares only the CPU (nice ``WORKER_NICE`` 5: at 10
more jobs missed their budget under that load, and the gaps were no better). What the loop still
pays: pickling the job (the frame, 311 kB; the pool's feeder thread, 0.2 ms), unpickling the
answer (10 kB: an image area equal to the one the tracker holds is not sent back,
``compute_in_worker``; 1.5 MB otherwise, up to 12 ms when its pages are fresh), the adopt
(0.2 ms) and, in the next tick, the new target's first refinement (three rounds in a wider
window: 12-16 ms of CPU whatever the budget; the tracker's).

A job submitted during a tick (a seed command, an automatic search, a re-acquisition) goes to
the worker only after that tick's vector is out (``hold``, ``flush``): the hand-off wakes the
pool's manager and feeder threads and the worker process, and a woken task may take the loop's
core before the frame is published. A soak's per-tick trace (``bench/tick_trace.py``: the loop
thread's CPU and run-queue wait) showed slow ticks made of 2-4 ms of the loop's own CPU and
20-140 ms on the run queue, on a machine shared with other users (load 7-14); side by side on
it (``bench/loop_stall.py``, seed commands) holding the jobs did not separate from the noise.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from daemon.childproc import lower_priority, mp_context, stop_signals_blocked
from daemon.errors import SonotrackError
from daemon.tracker.tracker import AcquireJob, AcquireOutcome, compute_acquisition

log = logging.getLogger("sonotrack.service")

#: "thread" or "process" (measured in bench/loop_stall.py: see the module docstring)
WORKER_KIND = "process"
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


def _process_init(nice: int = WORKER_NICE, daemon_pid: int | None = None) -> None:
    """Run in the worker process: stop signals ignored (the daemon stops it; a Ctrl-C or
    systemd's SIGTERM to the whole group must not print a traceback from it), low priority,
    OpenCV on one thread, and an end when the daemon ends."""
    import signal

    import cv2

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    lower_priority(nice)
    cv2.setNumThreads(1)
    if daemon_pid is not None:
        _exit_with(daemon_pid)


def _exit_with(daemon_pid: int) -> None:
    """End this worker when the daemon ends, however it ends: a daemon killed with SIGKILL
    cannot shut its pool down, and an orphaned worker would wait on its queue for ever
    (holding the daemon's stderr and the forkserver). A thread waits on a pidfd of the
    daemon (no polling; the daemon's pid cannot be reused under it)."""
    import os
    import select
    import threading

    try:
        pidfd = os.pidfd_open(daemon_pid)
    except OSError:  # already gone, or a kernel without pidfds
        pidfd = None
        if not _alive(daemon_pid):
            os._exit(0)

    def watch() -> None:
        if pidfd is not None:
            select.select([pidfd], [], [])
        else:
            while _alive(daemon_pid):
                time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="daemon-watch", daemon=True).start()


def _alive(pid: int) -> bool:
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def area_digest(roi: np.ndarray) -> bytes:
    """A digest of an image area (shape, type and pixels): equal areas, equal digests."""
    h = hashlib.blake2b(digest_size=16)
    h.update(repr((roi.shape, roi.dtype.str)).encode())
    h.update(np.ascontiguousarray(roi).data)
    return h.digest()


def compute_in_worker(job: AcquireJob, known_area: bytes | None = None) -> AcquireOutcome:
    """(in the worker process) ``compute_acquisition``; an image area equal to the one the
    tracker holds (``known_area``, its digest) is not sent back: 1.5 MB less to pickle and for
    the daemon to unpickle, and the tracker keeps its own (equal) arrays."""
    out = compute_acquisition(job)
    if known_area is not None and out.roi is not None and area_digest(out.roi) == known_area:
        return dataclasses.replace(out, roi=None, roi_depth=None)
    return out


def guard_exit_race(pool: ProcessPoolExecutor) -> None:
    """Put one lock around ``close`` and ``wakeup`` of ``pool``'s wake-up pipe.

    Why: CPython 3.11's pool lets its manager thread close that pipe while the interpreter's
    exit hook writes to it, unlocked ("Exception ignored ... OSError: [Errno 9] Bad file
    descriptor" on stderr at exit, now and then); 3.12 puts a lock there (gh-105829). This
    is that fix, for a pool made here; a no-op where the pipe has its lock already.
    """
    wake = getattr(pool, "_executor_manager_thread_wakeup", None)
    if wake is None or hasattr(wake, "_lock"):
        return
    lock = threading.Lock()
    close, wakeup = wake.close, wake.wakeup

    def locked_close() -> None:
        with lock:
            close()

    def locked_wakeup() -> None:
        with lock:
            wakeup()

    wake.close, wake.wakeup, wake._lock = locked_close, locked_wakeup, lock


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
        self.nice = WORKER_NICE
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
        self._area_of: Any = None  # the tracker's image area whose digest is kept
        self._area_digest: bytes | None = None
        #: while True (the loop sets it for a tick, until its vector is out) submitted jobs
        #: wait for ``flush``: the hand-off wakes the pool's two threads and the worker, which
        #: may take the loop's core before its frame is out
        self.hold = False
        self._unsent: list[_Pending] = []

    # ------------------------------------------------------------------ the worker
    def _pool(self) -> Executor:
        if self._executor is None:
            if self.kind == "process":
                ctx = mp_context(["daemon.tracker.tracker"])
                pool = ProcessPoolExecutor(1, mp_context=ctx, initializer=_process_init,
                                           initargs=(self.nice, os.getpid()))
                guard_exit_race(pool)
                self._executor = pool
            else:
                self._executor = ThreadPoolExecutor(1, "acquire", initializer=_thread_init)
        return self._executor

    def start(self) -> None:
        """Start the worker now (a process takes a while to import numpy and OpenCV)."""
        if self._warm is None:
            with stop_signals_blocked():  # the forkserver and the worker start here
                self._warm = self._pool().submit(_warm)

    def worker_ready(self) -> bool:
        """True once jobs go to the worker proper (a process that runs, or the thread)."""
        return self.kind != "process" or (self._warm is not None and self._warm.done())

    def _ready_pool(self) -> Executor:
        """The worker process once it runs; until then (seconds on a loaded machine) a
        thread, so the first acquisitions do not wait for it."""
        self.start()
        if self.worker_ready():
            return self._pool()
        if self._thread_pool is None:
            self._thread_pool = ThreadPoolExecutor(1, "acquire", initializer=_thread_init)
        return self._thread_pool

    def close(self) -> None:
        """Drop the pending jobs and stop the worker (a running job is not waited for)."""
        for p in self._pending:
            p.future.cancel()
        self._pending = []
        self._unsent = []
        for pool in (self._executor, self._thread_pool):
            if pool is not None:  # its end at the interpreter's exit: ``guard_exit_race``
                pool.shutdown(wait=False, cancel_futures=True)
        self._executor = self._thread_pool = self._warm = None

    # ------------------------------------------------------------------ jobs
    def busy(self, what: str | None = None) -> bool:
        return any(what is None or p.what == what for p in self._pending)

    def in_flight(self, target_id: int) -> bool:
        return any(p.job.target_id == target_id for p in self._pending)

    def submit(self, job: AcquireJob, what: str, now_s: float | None = None) -> bool:
        """Hand ``job`` to the worker (while ``hold``: at the next ``flush``); False when too
        many are waiting."""
        if len(self._pending) >= MAX_PENDING:
            log.warning("acquisition refused: %d already under way", len(self._pending))
            return False
        self._jobs += 1
        p = _Pending(Future(), job, what, time.monotonic() if now_s is None else now_s,
                     self._jobs)
        self._pending.append(p)
        self._tell("acquire_submit", p)
        if self.hold:
            self._unsent.append(p)
        else:
            self._send(p)
        return True

    def flush(self) -> None:
        """Send the jobs held back during the loop's tick (called once its vector is out)."""
        while self._unsent:
            p = self._unsent.pop(0)
            if not p.future.cancelled():
                self._send(p)

    def _send(self, p: _Pending) -> None:
        """The hand-off proper: it wakes the pool's threads and the worker (see ``hold``)."""
        with stop_signals_blocked():  # a worker process (re)started here inherits the mask
            pool = self._ready_pool()
            try:
                if isinstance(pool, ProcessPoolExecutor):
                    p.future = pool.submit(compute_in_worker, p.job, self._known_area())
                else:
                    p.future = pool.submit(compute_acquisition, p.job)
            except RuntimeError as err:  # a broken or shut pool: adopting it logs the error
                p.future.set_exception(err)

    def _tell(self, event: str, p: _Pending) -> None:
        if self.on_event is not None:
            self.on_event(event, {"job": p.job_id, "what": p.what, "target_id": p.job.target_id,
                                  "seed_xy": p.job.seed_xy})

    def _known_area(self) -> bytes | None:
        """The digest of the image area the tracker holds (kept while it holds the same
        array: computed about once per area, 0.1 ms)."""
        area = getattr(getattr(self.pipeline, "tracker", None), "_roi", None)
        if not isinstance(area, np.ndarray):
            return None
        if area is not self._area_of:
            self._area_of, self._area_digest = area, area_digest(area)
        return self._area_digest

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
