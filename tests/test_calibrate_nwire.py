"""N-wire analysis on the synthetic phantom: accuracy, uncertainty, robustness, bad pictures."""

from __future__ import annotations

import itertools
import json
import math

import cv2
import numpy as np
import pytest
from sample_data import PYMUST

from daemon.errors import CalibrationError
from tools.nwire import (
    DEFAULT_SPACING_MM,
    REJECT_REASONS,
    FrameAnalysis,
    analyse_frame,
    combine,
    find_image_area,
    lattice_fit,
    order_min_path,
    spacing_with_uncertainty,
)
from tools.nwire_phantom import PhantomSpec, render

ACCURACY = {"horizontal": 0.01, "vertical": 0.01, "diagonal": 0.02}


def measure(spec: PhantomSpec) -> tuple[FrameAnalysis, object]:
    ph = render(spec)
    fa = analyse_frame(ph.image, spec.pattern, "synthetic")
    assert fa.problem is None, fa.problem
    return fa, ph


def check_truth(fa: FrameAnalysis, ph, pattern: str, tol: float | None = None) -> None:
    """Within the accuracy of the pattern, and the reported uncertainty covers the truth."""
    cal = combine([fa], DEFAULT_SPACING_MM[pattern])
    tol = ACCURACY[pattern] if tol is None else tol
    measured = 0
    for res, truth in ((cal.x, ph.sx_mm_per_px), (cal.y, ph.sy_mm_per_px)):
        if res is None:
            continue
        measured += 1
        err = res.mm_per_px / truth - 1.0
        assert abs(err) <= tol, f"{pattern}: {res.mm_per_px:.5f} vs truth {truth} ({err:+.2%})"
        assert abs(res.mm_per_px - truth) <= res.sigma, (
            f"{pattern}: uncertainty {res.sigma:.5f} does not cover the error "
            f"{res.mm_per_px - truth:+.5f}"
        )
    assert measured == (2 if pattern == "diagonal" else 1)
    if pattern == "horizontal":
        assert cal.y is None
    if pattern == "vertical":
        assert cal.x is None


@pytest.mark.parametrize(
    "pattern,mm_per_px",
    list(itertools.product(["horizontal", "vertical", "diagonal"], [0.24, 0.31, 0.39])),
)
def test_recovers_pixel_spacing_at_the_thesis_depth_settings(pattern, mm_per_px) -> None:
    fa, ph = measure(PhantomSpec(pattern=pattern, sx_mm_per_px=mm_per_px, seed=11))
    check_truth(fa, ph, pattern)
    assert fa.dots_used == len(ph.wires_px)
    assert fa.dots_rejected == 0 and fa.distances_rejected == 0
    centres = np.array([[d.x_px, d.y_px] for d in sorted(fa.dots, key=lambda d: d.order)])
    if np.hypot(*(centres[0] - ph.wires_px[0])) > np.hypot(*(centres[-1] - ph.wires_px[0])):
        centres = centres[::-1]
    err_px = np.hypot(*(centres - ph.wires_px).T)
    assert err_px.mean() < 0.3 and err_px.max() < 1.0


def test_diagonal_separates_unequal_axes() -> None:
    fa, ph = measure(PhantomSpec(pattern="diagonal", sx_mm_per_px=0.24, sy_mm_per_px=0.27))
    check_truth(fa, ph, "diagonal")
    cal = combine([fa], DEFAULT_SPACING_MM["diagonal"])
    assert cal.y.mm_per_px / cal.x.mm_per_px == pytest.approx(0.27 / 0.24, rel=0.02)


@pytest.mark.parametrize(
    "pattern,n_wires,missing,used,distances",
    [("horizontal", 7, (2,), 6, 4), ("vertical", 9, (2, 5), 7, 4), ("diagonal", 9, (2, 5), 7, 4)],
)
def test_missing_wires_are_gaps_not_errors(pattern, n_wires, missing, used, distances) -> None:
    fa, ph = measure(PhantomSpec(pattern=pattern, sx_mm_per_px=0.24, n_wires=n_wires,
                                 missing=missing, seed=3))
    check_truth(fa, ph, pattern)
    gaps = [s for s in fa.steps if s.status == "gap"]
    assert len(gaps) == len(missing)
    assert all(1.8 < s.length_px / fa.pitch_px < 2.2 for s in gaps)
    assert fa.dots_used == used and fa.distances_used == distances


def test_a_wire_next_to_a_gap_at_the_end_is_isolated() -> None:
    fa, ph = measure(PhantomSpec(pattern="horizontal", sx_mm_per_px=0.24, n_wires=7,
                                 missing=(1,), seed=3))
    check_truth(fa, ph, "horizontal")
    assert fa.rejected_by_reason() == {"isolated": 1}
    assert fa.dots_used == 5


@pytest.mark.parametrize("pattern", ["horizontal", "vertical", "diagonal"])
def test_extra_reflections_are_rejected(pattern) -> None:
    """Reverberations below wires (on the line for the vertical pattern) and stray specks."""
    fa, ph = measure(
        PhantomSpec(pattern=pattern, sx_mm_per_px=0.31, extra_reflections=5, seed=5)
    )
    check_truth(fa, ph, pattern)
    assert len(ph.extras_px) == 5
    assert fa.dots_used == len(ph.wires_px)
    centres = np.array([[d.x_px, d.y_px] for d in fa.dots])
    detected = 0
    for x, y in ph.extras_px:  # a detected extra is always rejected (a faint one may be missed)
        k = int(np.argmin(np.hypot(centres[:, 0] - x, centres[:, 1] - y)))
        if math.hypot(centres[k, 0] - x, centres[k, 1] - y) < 2.0:
            detected += 1
            assert fa.dots[k].status in REJECT_REASONS, f"extra at {x:.0f},{y:.0f} was used"
    assert detected >= 4
    used = centres[[d.status == "used" for d in fa.dots]]
    for x, y in ph.wires_px:  # every wire found, within a pixel
        assert np.hypot(used[:, 0] - x, used[:, 1] - y).min() < 1.0


def test_vertical_reverberation_under_every_other_wire() -> None:
    """On-line extras between most wires: the lattice, not the median of neighbours, decides."""
    fa, ph = measure(PhantomSpec(pattern="vertical", sx_mm_per_px=0.24, n_wires=8,
                                 extra_reflections=7, seed=2))
    check_truth(fa, ph, "vertical")
    assert fa.rejected_by_reason().get("extra", 0) >= 1


@pytest.mark.parametrize("pattern,tilt_deg", [("horizontal", 3.0), ("vertical", -3.0),
                                              ("diagonal", 0.5)])
def test_slight_tilt(pattern, tilt_deg) -> None:
    fa, ph = measure(PhantomSpec(pattern=pattern, sx_mm_per_px=0.31, tilt_deg=tilt_deg, seed=8))
    check_truth(fa, ph, pattern)


def test_everything_at_once() -> None:
    spec = PhantomSpec(pattern="horizontal", sx_mm_per_px=0.39, missing=(0, 4),
                       extra_reflections=4, tilt_deg=-2.0, position_jitter_mm=0.03, seed=21)
    fa, ph = measure(spec)
    check_truth(fa, ph, "horizontal")


def test_overlays_outside_the_image_area_are_ignored() -> None:
    """The depth scale's squares sit every 10 mm in a vertical column, like a vertical wire
    pattern, and the orientation dot is wire-like: none of them may be measured."""
    with_ov, ph = measure(PhantomSpec(pattern="vertical", sx_mm_per_px=0.24, seed=4))
    without, _ = measure(PhantomSpec(pattern="vertical", sx_mm_per_px=0.24, seed=4,
                                     overlays=False))
    x0, y0, x1, y1 = ph.spec.region_px
    assert all(x0 <= d.x_px <= x1 and y0 <= d.y_px <= y1 for d in with_ov.dots)
    assert with_ov.y.mean_px == pytest.approx(without.y.mean_px, abs=1e-6)
    # without finding the image area, the scale would be found: the region matters
    whole = np.array([[0, 0], [639, 0], [639, 479], [0, 479]])
    naive = analyse_frame(ph.image, "vertical", "whole frame", area_polygon=whole)
    assert any(d.x_px > x1 for d in naive.dots)


def test_image_area_matches_the_pymust_sample_region() -> None:
    """On other people's frames: the sample's documented B-mode bbox (112..495, 48..447)."""
    gray = cv2.imread(str(PYMUST / "sample01_irregular" / "frame_0000.png"), cv2.IMREAD_GRAYSCALE)
    assert gray is not None
    truth = json.loads((PYMUST / "sample01_irregular" / "truth.json").read_text())
    assert "conventions" in truth
    _, outline, found = find_image_area(gray, margin_px=0)
    assert found
    (xa, ya), (xb, yb) = outline.min(axis=0), outline.max(axis=0)
    assert abs(xa - 112) <= 2 and abs(ya - 48) <= 2 and abs(xb - 495) <= 2 and abs(yb - 447) <= 2


def test_tracking_picture_has_no_pattern() -> None:
    gray = cv2.imread(str(PYMUST / "sample02_two_targets" / "frame_0000.png"), cv2.IMREAD_GRAYSCALE)
    fa = analyse_frame(gray, "horizontal", "pymust")
    assert fa.problem and "no recognisable horizontal N-wire pattern" in fa.problem


def test_letters_are_not_wires() -> None:
    img = np.zeros((480, 640), np.uint8)
    cv2.putText(img, "NO SIGNAL", (200, 240), cv2.FONT_HERSHEY_SIMPLEX, 1, 255, 2)
    fa = analyse_frame(img, "horizontal", "no-signal")
    assert fa.problem and "no B-mode image area" in fa.problem
    whole = np.array([[0, 0], [639, 0], [639, 479], [0, 479]])
    fa = analyse_frame(img, "horizontal", "no-signal", area_polygon=whole)
    assert fa.problem and "not dot-shaped" in fa.problem


@pytest.mark.parametrize(
    "image,message",
    [
        (np.zeros((480, 640), np.uint8), "picture is black"),
        (np.full((480, 640), 128, np.uint8), "picture is blank"),
        (np.full((480, 640, 3), 255, np.uint8), "picture is blank"),
    ],
)
def test_black_and_blank_pictures_are_refused(image, message) -> None:
    with pytest.raises(CalibrationError, match=message) as ei:
        analyse_frame(image, "horizontal", "pic.png")
    assert str(ei.value).startswith("pic.png: ") and "\n" not in str(ei.value)


def test_random_noise_has_no_pattern() -> None:
    noise = np.random.default_rng(0).integers(0, 256, (480, 640)).astype(np.uint8)
    fa = analyse_frame(noise, "diagonal", "noise")
    assert fa.problem and "no recognisable diagonal" in fa.problem


def test_inconsistent_frames_are_refused_consistent_ones_averaged() -> None:
    a, _ = measure(PhantomSpec(pattern="horizontal", sx_mm_per_px=0.24, seed=1))
    b, _ = measure(PhantomSpec(pattern="horizontal", sx_mm_per_px=0.24, seed=2))
    c, _ = measure(PhantomSpec(pattern="horizontal", sx_mm_per_px=0.31, seed=3))
    c.label = "other_depth.png"
    both = combine([a, b], DEFAULT_SPACING_MM["horizontal"])
    assert both.x.mm_per_px == pytest.approx(0.24, rel=0.01)
    assert both.distances_used == a.distances_used + b.distances_used
    with pytest.raises(CalibrationError, match=r"inconsistent frames: other_depth\.png gives"):
        combine([a, b, c], DEFAULT_SPACING_MM["horizontal"])


def test_uncertainty_is_equation_5_2() -> None:
    s, sigma = spacing_with_uncertainty(15.0, 0.1, 62.5, 0.2)
    assert s == pytest.approx(0.24)
    assert sigma == pytest.approx(math.sqrt(0.1**2 / 62.5**2 + 15.0**2 * 0.2**2 / 62.5**4))
    # the machining tolerance alone bounds the relative uncertainty from below
    assert spacing_with_uncertainty(15.0, 0.1, 62.5, 0.0)[1] / s == pytest.approx(0.1 / 15.0)


@pytest.mark.parametrize("seed", range(4))
def test_minimal_path_order(seed) -> None:
    rng = np.random.default_rng(seed)
    line = np.stack([np.arange(8) * 40.0, np.arange(8) * 3.0], axis=1) + rng.normal(0, 1, (8, 2))
    perm = rng.permutation(8)
    order = order_min_path(line[perm])
    recovered = [int(perm[k]) for k in order]
    assert recovered in (list(range(8)), list(range(7, -1, -1)))
    pts = rng.uniform(0, 100, (7, 2))

    def length(p):
        return sum(math.dist(pts[p[i]], pts[p[i + 1]]) for i in range(len(p) - 1))

    best = min(length(p) for p in itertools.permutations(range(7)))
    assert length(order_min_path(pts)) <= best * 1.02


def test_lattice_prefers_the_true_pitch_over_half_and_double() -> None:
    wires = np.arange(7) * 40.0
    extras = np.array([12.0, 92.0, 212.0])  # reverberations 12 px below three wires
    t = np.concatenate([wires, extras])
    inl, sites, pitch = lattice_fit(t, np.ones(len(t)), min_pitch_px=8.0)
    assert pitch == pytest.approx(40.0, abs=1e-6)
    assert inl[:7].all() and not inl[7:].any()
    assert list(sites[:7] - sites[0]) == list(range(7))
