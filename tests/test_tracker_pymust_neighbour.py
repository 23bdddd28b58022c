"""A target and a dark neighbour of its size overlapping its upper edge, physics-simulated
(pymust, tests/data/pymust_neighbour_above): the seeded acquisition parts the neighbour at the
waist, so no frame is published valid with the two taken together (before the acquisition
tried erosions deeper than two thirds of the inscribed radius, the contour took both: 31 px
off, area +93 %, every frame valid)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from daemon.config import Settings
from daemon.features import TargetStatus
from daemon.frames import Frame
from daemon.tracking import TrackingPipeline

pytestmark = pytest.mark.integration

DATA = Path(__file__).resolve().parent / "data" / "pymust_neighbour_above"
WRONG_CENTROID_PX = 3.0
WRONG_AREA = 0.15


def frames() -> list[tuple[np.ndarray, dict]]:
    truth = json.loads((DATA / "truth.json").read_text())
    cap = cv2.VideoCapture(str(DATA / "frames.avi"))
    out = []
    try:
        for rec in truth["frames"]:
            ok, img = cap.read()
            assert ok, "tests/data/pymust_neighbour_above/frames.avi ends early"
            out.append((np.ascontiguousarray(img[:, :, 0]), rec["target"]))
    finally:
        cap.release()
    return out


def test_overlapping_neighbour_is_parted_and_never_valid_and_wrong() -> None:
    seq = frames()
    pipe = TrackingPipeline(Settings())
    t0 = seq[0][1]
    res = pipe.acquire_seed(seq[0][0], t0["cx"], t0["cy"])
    assert res.target_id >= 0, res.reason
    published = 0
    for i, (img, t) in enumerate(seq):
        f = next(o for o in pipe.process(Frame(img, i, 0.0), None) if o.target_id == res.target_id)
        if f.status != TargetStatus.TRACKING or f.area_px <= 0:
            continue
        published += 1
        err_px = math.hypot(f.cx_px - t["cx"], f.cy_px - t["cy"])
        area = abs(f.area_px - t["area_px2"]) / t["area_px2"]
        # the contour holds the target alone (the merged pair is +93 % and 31 px off) ...
        assert area < 0.5 and err_px < 10.0, (i, err_px, area)
        # ... and whatever its accuracy, it is never published valid and wrong
        if f.valid:
            assert err_px <= WRONG_CENTROID_PX and area <= WRONG_AREA, (i, err_px, area)
    assert published >= 2
