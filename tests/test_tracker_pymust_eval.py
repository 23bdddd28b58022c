"""The tracker on a few held-out pymust-simulated sequences (``tests/data/pymust_eval``: frames
trimmed from ``bench/pymust_gen.py``'s output, see its README), each target tracked from a
seed at the first frame's true centre with no time budget (``bench.pymust_eval``, the same
code as ``python -m bench pymust_eval``), compared with the exact truth.

The product's promise first: no frame published valid with its centroid more than 3 px or its
area more than 15 % off the truth. Then the issue's bounds where main meets them; where it
does not, the case is xfail (not strict) with the figure measured on main.
"""

from __future__ import annotations

import json
import math
import sys
from functools import cache
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/ is not installed

from bench.hard_cases import CaseRun  # noqa: E402
from bench.pymust_eval import cases, frames, track  # noqa: E402

pytestmark = pytest.mark.integration  # whole sequences through the tracker

DATA = Path(__file__).resolve().parent / "data" / "pymust_eval"
CASES = {label: (name, k) for label, name, k in cases(DATA)}

# Bounds (the issue's): centroid median / max px, area max, least fraction of frames valid
# and within 3 px / 15 % of the truth. None: only "never valid and wrong" is asserted.
BOUNDS: dict[str, tuple[float, float, float, float] | None] = {
    # ~12 px a frame through speckle that decorrelates (rho 0.8): no loss, max <= 3 px
    "17_decor_depth_12": (math.inf, 3.0, math.inf, 0.9),
    # dark discs as dark as the target overlapping its edge by 0.8 mm (below, above): the
    # boundary across the overlap is not in the image, so accuracy is beyond reach by design
    # there; only the promise is asserted (valid means right)
    "22_neighbour_overlap_big": None,
    "24_neighbour_above_overlap": None,
    # the second set (bench/pymust_gen.py --set 2), its first two frames: a 4.5 mm target
    # touching a grey (x0.2) 2 mm disc, once acquired together with it (9 px off, +17 %,
    # valid); a 3 mm target between a 4.5 mm disc below and a darker 1.5 mm one above, once
    # acquired with the large one (41 px off, +250 %, valid)
    "14_nb_r4.5_n2x0.2R0": (math.inf, 3.0, 0.15, 0.9),
    "30_nb_r3_n4.5x0.05D0.6_n1.5x0.01U0.2": (math.inf, 3.0, 0.15, 0.0),
    # a faint (x0.4, -8 dB) 4 mm target, its first two frames: its ring contrast (2.4 IQR) is
    # below the 2.9 a single threshold asked of every region (refused before), above what
    # a region of its size needs (acquire.region_contrast_for)
    "46_faint_x0.4_r4_ramp7": (1.5, 1.5, 0.1, 1.0),
    # a dark disc (x0.05) of 1.5 mm nestled between two lobes of the three-lobed target (set
    # 2), as dark as it with no edge between: taken in (3.2 px off, +9 %) and published valid
    # on every frame before the roughness factor; the two sharp concave corners make it rough
    "17_nb_lobed_n1.5x0.05DR0.6": None,
    # a faint (x0.35) 2.5 mm target whose contour leaks into the dark speckle beside it (set
    # 4): 2.9 px off, +22 %, valid before the roughness factor
    "63_pop_r2.5x2.5_x0.35_z24_a0": None,
    # a 3.5 mm ellipse overlapped by 0.8 mm by a larger, darker (x0.01) 4.4 mm disc (set 5):
    # the seed's part keeps under a third of the merged region, was not parted, and the
    # tracker followed the disc, 45 px off and valid (split._smaller_target)
    "28_nbpop_ell3.5_n4.4x0.01s45o0.8": None,
    # the three-lobed target touched at its upper right by a 2 mm disc as dark (set 5): the
    # disc parted off, a second erosion cut a lobe off the target too, and the tracker held
    # the rest as if the lobe were a neighbour, 14 px off, area -31 %, valid
    # (split.LATER_MIN_RISE; the acquisition is asserted below)
    "15_nbpop_lobed_n2.0x0.05s45o0": None,
    # a 2.8 mm target and a disc as dark (1.4 mm) overlapping its lower right by 0.5 mm (set
    # 5): on the second frame the contour takes the disc in (+19 %, not valid: its area
    # jumped), on the third it is judged against the second's area and was valid, 6.6 px off
    # (tracker.AREA_JUMP: against the last valid frame's area until it is back)
    "53_nbpop_r2.8_n1.4x0.05s315o0.5": None,
    # a 3.3 mm target and a grey (x0.2) 1.5 mm disc overlapping its left edge by 1.2 mm (set
    # 5): the second concave corner where the outlines cross was 2.1 px deep, under the 0.08
    # of the radius a corner needed: not cut, 4.2 px off, +12.6 %, valid (split.CORNER_DEPTH_*)
    "36_nbpop_r3.3_n1.5x0.2s180o1.2": None,
}
# "Never valid and wrong" where main breaks it, with the figure measured on main.
NOT_YET_WRONG: dict[str, str] = {}
# Accuracy bounds main does not meet yet, with the figure measured on main.
NOT_YET: dict[str, str] = {}


@cache
def run_case(label: str) -> CaseRun:
    name, k = CASES[label]
    return track(label, frames(DATA, name, k))


def summary(r: CaseRun) -> str:
    return (
        f"{r.name}: lag {r.lag_px:+.2f}, centroid median {r.centroid_median_px:.2f} max "
        f"{r.centroid_max_px:.2f} px, area max {100 * r.area_max:.1f} %, valid "
        f"{100 * r.valid_fraction:.0f} %, ok {100 * r.ok_fraction:.0f} %, wrong-valid "
        f"{r.wrong_valid}, lost {r.lost_frames}"
    )


def test_the_data_is_here() -> None:
    assert sorted(CASES) == sorted(BOUNDS), "tests/data/pymust_eval and BOUNDS disagree"


def _marked(labels: list[str], why: dict[str, str]) -> list:
    return [pytest.param(n, marks=[pytest.mark.xfail(strict=False, reason=why[n])]
                         if n in why else []) for n in labels]


@pytest.mark.parametrize("label", _marked(sorted(BOUNDS), NOT_YET_WRONG))
def test_never_valid_and_wrong(label: str) -> None:
    r = run_case(label)
    assert r.acquired, r.reason
    assert r.frames >= 2
    assert r.wrong_valid == 0, summary(r)


@pytest.mark.parametrize(
    "label", _marked([n for n in sorted(BOUNDS) if BOUNDS[n] is not None], NOT_YET))
def test_accuracy_bounds(label: str) -> None:
    med_px, max_px, area_max, ok = BOUNDS[label]  # type: ignore[misc]
    r = run_case(label)
    assert r.acquired, r.reason
    assert r.lost_frames == 0, summary(r)
    assert r.centroid_median_px <= med_px and r.centroid_max_px <= max_px, summary(r)
    assert r.area_max <= area_max, summary(r)
    assert r.ok_fraction >= ok, summary(r)


def test_a_lobe_is_not_parted_off_the_target_as_a_second_neighbour() -> None:
    """Once a neighbour is parted off, a further core must stand above the erosion by a part
    of its own height: a lobe stands 1.6 px (0.07) above the erosion that parts it from the
    target's body. The first contour is the lobed target's, without the disc or a lobe."""
    from daemon.config import Settings
    from daemon.tracker.acquire import acquire
    from daemon.tracker.imagearea import image_area
    from daemon.tracker.moments import features
    from daemon.tracking import track_params

    name, k = CASES["15_nbpop_lobed_n2.0x0.05s45o0"]
    image, (tx, ty, area) = next(iter(frames(DATA, name, k)))
    params = track_params(Settings())
    acq = acquire(image, image_area(image, 4), (tx, ty), params.potential, params.acquire,
                  centred_seed=True)
    assert acq.ok, acq.reason
    f = features(acq.q)
    assert math.hypot(f.cx - tx, f.cy - ty) < 2.0 and abs(f.area / area - 1) < 0.06, (
        f.cx - tx, f.cy - ty, f.area / area)


@pytest.mark.parametrize("label", sorted(BOUNDS))
def test_the_truth_is_in_the_samples_format(label: str) -> None:
    """512 vertices counter-clockwise on screen (negative shoelace, y down), the stated area
    and centroid those of the polygon, one record per decoded frame."""
    name, k = CASES[label]
    truth = json.loads((DATA / name / "truth.json").read_text())
    seq = list(frames(DATA, name, k))
    assert len(seq) == truth["n_frames"] == len(truth["frames"])
    for rec in truth["frames"]:
        t = rec.get("targets", [rec["target"]])[k]
        p = np.asarray(t["polygon"])
        assert p.shape == (512, 2)
        x, y = p[:, 0], p[:, 1]
        x1, y1 = np.roll(x, -1), np.roll(y, -1)
        cross = x * y1 - x1 * y
        area = cross.sum() / 2
        assert area < 0
        assert abs(abs(area) - t["area_px2"]) < 0.01
        assert abs(np.sum((x + x1) * cross) / (6 * area) - t["cx"]) < 2e-3
        assert abs(np.sum((y + y1) * cross) / (6 * area) - t["cy"]) < 2e-3
