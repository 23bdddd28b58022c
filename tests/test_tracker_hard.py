"""The issue's bounds on the phantom's hard cases and the pymust samples, each tracked from a
seed at the first frame's true centre (no time budget, so the figures do not depend on load).

The figures are those ``make bench`` prints (``bench/hard_cases.py``). Where a bound does not
hold yet the case is marked xfail (not strict) with the figure measured at the last commit.
"""

from __future__ import annotations

import sys
from functools import cache
from pathlib import Path

import pytest

# the figures come from the bench's own code (bench/ is not an installed package)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.hard_cases import (  # noqa: E402
    SAMPLE_CASES,
    SAMPLES,
    CaseRun,
    phantom_frames,
    sample_frames,
    track,
)
from daemon.drivers.phantom import HARD_CASES  # noqa: E402

# whole simulated sequences through the tracker (tens of seconds of CPU): integration
pytestmark = pytest.mark.integration

DIRECTIONS = ("up", "down", "left", "right")
UP_TO_8 = [f"move_{d}_{v}" for d in DIRECTIONS for v in (2, 5, 8)]
AT_12 = [f"move_{d}_12" for d in DIRECTIONS]

# Cases beyond reach by design (excluded from the 90 % bound, never from "no wrong-valid"):
# none so far; every hard case is one a robot may meet.
BEYOND_REACH: dict[str, str] = {}

# Bounds that do not hold yet at the last commit, with the figure measured then.
NOT_YET: dict[str, str] = {
    "neighbour_overlap": "58 % valid and within bounds, 2 frames lost (no wrong-valid frame: "
    "the quality keeps it not valid while the contour grows into the neighbour)",
    "neighbour_below": "80 % valid and within bounds, 1 frame lost, centroid max 9.7 px on a "
    "not-valid frame (no wrong-valid frame)",
    "radius_10": "area 15 % small (median; max 23 %): 0 % valid (the quality keeps it not "
    "valid: no wrong-valid frame); the displayed edge sits ~0.9 px inside the true one",
    "radius_10_still": "as radius_10: area 14 % small (max 26 %), 0 % valid",
}
NOT_YET_WRONG: dict[str, str] = {}
NOT_YET_LOOPS: dict[str, str] = {}
NOT_YET_SAMPLES: dict[str, str] = {
    "sample01_irregular": "centroid median 1.17 px (lag -0.96 px), max 1.30 px",
    "sample02_two_targets[1]": "centroid median 0.58 px, max 0.59 px",
}


@cache
def run_case(name: str) -> CaseRun:
    if name in SAMPLE_CASES:
        if not SAMPLES.is_dir():
            pytest.skip(f"shared sample data not found at {SAMPLES}")
        return track(name, sample_frames(*SAMPLE_CASES[name]))
    return track(name, phantom_frames(name))


def xfail_for(names: list[str], why: dict[str, str]) -> list:
    return [
        pytest.param(n, marks=pytest.mark.xfail(strict=False, reason=why[n])) if n in why else n
        for n in names
    ]


def summary(r: CaseRun) -> str:
    return (
        f"{r.name}: lag {r.lag_px:+.2f}, centroid median {r.centroid_median_px:.2f} max "
        f"{r.centroid_max_px:.2f} px, area max {100 * r.area_max:.1f} %, valid "
        f"{100 * r.valid_fraction:.0f} %, ok {100 * r.ok_fraction:.0f} %, wrong-valid "
        f"{r.wrong_valid}, lost {r.lost_frames}"
    )


@pytest.mark.parametrize("name", xfail_for(UP_TO_8, NOT_YET))
def test_motion_up_to_8_px_a_frame(name: str) -> None:
    r = run_case(name)
    assert r.acquired, r.reason
    assert r.lost_frames == 0, summary(r)
    assert r.centroid_median_px <= 0.5 and r.centroid_max_px <= 1.5, summary(r)
    assert r.area_max <= 0.06, summary(r)


@pytest.mark.parametrize("name", xfail_for(AT_12, NOT_YET))
def test_motion_at_12_px_a_frame(name: str) -> None:
    r = run_case(name)
    assert r.acquired, r.reason
    assert r.lost_frames == 0 and r.centroid_max_px <= 3.0, summary(r)


@pytest.mark.parametrize("name", xfail_for(list(HARD_CASES), NOT_YET_WRONG))
def test_never_valid_and_wrong(name: str) -> None:
    """The product's promise: no frame published valid with its centroid more than 3 px or
    its area more than 15 % off the truth, in any hard case."""
    r = run_case(name)
    assert r.acquired, r.reason
    assert r.wrong_valid == 0, summary(r)


@pytest.mark.parametrize("name", xfail_for(list(HARD_CASES), NOT_YET))
def test_mostly_valid_and_within_bounds(name: str) -> None:
    r = run_case(name)
    assert r.acquired, r.reason
    if name not in BEYOND_REACH:
        assert r.ok_fraction >= 0.9, summary(r)


@pytest.mark.parametrize("name", xfail_for(list(HARD_CASES), NOT_YET_LOOPS))
def test_reacquisition_does_not_loop(name: str) -> None:
    """A target re-acquired and lost again on its first frame, over and over, is the loop the
    issue saw; two in a row is the most the re-acquisition guard allows."""
    r = run_case(name)
    assert r.reacquisition_cycles <= 2, (summary(r), r.statuses)


@pytest.mark.parametrize("name", xfail_for(list(SAMPLE_CASES), NOT_YET_SAMPLES))
def test_pymust_samples_from_a_seed(name: str) -> None:
    r = run_case(name)
    assert r.acquired, r.reason
    assert r.lost_frames == 0 and r.valid.all(), summary(r)
    assert r.centroid_median_px <= 0.5 and r.centroid_max_px <= 1.5, summary(r)
    assert r.area_median <= 0.025, summary(r)
