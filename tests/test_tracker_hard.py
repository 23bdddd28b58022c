"""The issue's bounds on the phantom's hard cases and the pymust samples, each tracked from a
seed at the first frame's true centre (no time budget, so the figures do not depend on load).

The figures are those ``make bench`` prints (``bench/hard_cases.py``). Where a bound does not
hold yet the case is marked xfail (not strict) with the figure measured at the last commit.
"""

from __future__ import annotations

import math
import sys
from functools import cache
from pathlib import Path

import pytest

# the figures come from the bench's own code (bench/ is not an installed package)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.hard_cases import (  # noqa: E402
    SAMPLE_CASES,
    SAMPLE_NEIGHBOUR_CASES,
    SAMPLE_TURN_CASES,
    SAMPLES,
    CaseRun,
    neighbour_frames,
    phantom_frames,
    sample_frames,
    track,
    turned_frames,
)
from daemon.config import Settings  # noqa: E402
from daemon.drivers.phantom import HARD_CASES  # noqa: E402
from daemon.drivers.phantom.cases import DIAGONAL_CASES, TURN_SPEEDS_PX  # noqa: E402
from daemon.frames import Frame  # noqa: E402
from daemon.tracking import TrackingPipeline  # noqa: E402

# whole simulated sequences through the tracker (tens of seconds of CPU): integration
pytestmark = pytest.mark.integration

DIRECTIONS = ("up", "down", "left", "right")
UP_TO_8 = [f"move_{d}_{v}" for d in DIRECTIONS for v in (2, 5, 8)]
AT_12 = [f"move_{d}_12" for d in DIRECTIONS]
# the oblique cases (across and in depth at once), by their speed
UP_TO_8 += [f"move_{d}_{v}" for d, v in DIAGONAL_CASES if v <= 8]
AT_12 += [f"move_{d}_{v}" for d, v in DIAGONAL_CASES if v == 12]
# turned back at once at 8 and 12 px a frame (the prediction misses by 16 and 24 px)
AT_12 += [f"turn_{d}_{v}" for d in DIRECTIONS for v in TURN_SPEEDS_PX]

# Cases beyond reach by design (excluded from the 90 % bound, never from "no wrong-valid";
# they keep a floor against regressions). The neighbour is a dark disc as dark as the target
# and overlaps its edge by 8 px: the target's boundary across the overlap is not in the image
# (one dark region), so the frames where the contour bulges into the lens cannot be told
# from the target's own edge and go not valid (quality: touch growth, edge support).
BEYOND_REACH: dict[str, tuple[float, str]] = {
    "neighbour_below": (0.65, "68 % valid and within bounds, 1 frame lost, 0 wrong-valid"),
    # a 15 px target at -8 dB (contrast-to-noise 6-13 on the smoothed image, frame by frame):
    # its area errs up to 16 % in frames whose evidence is clean, so only the frames of the
    # better contrast-to-noise go valid (the quality's size factor), and the first tracked
    # frame runs away (a loop forms on a dark speckle beside it): lost and re-acquired
    "combo_radius_15_m8_down_left_5": (
        0.3, "39 % valid and within bounds, 1 frame lost, 0 wrong-valid (area up to 16 % off)"),
}

# Bounds that do not hold yet at the last commit, with the figure measured then.
NOT_YET: dict[str, str] = {
    "radius_10": "area 8.9 % small (median; per frame -17 .. +5 %) with the blur-inset "
    "correction (edgebias; 14.9 % median, 23.2 % max without): 0 % valid, the quality's size "
    "factor refuses a radius under ~12 px (a 1 px edge error is 20 % of the area; the "
    "speckle's scatter alone spans +-8 %), no wrong-valid frame. The residual is a straight-"
    "edge inset (0.3-0.45 px, the same at radii 10-40 in a speckle model too, so 2 d / r of "
    "the area) that the level crossing of log-compressed speckle puts there and that differs "
    "between renderers (about 0 on the pymust samples), plus a slowly wandering speckle "
    "error of 6-8 % (sd) that no frame's evidence shows: fewer harmonics (3, 4), less "
    "smoothing or other levels do not narrow it. Not the phantom's alone: 40 pymust "
    "realisations of radius 8-12 px (frozen speckle) are off by -12 .. +32 % (radius 10: sd "
    "12 %) at the same contrast-to-noise, edge noise, blur and support as those within 3 % "
    "(tests/test_tracker_small.py); frozen, radius_10's seeds 1-4 are -11 .. -16 % off",
    "radius_10_still": "as radius_10: area 7.8 % small (per frame -19 .. +20 %), 0 % valid",
}
NOT_YET_WRONG: dict[str, str] = {}
NOT_YET_LOOPS: dict[str, str] = {}
# The pymust samples' speckle is frozen (one realisation, moved rigidly), so an error set by
# it is the same in every frame. Checked against the conventions: the truth's centroid is the
# polygon's area centroid (shoelace, to 4e-4 px), integer canvas coordinates are pixel
# centres in the truth as in the tracker (OpenCV sampling), pymust itself places a point
# scatterer at its exact depth and lateral position on that grid (envelope peak within
# 0.002 mm: no axial or half-pixel offset), and the error does not move with the filters
# (Gaussian 1.5-3 px, median 2-3 px, local levels on or off: sample01 1.12-1.29 px).
# sample01's shape simulated again with pymust 0.1.9 as the README describes (a 12 mm patch,
# one global gain), with fresh scatterers (three seeds), is tracked to 0.30, 0.50 and 0.40 px
# (area -1.4, -0.4, -1.3 %), each about 0.4 px deeper than the truth; the same
# polygons in twelve realisations of a simpler speckle model: median 0.20-0.28 px, bias at
# most 0.23 px. The offsets of the two targets of sample02 point different ways in one field.
# The depth bias is not the depth gain (a gain per row from the background median leaves it
# at +0.28, +0.46, +0.33 px) nor the blur inset (curvature ~0.02 / px all round: < 0.1 px).
# pymust's compounded PSF (7 plane waves, -9..+9 deg) has a far axial tail: 1.3 % of a
# scatterer's energy lies 0.5-6 mm below it, 0.09 % above. Under the top edge it lights the
# target's inside (local inside level ~41 grey vs ~5 under the bottom edge), and the region
# level (one inside level plus the outside's depth trend) then sits high at the top, low at
# the bottom. Convolving fresh speckle with that PSF moves the centroid 0.18 px deeper than
# with the tail cut (six paired seeds, every one deeper); inside levels taken along each
# normal remove that shift there, but on the pymust realisations they overshoot (-0.16 ..
# -0.53 px) and make sample02's target 1 worse, so they are not used.
# So the samples' figures are those of their own speckle realisation, not of a convention.
NOT_YET_SAMPLES: dict[str, str] = {
    "sample01_irregular": "centroid median 1.16 px (lag -0.96 px), max 1.29 px",
    "sample02_two_targets[1]": "centroid median 0.58 px, max 0.59 px",
}


# The pymust samples with a dark disc touching or overlapping the target beside or below it
# (bench/hard_cases.neighbour_frames), where the bound does not hold yet.
# sample01's three-lobed target with a 15 px disc overlapping by 10 px: the region's centroid
# lies off the seed, but cut at its corners the target left is not convex, and a disc there
# cannot be told from one of its lobes (cutting anyway takes a lobe off the target alone when
# the seed is put 7 px off its centre, valid and wrong): acquired together, 5 px off. Beside
# the target (left, right) the disc sits between two lobes and the two sharp concave corners
# make the outline rough (0.064, 0.071: quality.roughness), so it is never valid; below, it
# fills the notch between the lower lobes more smoothly (0.056) and stays valid, 7 px off.
NOT_YET_NEIGHBOURS: dict[str, str] = {
    "sample01[0]_nb_below_10_r15": "a lobed target merged with a 15 px disc below it is not "
    "cut, and the merged outline is smooth enough (roughness 0.056) to pass: 7 px off, valid"
}
# sample01's own centroid offset (1.16 px, its speckle's) and the 45 px disc's across its
# right lobe add up to 3.0-3.3 px on the first 5 frames (area -3 %), 2.0-2.8 px after
NOT_YET_NEIGHBOURS["sample01[0]_nb_right_12_r45"] = (
    "3.0-3.3 px off on its first 5 frames (sample01's 1.16 px and the disc's recession)")
# the disc beside sample02's round target and the ellipse below it make one dark region over
# 100 px in radius that no erosion parts at the seed: refused with that reason, never valid
NOT_YET_NEIGHBOURS["sample02[0]_nb_right_12_r45"] = (
    "not acquired: one dark region with the disc and the other target, over 100 px in radius")


@cache
def run_case(name: str) -> CaseRun:
    if name in SAMPLE_CASES or name in SAMPLE_NEIGHBOUR_CASES or name in SAMPLE_TURN_CASES:
        if not SAMPLES.is_dir():
            pytest.skip(f"shared sample data not found at {SAMPLES}")
        if name in SAMPLE_NEIGHBOUR_CASES:
            return track(name, neighbour_frames(*SAMPLE_NEIGHBOUR_CASES[name]))
        if name in SAMPLE_TURN_CASES:
            return track(name, turned_frames(*SAMPLE_TURN_CASES[name]))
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
    floor = BEYOND_REACH[name][0] if name in BEYOND_REACH else 0.9
    assert r.ok_fraction >= floor, summary(r)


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


@pytest.mark.parametrize("name", xfail_for(list(SAMPLE_NEIGHBOUR_CASES), NOT_YET_NEIGHBOURS))
def test_pymust_neighbours_never_valid_and_wrong(name: str) -> None:
    """Physics-simulated speckle with a dark neighbour touching or overlapping the target
    from the first frame (acquired together unless parted): never valid and wrong."""
    r = run_case(name)
    assert r.acquired, r.reason
    assert r.wrong_valid == 0, summary(r)


@pytest.mark.parametrize("name", list(SAMPLE_TURN_CASES))
def test_pymust_samples_turned_back_at_speed(name: str) -> None:
    """Physics-simulated speckle at up to 14 px a frame, turned back at once (the frames
    backwards): the prediction misses by twice the last move, and a contour part started
    that far inside the lobed target settled on a part of it (11 px off, area -28 %, valid)
    before the unmoved start; never valid and wrong, and mostly valid."""
    r = run_case(name)
    assert r.acquired, r.reason
    assert r.wrong_valid == 0 and r.lost_frames == 0, summary(r)
    assert r.ok_fraction >= 0.9, summary(r)


@pytest.mark.parametrize(("step", "start", "there_and_back"), [(5, 0, True), (7, 6, False)],
                         ids=["x5_turned", "x7_backwards"])
def test_pymust_lobed_target_faster_still_is_never_valid_and_wrong(
        step: int, start: int, there_and_back: bool) -> None:
    """sample01 at every 5th frame there and back (17 px a frame, turned at 8) and every 7th
    backwards (23 px a frame from the seed on): a contour part the miss left inside the
    lobed target settled there on levels of its own, 4.5-11 px off and valid, before the
    window's class levels were tried on it."""
    if not SAMPLES.is_dir():
        pytest.skip(f"shared sample data not found at {SAMPLES}")
    frames = list(sample_frames("sample01_irregular", 0))[start::step]
    frames = frames + frames[-2::-1] if there_and_back else frames[::-1]
    r = track(f"sample01 x{step}", iter(frames))
    assert r.acquired, r.reason
    assert r.wrong_valid == 0, summary(r)


def test_acquisition_parts_a_neighbour_the_first_erosion_left_joined() -> None:
    """sample02's ellipse with a 45 px dark disc overlapping it by 12 px on the left, the disc
    cut by the seed's window: the first erosion parts a sliver of the disc off, the seed's
    part still holds the rest of it, and only the deeper erosion parts the two (before, the
    target was acquired at twice its area, 40 px off, and tracked valid)."""
    if not SAMPLES.is_dir():
        pytest.skip(f"shared sample data not found at {SAMPLES}")
    img, (cx, cy, area) = next(iter(neighbour_frames("sample02_two_targets", 1, "left", 12, 45.0)))
    pipe = TrackingPipeline(Settings())
    res = pipe.acquire_seed(img, cx, cy)
    assert res.target_id >= 0, res.reason
    f = next(o for o in pipe.process(Frame(img, 0, 0.0), None, with_contour=False)
             if o.target_id == res.target_id)
    assert abs(f.area_px / area - 1.0) < 0.15, (f.area_px, area)
    assert math.hypot(f.cx_px - cx, f.cy_px - cy) < 3.0, (f.cx_px, f.cy_px, cx, cy)


def test_a_slow_creep_into_a_larger_neighbour_is_not_valid() -> None:
    """sample01's target with a 45 px dark disc overlapping it by 8 px below: the contour
    creeps into the disc 0.1-0.8 px a frame, which the prediction follows and which never
    pulls it by a pixel at once (before, 18 frames were valid 3.2-3.7 px off; the drift from
    the far side since the touch began sees it), while its first frames are valid."""
    if not SAMPLES.is_dir():
        pytest.skip(f"shared sample data not found at {SAMPLES}")
    r = track("creep", neighbour_frames("sample01_irregular", 0, "below", 8, 45.0))
    assert r.acquired, r.reason
    assert r.wrong_valid == 0, summary(r)
    assert r.valid[:5].all(), summary(r)
