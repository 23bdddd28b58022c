"""``MultiTracker.step(iteration_limits=...)``: a target cut after N iterations in all (over
the rounds of a fresh contour too) ends exactly where a deadline cut it after N iterations,
so a replay reproduces a live run's budget cut-offs bit for bit."""

from __future__ import annotations

import time

import numpy as np
import pytest

from daemon.config import Settings
from daemon.drivers.phantom import render
from daemon.tracker.tracker import MultiTracker
from daemon.tracking import track_params

pytestmark = pytest.mark.unit


def _tracker(frame: np.ndarray) -> MultiTracker:
    t = MultiTracker(track_params(Settings()))
    tid, acq = t.acquire_seed(frame, (235.0, 235.0))
    assert tid == 0, acq.reason
    return t


def test_recorded_limits_reproduce_deadline_cuts_exactly() -> None:
    frames = [render("distractor", i, 1)[0] for i in range(6)]
    live, again = _tracker(frames[0]), _tracker(frames[0])
    cut = 0
    for k, f in enumerate(frames):
        # a deadline that cuts the first (fresh, several rounds) frame, and every other
        budget_s = 0.0003 if k % 2 == 0 else None
        (r,) = live.step(f, None if budget_s is None else time.perf_counter() + budget_s)
        limits = {r.target_id: r.iterations} if r.stop == "budget" else None
        cut += limits is not None
        (s,) = again.step(f, None, limits)
        assert (s.stop, s.iterations, s.status) == (r.stop, r.iterations, r.status)
        assert np.array_equal(s.q, r.q) and s.quality == r.quality
    assert cut >= 1, "no frame was cut: nothing compared"


def test_without_the_limits_a_cut_frame_differs() -> None:
    f = render("distractor", 0, 1)[0]
    live, free = _tracker(f), _tracker(f)
    (r,) = live.step(f, time.perf_counter() + 0.0005)  # a fresh contour needs far more
    assert r.stop == "budget"
    (s,) = free.step(f)
    assert s.iterations > r.iterations and not np.array_equal(s.q, r.q)
