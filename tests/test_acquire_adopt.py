"""An acquisition in two steps: the pure compute (a worker's) and the adopt (the loop's).

The worker sees the other targets as of when the job was made; the adopt step re-checks
overlap with the targets as they are now, so a region taken meanwhile is refused.
"""

from __future__ import annotations

import pickle

import numpy as np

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
