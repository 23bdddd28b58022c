"""``MultiTracker.step(iteration_limits=...)``: a target cut after N iterations in all (over
the rounds of a fresh contour too) ends exactly where a deadline cut it after N iterations,
so a replay reproduces a live run's budget cut-offs bit for bit."""

from __future__ import annotations

import copy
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


def _turned(n_frames: int) -> tuple[MultiTracker, list[np.ndarray]]:
    """A tracker through the frames of ``turn_down_12`` before it turns back, and the rest."""
    frames = [render("turn_down_12", i, 1)[0] for i in range(n_frames)]
    truths = render("turn_down_12", 0, 1)[1]
    t = MultiTracker(track_params(Settings()))
    start = next(x for x in truths if x.kind == "target")
    tid, acq = t.acquire_seed(frames[0], (start.cx_px, start.cy_px))
    assert tid == 0, acq.reason
    return t, frames


TURN_FRAME = 15  # the first frame of turn_down_12 back the other way (12 px a frame)


def test_a_turn_is_evolved_again_from_where_the_target_was_and_a_cut_there_is_exact() -> None:
    """At the turn the prediction misses by 24 px and the result is doubtful, so the
    tracker evolves again from the unmoved contour (more iterations than a frame alone):
    cut inside that second evolution by a recorded limit the frame stops by the budget, not
    valid, with the first evolution's contour; a deadline that cuts it anywhere is
    reproduced by the limit it recorded."""
    t, frames = _turned(TURN_FRAME + 1)
    for f in frames[:TURN_FRAME]:
        t.step(f)
    free, cut = copy.deepcopy(t), copy.deepcopy(t)
    (r,) = free.step(frames[TURN_FRAME])
    assert r.stop == "converged" and r.valid
    (s,) = cut.step(frames[TURN_FRAME], None, {0: r.iterations - 1})
    assert s.stop == "budget" and not s.valid and not np.array_equal(s.q, r.q)
    compared = 0
    for budget_s in (0.0005, 0.001, 0.002, 0.003, 0.004, 0.006):
        live, again = copy.deepcopy(t), copy.deepcopy(t)
        (a,) = live.step(frames[TURN_FRAME], time.perf_counter() + budget_s)
        limits = {0: a.iterations} if a.stop == "budget" else None
        (b,) = again.step(frames[TURN_FRAME], None, limits)
        assert (b.stop, b.iterations, b.valid) == (a.stop, a.iterations, a.valid)
        assert np.array_equal(b.q, a.q)
        compared += limits is not None
    assert compared >= 1, "no budget cut the frame: nothing compared"
