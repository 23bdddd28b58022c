"""The acquisition worker process's answer: an image area the tracker already holds is not
sent back (1.5 MB less across the pipe), and adopting the slimmer answer gives the same target
and keeps the tracker's own area; the pool's wake-up pipe is not closed under a write (the
exit race of CPython 3.11's pool)."""

from __future__ import annotations

import contextlib
import os
import pickle
import threading
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from daemon.acquirer import Acquisitions, area_digest, compute_in_worker, guard_exit_race
from daemon.config import settings_from_dict
from daemon.drivers.phantom import render
from daemon.tracking import TrackingPipeline

pytestmark = pytest.mark.unit


def _pipeline() -> TrackingPipeline:
    return TrackingPipeline(settings_from_dict({"feature_log": {"enabled": False}}, "test"))


def _seeded(img: np.ndarray, truth) -> TrackingPipeline:
    t = next(t for t in truth if t.kind == "target")
    p = _pipeline()
    p.acquire_seed(img, t.cx_px, t.cy_px, 0)
    return p


def test_an_area_the_tracker_holds_is_not_sent_back_and_adopting_gives_the_same_target() -> None:
    img, truth = render("distractor", 5, 1)
    a, b = _seeded(img, truth), _seeded(img, truth)
    known = Acquisitions(b)._known_area()
    assert known is not None and known == area_digest(b.tracker._roi)
    job_a, job_b = a.seed_job(img, None, 7), b.seed_job(img, None, 7)  # automatic: whole frame
    full = compute_in_worker(job_a)  # nothing known: the area comes back
    slim = compute_in_worker(job_b, known)
    assert full.roi is not None and full.roi_depth is not None
    assert slim.roi is None and slim.roi_depth is None
    assert len(pickle.dumps(slim)) < len(pickle.dumps(full)) / 10
    held = b.tracker._roi
    ra, rb = a.adopt(job_a, full), b.adopt(job_b, slim)
    assert (ra.target_id, ra.reason) == (rb.target_id, rb.reason) == (7, "acquired")
    np.testing.assert_allclose(a.tracker._targets[7].q, b.tracker._targets[7].q)
    assert b.tracker._roi is held  # kept: equal to what the worker found
    np.testing.assert_array_equal(a.tracker._roi, b.tracker._roi)


def test_another_area_is_sent_back() -> None:
    img, truth = render("distractor", 5, 1)
    p = _seeded(img, truth)
    other = area_digest(np.zeros_like(p.tracker._roi))
    out = compute_in_worker(p.seed_job(img, None, 7), other)
    assert out.roi is not None and area_digest(out.roi) == area_digest(p.tracker._roi)


def test_the_pools_wake_up_pipe_is_not_closed_under_a_write_in_progress() -> None:
    """The exit race of CPython 3.11's pool, made to happen: a wake-up write blocks (its pipe
    full), the manager thread's close comes meanwhile; it must wait for the write (unguarded,
    it closes the descriptor under it: the "Bad file descriptor" seen at exit)."""
    pool = ProcessPoolExecutor(1)
    try:
        guard_exit_race(pool)
        wake = pool._executor_manager_thread_wakeup
        fd = wake._writer.fileno()
        os.set_blocking(fd, False)
        with contextlib.suppress(BlockingIOError):
            while True:
                os.write(fd, b"x" * 4096)
        os.set_blocking(fd, True)
        errors: list[BaseException] = []
        writing, closed = threading.Event(), threading.Event()

        def write() -> None:
            writing.set()
            try:
                wake.wakeup()
            except BaseException as err:  # noqa: BLE001 - the test reports it
                errors.append(err)

        def close() -> None:
            wake.close()
            closed.set()

        writer = threading.Thread(target=write, daemon=True)
        writer.start()
        assert writing.wait(5.0)
        closer = threading.Thread(target=close, daemon=True)
        # the writer holds the lock once it writes: the close must not get past it
        deadline = time.monotonic() + 5.0
        while not wake._lock.locked() and time.monotonic() < deadline:
            writing.wait(0.01)
        assert wake._lock.locked(), "the wake-up write never took the lock"
        closer.start()
        assert not closed.wait(0.3), "the pipe was closed under a write in progress"
        reader = os.dup(wake._reader.fileno())  # drain it: the write completes, then the close
        try:
            os.set_blocking(reader, False)
            deadline = time.monotonic() + 5.0
            while not closed.is_set() and time.monotonic() < deadline:
                with contextlib.suppress(BlockingIOError):
                    os.read(reader, 65536)
                closed.wait(0.01)
        finally:
            os.close(reader)
        writer.join(5.0)
        assert closed.is_set() and not writer.is_alive()
        assert errors == []
    finally:
        pool.shutdown(wait=False)
