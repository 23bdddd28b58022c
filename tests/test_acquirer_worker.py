"""The acquisition worker process's answer: an image area the tracker already holds is not
sent back (1.5 MB less across the pipe), and adopting the slimmer answer gives the same target
and keeps the tracker's own area."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from daemon.acquirer import Acquisitions, area_digest, compute_in_worker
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
