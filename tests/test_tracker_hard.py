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

DIRECTIONS = ("up", "down", "left", "right")
UP_TO_8 = [f"move_{d}_{v}" for d in DIRECTIONS for v in (2, 5, 8)]
AT_12 = [f"move_{d}_12" for d in DIRECTIONS]

# Cases beyond reach by design (excluded from the 90 % bound, never from "no wrong-valid"):
# none so far; every hard case is one a robot may meet.
BEYOND_REACH: dict[str, str] = {}

# Bounds that do not hold yet at the last commit, with the figure measured then.
NOT_YET: dict[str, str] = {
    "neighbour_overlap": "the first frame's evolution takes the overlapping neighbour "
    "(centroid 14-17 px off); 15 wrong-valid frames, 22 % valid and within bounds",
    "neighbour_below": "as neighbour_overlap, below: 21 wrong-valid frames, 2 % within bounds",
    "radius_10": "area error 14-23 % (6 harmonics on a 63 px boundary): 0 % valid (quality "
    "keeps it invalid: no wrong-valid frame)",
    "radius_10_still": "as radius_10: area error 13-21 %, 0 % valid",
    "combo_radius_15_right_8": "89 % valid and within bounds, 1 frame lost (area 8-11 % small)",
}
NOT_YET_LOOPS: dict[str, str] = {
    "radius_10_still": "4 re-acquisitions in a row each lost on its first frame (contour left "
    "the image area, intersects itself): acquire.ReacquireGuard is not wired into tracker.py "
    "yet",
}
NOT_YET_SAMPLES: dict[str, str] = {
    "sample01_irregular": "centroid median 1.17 px (lag -0.96 px), max 1.30 px",
    "sample02_two_targets[1]": "centroid median 0.58 px, max 0.60 px",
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


@pytest.mark.parametrize("name", xfail_for(list(HARD_CASES), NOT_YET))
def test_never_valid_and_wrong_and_mostly_valid(name: str) -> None:
    r = run_case(name)
    assert r.acquired, r.reason
    assert r.wrong_valid == 0, summary(r)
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
