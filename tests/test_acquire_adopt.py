"""An acquisition in two steps: the pure compute (a worker's) and the adopt (the loop's).

The worker sees the other targets as of when the job was made; the adopt step re-checks
overlap with the targets as they are now, so a region taken meanwhile is refused; a region
found frames before it is adopted is followed to where the target is then.
"""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from test_acquire import _discs_in_speckle

from daemon.config import settings_from_dict
from daemon.drivers.phantom import render
from daemon.tracker.tracker import compute_acquisition
from daemon.tracking import TrackingPipeline


def _pipeline() -> TrackingPipeline:
    return TrackingPipeline(settings_from_dict({"feature_log": {"enabled": False}}, "test"))


def _truth(frame_truth, kind: str):
    return next(t for t in frame_truth if t.kind == kind)


def test_compute_then_adopt_equals_acquiring_at_once() -> None:
    img, truth = render("distractor", 5, 1)
    t = _truth(truth, "target")
    a, b = _pipeline(), _pipeline()
    a.acquire_seed(img, t.cx_px, t.cy_px, 0)
    job = b.seed_job(img, (t.cx_px, t.cy_px), 0)
    out = pickle.loads(pickle.dumps(compute_acquisition(pickle.loads(pickle.dumps(job)))))
    r = b.adopt(job, out)  # through a pickle both ways, as a worker process would
    assert r.target_id == 0 and r.reason == "acquired"
    qa, qb = a.tracker._targets[0].q, b.tracker._targets[0].q
    np.testing.assert_allclose(qa, qb)
    # the region found is the target's (ground truth)
    fa = a.process(_frame(img))[0]
    assert abs(fa.cx_px - t.cx_px) < 3 and abs(fa.cy_px - t.cy_px) < 3


def test_a_region_taken_while_the_job_ran_is_refused_at_adoption() -> None:
    img, truth = render("distractor", 5, 1)
    t = _truth(truth, "target")
    p = _pipeline()
    job = p.seed_job(img, (t.cx_px, t.cy_px), 3)  # made before target 0 existed
    out = compute_acquisition(job)
    assert out.acq.ok
    p.acquire_seed(img, t.cx_px, t.cy_px, 0)  # meanwhile: a seed on the same region
    r = p.adopt(job, out)
    assert r.target_id == 3 and "taken meanwhile" in r.reason
    assert p.targets == [0]
    # a region apart from it is adopted
    d = _truth(truth, "distractor")
    job = p.seed_job(img, (d.cx_px, d.cy_px), 1)
    assert p.adopt(job, compute_acquisition(job)).reason == "acquired"
    assert p.targets == [0, 1]


def test_a_reacquisition_for_a_target_released_meanwhile_is_dropped() -> None:
    img, truth = render("distractor", 5, 1)
    t = _truth(truth, "target")
    p = _pipeline()
    p.acquire_seed(img, t.cx_px, t.cy_px, 0)
    p.tracker._targets[0].status = "lost"
    job = p.reacquire_job(0, img)
    assert job is not None and job.window is not None
    out = compute_acquisition(job)
    p.release(0)
    r = p.adopt(job, out)
    assert "released or tracked meanwhile" in r.reason and p.targets == []


def _frame(img):
    from daemon.frames import Frame

    return Frame(image=img, seq=0, t_capture_s=0.0)


@pytest.mark.parametrize("stepped", [False, True])
@pytest.mark.parametrize("lag_frames", [0, 4, 8, 12])
def test_a_result_adopted_frames_later_follows_the_target_there(lag_frames: int,
                                                                stepped: bool) -> None:
    """The worker's answer comes frames after the job's frame (5-15 on a loaded machine):
    the lateral phantom's target, 2.5-3.5 px a frame there, is 10-40 px from the region
    found. Followed to the frame it is adopted on, it is tracked and valid from its first
    frame, on the truth (before, beyond ~8 frames, the refinement grew into it from one
    side, was taken for a spill and lost, and the loop of late re-acquisitions went on).
    Stepped: the frames in between went through the tracker, which counts them (its search
    reaches 12 px a frame of that lag); not: it did not see them (no target yet), 60 px."""
    first = 30  # mid-sweep: the target moves fastest
    img, truth = render("lateral", first, 1)
    p = _pipeline()
    job = p.seed_job(img, (truth[0].cx_px, truth[0].cy_px), 0)
    out = compute_acquisition(job)
    later, now = render("lateral", first + lag_frames, 1)
    moved_px = abs(now[0].cx_px - truth[0].cx_px)
    assert moved_px >= 2.5 * lag_frames  # the case is what it says
    if stepped:  # the tracker stepped through the frames meanwhile (a lost target's case)
        for k in range(1, lag_frames):
            p.process(_frame(render("lateral", first + k, 1)[0]))
    assert p.adopt(job, out).reason == "acquired"
    for k in range(3):
        im, tr = render("lateral", first + lag_frames + k, 1)
        f = p.process(_frame(im if k else later))[0]
        assert f.valid, (k, f.status, f.reason)
        assert math.hypot(f.cx_px - tr[0].cx_px, f.cy_px - tr[0].cy_px) < 1.5, (k, f)


def test_following_a_region_into_frames_it_is_not_in_gives_nothing() -> None:
    from daemon.tracker.follow import displacement_px

    img, truth = render("lateral", 30, 1)
    t = truth[0]
    u = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    points = np.stack([t.cx_px + t.a_px * np.cos(u), t.cy_px + t.b_px * np.sin(u)], 1)
    assert displacement_px(img, img, points, 40.0) == (0.0, 0.0)
    flat = np.full_like(img, 128)
    assert displacement_px(img, flat, points, 40.0) is None  # nothing correlates
    noise = np.random.default_rng(3).integers(0, 256, img.shape, dtype=np.uint8)
    assert displacement_px(img, noise, points, 40.0) is None


def test_a_late_region_is_not_followed_onto_another_target() -> None:
    """Two like dark discs 52 px apart; target 0 tracks the right one; a seed job for the
    left one is adopted six frames later, when the left disc has gone out of reach: the best
    match within reach is target 0's disc, and following there would track one disc twice
    (it did, valid, before the follow checked the other targets); the region stays put."""
    before = _discs_in_speckle([(220, 240, 22), (272, 240, 22)], seed=5)
    after = _discs_in_speckle([(220, 380, 22), (272, 240, 22)], seed=6)
    p = _pipeline()
    assert p.acquire_seed(before, 272, 240).target_id == 0
    p.process(_frame(before))
    job = p.seed_job(before, (220, 240), 1)
    out = compute_acquisition(job)
    assert out.acq.ok, out.acq.reason
    for _ in range(5):
        p.process(_frame(after))
    assert p.adopt(job, out).reason == "acquired"
    a, b = p.process(_frame(after))
    assert b.target_id == 1
    assert math.hypot(b.cx_px - a.cx_px, b.cy_px - a.cy_px) > 20.0, (a, b)
    assert not b.valid or math.hypot(b.cx_px - 272, b.cy_px - 240) > 20.0
