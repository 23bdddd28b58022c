"""Acquisition on realistic frames: the image area of a scanner layout, first contours from a
seed at low contrast, small sizes and beside dark neighbours, plain speckle refused, the first
contour winding once, and the re-acquisition guard."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from sample_data import PYMUST

from daemon.config import Settings
from daemon.drivers import phantom as ph
from daemon.tracker.acquire import (
    AcquireParams,
    ReacquireGuard,
    acquire,
    contour_from_boundary,
    harmonics_for,
    limit_harmonics,
)
from daemon.tracker.descriptors import harmonics_of, self_intersects, to_points
from daemon.tracker.imagearea import fill_holes, image_area
from daemon.tracker.moments import features
from daemon.tracking import TrackingPipeline, track_params

SAMPLES = PYMUST
PARAMS = track_params(Settings())


def first_sample_frame(name: str) -> tuple[np.ndarray, dict]:
    if not SAMPLES.is_dir():
        pytest.skip(f"shared sample data not found at {SAMPLES}")
    cap = cv2.VideoCapture(str(SAMPLES / f"{name}.avi"))
    ok, frame = cap.read()
    cap.release()
    assert ok
    truth = json.loads((SAMPLES / name / "truth.json").read_text())
    return np.ascontiguousarray(frame[:, :, 0]), truth


def seed_acquire(image: np.ndarray, x: float, y: float, params: AcquireParams | None = None):
    return acquire(image, image_area(image, 4), (x, y), PARAMS.potential, params or PARAMS.acquire)


# --------------------------------------------------------------------------- image area
@pytest.mark.parametrize("sequence", ["scanner_linear", "scanner_sector", "scanner_sector_axial",
                                      "lateral", "distractor"])
def test_image_area_leaves_out_ruler_annotations_and_black_gaps(sequence: str) -> None:
    image, _ = ph.render(sequence, 0)
    truth = ph.image_area_mask(sequence)
    found = image_area(image, 4) > 0
    # nothing of the ruler, the annotations or the black beside the image (a few pixels of
    # anti-aliased glyph fringe against the image's top edge may stay)
    assert np.count_nonzero(found & ~truth) < 100
    assert not (found & ~truth)[:, ph.BMODE_X1_PX + 1 :].any()  # ruler, labels, gap
    # and all of the image but the margin (and the ruler's line against the image's edge)
    inner = cv2.erode(truth.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
    assert np.count_nonzero(inner & ~found) == 0
    # no black gap inside: hardly any black pixel (black speckle pixels are scattered)
    assert np.mean(image[found] <= 6) < 0.03


def test_the_old_hull_would_take_the_black_gap_beside_the_sector() -> None:
    """The case the area finder exists for: overlays touching the sector join it under a
    blurred threshold, and the hull of that covers the black wedge beside the sector."""
    image, _ = ph.render("scanner_sector", 0)
    blurred = (cv2.blur(image, (5, 5)) > 6).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(blurred, connectivity=4)
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    hull = np.zeros_like(blurred)
    cv2.fillPoly(hull, [cv2.convexHull(cv2.findNonZero((labels == k).astype(np.uint8)))], 1)
    truth = ph.image_area_mask("scanner_sector")
    assert np.count_nonzero((hull > 0) & ~truth) > 20000  # the gap the hull swallows
    assert np.count_nonzero((image_area(image, 4) > 0) & ~truth) < 100


@pytest.mark.parametrize("name", ["sample01_irregular", "sample02_two_targets"])
def test_image_area_of_the_pymust_samples(name: str) -> None:
    image, truth = first_sample_frame(name)
    found = image_area(image, 4) > 0
    x0, y0, x1, y1 = 112, 48, 495, 447  # the README's B-mode box
    box = np.zeros_like(found)
    box[y0 : y1 + 1, x0 : x1 + 1] = True
    assert not (found & ~box).any()
    # the top rows of the simulation are black (near field): they are no image either
    inner = np.zeros_like(found)
    inner[y0 + 12 : y1 - 6, x0 + 7 : x1 - 6] = True
    assert not (inner & ~found).any()
    for tg in truth["frames"][0].get("targets", [truth["frames"][0]["target"]]):
        assert found[int(tg["cy"]), int(tg["cx"])]


def test_image_area_of_a_blank_frame_is_the_whole_frame() -> None:
    blank = np.zeros((480, 640), np.uint8)
    assert image_area(blank, 4).all()


def test_fill_holes_fills_inside_only() -> None:
    m = np.zeros((40, 40), np.uint8)
    cv2.circle(m, (20, 20), 12, 1, 2)  # a ring
    m[0:3, 0:40] = 1  # a bar on the border leaves the outside outside
    out = fill_holes(m)
    assert out[20, 20] == 1 and out[36, 36] == 0 and out[5, 5] == 0


# --------------------------------------------------------------------------- from a seed
def check_first_contour(acq, truth: ph.TargetTruth, centroid_px: float, lo: float, hi: float):
    assert acq.ok, acq.reason
    f = features(acq.q)
    assert math.hypot(f.cx - truth.cx_px, f.cy - truth.cy_px) <= centroid_px
    assert lo <= f.area / truth.area_px <= hi, f.area / truth.area_px
    assert not self_intersects(to_points(acq.q, 128))


@pytest.mark.parametrize("sequence", ["contrast_m12", "contrast_m10", "contrast_m8",
                                      "contrast_m6", "contrast_m5"])
def test_low_contrast_target_is_acquired_from_a_seed(sequence: str) -> None:
    for index in (0, 20):
        image, truths = ph.render(sequence, index)
        t = truths[0]
        check_first_contour(seed_acquire(image, t.cx_px, t.cy_px), t, 2.0, 0.85, 1.2)


@pytest.mark.parametrize("radius", [10, 15, 20, 30, 45, 60])
def test_small_and_large_targets_are_acquired_with_fitting_harmonics(radius: int) -> None:
    image, truths = ph.render(f"radius_{radius}", 0)
    t = truths[0]
    acq = seed_acquire(image, t.cx_px, t.cy_px)
    check_first_contour(acq, t, 1.5, 0.6, 1.15)
    h = PARAMS.acquire.harmonics
    assert acq.harmonics == harmonics_for(2 * math.pi * radius, PARAMS.acquire) or (
        acq.harmonics < harmonics_for(2 * math.pi * radius, PARAMS.acquire)
    )
    assert harmonics_of(acq.q) == h  # the design's size, the higher harmonics zero
    if radius <= 15:
        assert acq.harmonics < h
        assert np.all(limit_harmonics(acq.q, acq.harmonics) == acq.q)


@pytest.mark.parametrize("sequence", ["neighbour_touch", "neighbour_overlap", "neighbour_below"])
def test_a_touching_dark_neighbour_is_parted_from_the_target(sequence: str) -> None:
    image, truths = ph.render(sequence, 0)
    t = truths[0]
    acq = seed_acquire(image, t.cx_px, t.cy_px)
    check_first_contour(acq, t, 3.0, 0.85, 1.1)
    # and no contour point well inside the neighbour
    nb = truths[1]
    pts = to_points(acq.q, 256)
    # the true edge passes 16 px from its centre (8 px into the disc of radius 24)
    inside = np.hypot(pts[:, 0] - nb.cx_px, pts[:, 1] - nb.cy_px) < 0.45 * nb.a_px
    assert not inside.any()


@pytest.mark.parametrize("sequence", ["scanner_sector", "scanner_linear", "lateral", "tilt"])
def test_seed_acquisition_on_scanner_layouts(sequence: str) -> None:
    image, truths = ph.render(sequence, 0)
    t = truths[0]
    check_first_contour(seed_acquire(image, t.cx_px, t.cy_px), t, 1.5, 0.85, 1.1)


@pytest.mark.parametrize("name", ["sample01_irregular", "sample02_two_targets"])
def test_seed_acquisition_on_the_pymust_samples(name: str) -> None:
    image, truth = first_sample_frame(name)
    for tg in truth["frames"][0].get("targets", [truth["frames"][0]["target"]]):
        acq = seed_acquire(image, tg["cx"], tg["cy"])
        assert acq.ok, acq.reason
        f = features(acq.q)
        assert math.hypot(f.cx - tg["cx"], f.cy - tg["cy"]) <= 2.0
        assert 0.85 <= f.area / tg["area_px2"] <= 1.1


def speckle_seeds(sequence: str, n: int, rng_seed: int) -> list[tuple[float, float]]:
    """Seeds on the image area, more than the search radius beyond every dark structure."""
    image, truths = ph.render(sequence, 0)
    area = ph.image_area_mask(sequence)
    rng = np.random.default_rng(rng_seed)
    out = []
    while len(out) < n:
        x, y = rng.uniform(125, 485), rng.uniform(65, 435)
        far = all(math.hypot(x - t.cx_px, y - t.cy_px) > t.a_px + 90 for t in truths)
        if far and area[int(y), int(x)]:
            out.append((x, y))
    return out


@pytest.mark.parametrize("sequence", ["lateral", "contrast_m5", "radius_10", "scanner_sector"])
def test_a_seed_in_plain_speckle_is_refused_saying_so(sequence: str) -> None:
    image, _ = ph.render(sequence, 0)
    for x, y in speckle_seeds(sequence, 25, 5):
        acq = seed_acquire(image, x, y)
        assert not acq.ok, (x, y)
        assert acq.reason, (x, y)
    # the daemon's command says it in one line
    x, y = speckle_seeds(sequence, 1, 6)[0]
    res = TrackingPipeline(Settings()).acquire_seed(image, x, y)
    assert res.target_id < 0 and not res.valid
    assert res.reason.startswith("not acquired: ") and "\n" not in res.reason


def test_a_seed_in_plain_speckle_names_the_speckle() -> None:
    image, _ = ph.render("lateral", 0)
    reasons = [seed_acquire(image, x, y).reason for x, y in speckle_seeds("lateral", 25, 7)]
    assert sum("plain speckle" in r for r in reasons) >= 20, reasons


def test_a_seed_just_beside_a_target_finds_it() -> None:
    image, truths = ph.render("radius_15", 0)
    t = truths[0]
    acq = seed_acquire(image, t.cx_px + t.a_px + 20, t.cy_px)
    check_first_contour(acq, t, 1.5, 0.6, 1.15)


def test_seed_off_the_image_or_the_frame_is_refused() -> None:
    image, _ = ph.render("scanner_sector", 0)
    assert "off the image area" in seed_acquire(image, 130, 60).reason  # black corner
    assert "outside the frame" in seed_acquire(image, 700, 60).reason
    assert "outside the frame" in seed_acquire(image, float("nan"), 60).reason


def test_a_speckle_notch_still_gives_a_contour_that_winds_once() -> None:
    """A bright notch cut deep into the target: the region is closed and filled, and the
    first contour is simple (the case that used to be flagged self-intersecting)."""
    image, truths = ph.render("lateral", 0)
    t = truths[0]
    notched = image.copy()
    x, y = int(t.cx_px), int(t.cy_px)
    cv2.line(notched, (x - int(t.a_px) - 4, y + 3), (x - 4, y), 120, 3)  # into the centre
    cv2.circle(notched, (x + 10, y - 8), 4, 125, -1)  # and a speckle hole
    acq = seed_acquire(notched, t.cx_px + 8, t.cy_px + 12)
    check_first_contour(acq, t, 2.0, 0.85, 1.1)


def test_contour_from_a_jagged_boundary_winds_once() -> None:
    """A boundary with deep narrow spikes (that h harmonics would turn into loops) gives
    fewer harmonics and a simple contour."""
    phi = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    r = 40 + 25 * (np.cos(24 * phi) > 0.95)  # thin spikes
    pts = np.column_stack([300 + r * np.cos(phi), 240 + r * np.sin(phi)])
    fit = contour_from_boundary(pts, PARAMS.acquire)
    assert fit is not None
    q, h_eff = fit
    assert 1 <= h_eff <= PARAMS.acquire.harmonics
    assert not self_intersects(to_points(q, 256)[::2])


def test_harmonics_follow_the_boundary_length() -> None:
    p = PARAMS.acquire
    assert harmonics_for(2 * math.pi * 10, p) == 3
    assert harmonics_for(2 * math.pi * 5, p) == 2  # never below 2
    assert harmonics_for(2 * math.pi * 60, p) == p.harmonics


# --------------------------------------------------------------------------- re-acquisition
def test_reacquire_guard_blocks_the_same_first_frame_failure() -> None:
    g = ReacquireGuard(limit=2)
    assert not g.lost_fresh("area changed x1.90 in one frame")
    assert g.lost_fresh("area changed x2.41 in one frame")  # same kind, other figures
    assert "re-acquisition stopped" in g.blocked and "area changed" in g.blocked
    g.tracked()
    assert not g.blocked
    assert not g.lost_fresh("contour left the image area (100% outside)")
    assert not g.lost_fresh("contour intersects itself")  # another failure starts again
    assert g.lost_fresh("contour intersects itself")


@pytest.mark.parametrize("sequence", ["neighbour_overlap", "scanner_sector", "contrast_m8"])
def test_automatic_acquisition_takes_the_target_alone(sequence: str) -> None:
    """Without a seed, the darkest plausible region nearest the centre, parted from a dark
    neighbour the darkest Otsu class joins to it, and on a scanner layout."""
    image, truths = ph.render(sequence, 0)
    acq = acquire(image, image_area(image, 4), None, PARAMS.potential, PARAMS.acquire)
    check_first_contour(acq, truths[0], 1.5, 0.85, 1.1)


def _speckle_frame(seed: int) -> np.ndarray:
    """A 640x480 frame of blurred speckle-like noise with no target at all."""
    rng = np.random.default_rng(seed)
    img = 150.0 + 25.0 * rng.standard_normal((480, 640))
    return np.clip(cv2.GaussianBlur(img, (0, 0), 1.5), 0, 255).astype(np.uint8)


def _sample_without_targets(name: str) -> np.ndarray:
    """A pymust sample's first frame with each target covered by the speckle 130 px beside
    it: the scanner's speckle and layout, nothing dark in them."""
    image, truth = first_sample_frame(name)
    image = image.copy()
    rec = truth["frames"][0]
    for t in rec.get("targets", [rec["target"]]):
        r, cx, cy = int(t["a"] + 25), int(t["cx"]), int(t["cy"])
        sx = cx + 130 if cx < 300 else cx - 130
        image[cy - r : cy + r, cx - r : cx + r] = image[cy - r : cy + r, sx - r : sx + r]
    return image


@pytest.mark.parametrize("frame", ["speckle_1", "speckle_2", "speckle_3", "sample01_irregular"])
def test_automatic_acquisition_in_plain_speckle_finds_no_target(frame: str) -> None:
    """Without a seed and with no target in the frame, the darkest regions are speckle spots:
    each fails the contrast its size needs, and nothing is acquired (before, the darkest
    class's region nearest the centre was taken whatever that check said)."""
    if frame.startswith("speckle_"):
        image = _speckle_frame(100 + int(frame[-1]))
    else:
        image = _sample_without_targets(frame)
    acq = acquire(image, image_area(image, 4), None, PARAMS.potential, PARAMS.acquire)
    assert not acq.ok, features(acq.q)
    assert acq.reason, "a refusal says why"


def test_image_area_of_an_odd_sized_frame() -> None:
    """Found at half resolution, the area still covers an odd-sized frame exactly."""
    image, _ = ph.render("scanner_sector", 0)
    big = np.zeros((577, 721), np.uint8)
    big[40:520, 33:673] = image
    found = image_area(big, 4) > 0
    assert found.shape == big.shape
    truth = np.zeros(big.shape, bool)
    truth[40:520, 33:673] = ph.image_area_mask("scanner_sector")
    assert np.count_nonzero(found & ~truth) < 100
    inner = cv2.erode(truth.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
    assert np.count_nonzero(inner & ~found) == 0


def test_a_dark_region_larger_than_a_target_is_refused() -> None:
    """A seed in a dark area wider than the largest target (a shadow, a gel gap) is refused,
    not taken as a huge first contour; a target beside it is found (the surround comes from
    the brighter half of the window's blocks, not the window's median)."""
    image, truths = ph.render("tilt", 0)
    dark = image.copy()
    dark[300:445, 115:492] = (dark[300:445, 115:492] * 0.3).astype(np.uint8)
    for x in (160, 300, 440):
        acq = seed_acquire(dark, x, 390)
        assert not acq.ok, (x, features(acq.q).area)
        assert any(w in acq.reason for w in ("larger than", "too large", "plain speckle")), (
            acq.reason
        )
    # and the target beside it, the dark area filling half its window, is still found
    t = truths[0]
    check_first_contour(seed_acquire(dark, t.cx_px, t.cy_px), t, 1.5, 0.85, 1.1)


def _discs_in_speckle(discs: list[tuple[float, float, float]], seed: int = 3) -> np.ndarray:
    """A 640x480 frame of blurred speckle-like noise (grey 150) with dark discs (grey 40)."""
    rng = np.random.default_rng(seed)
    img = 150.0 + 25.0 * rng.standard_normal((480, 640))
    yy, xx = np.mgrid[0:480, 0:640]
    for cx, cy, r in discs:
        img[np.hypot(xx - cx, yy - cy) <= r] = 40.0 + 10.0 * rng.standard_normal()
    img = cv2.GaussianBlur(img, (0, 0), 1.5)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("rounds", [1, 3])
def test_a_neighbour_left_joined_after_another_was_parted_off_is_parted_too(
    rounds: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A target (r 30) between a small neighbour above (r 14, 3 px overlap, a narrow waist)
    and a large one below (r 44, 8 px overlap, a wider waist): the shallowest erosion that
    parts anything parts the small one only; the seed's part is eroded again and the large
    one goes too (one round alone keeps it, at twice the target's area)."""
    import daemon.tracker.acquire as acquire_module

    monkeypatch.setattr(acquire_module, "SPLIT_ROUNDS", rounds)
    cx, cy, r = 320.0, 230.0, 30.0
    image = _discs_in_speckle([(cx, cy, r), (cx, cy - r - 14 + 3, 14), (cx, cy + r + 44 - 8, 44)])
    acq = seed_acquire(image, cx, cy)
    assert acq.ok, acq.reason
    f = features(acq.q)
    parted = abs(f.area / (math.pi * r * r) - 1.0) < 0.2 and math.hypot(f.cx - cx, f.cy - cy) < 3
    assert parted == (rounds > 1), (rounds, f.area, f.cx, f.cy)


def _bar(image: np.ndarray, x0: float, x1: float, y: float, half_width: float) -> None:
    """Darken a horizontal bar (grey 40) of the given half width in place."""
    yy, xx = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    image[(xx >= x0) & (xx <= x1) & (np.abs(yy - y) <= half_width)] = 40


@pytest.mark.parametrize("cut", [False, True])
def test_a_blob_joined_by_a_neck_is_cut_off(cut: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """A target (r 30) joined by a neck 9 px wide to a dark blob (r 7) on its left: the
    level's bridge through the speckle to a dark spot in a grey neighbour. The blob is too
    small to count as a core (the erosion split keeps it) and the neck too wide for the
    mask's opening; only the opening at the target's scale cuts it off, which leaves the
    first contour on the target (kept, it draws the centroid 3 px toward the blob)."""
    import daemon.tracker.split as split_module

    if not cut:
        monkeypatch.setattr(split_module, "NECK_FRACTION", 0.0)
    cx, cy, r = 320.0, 230.0, 30.0
    rng = np.random.default_rng(5)
    img = 150.0 + 25.0 * rng.standard_normal((480, 640))
    yy, xx = np.mgrid[0:480, 0:640]
    img[np.hypot(xx - cx, yy - cy) <= r] = 40.0
    img[np.hypot(xx - (cx - r - 20), yy - cy) <= 7] = 40.0
    _bar(img, cx - r - 16, cx - r + 3, cy, 4.5)
    image = np.clip(cv2.GaussianBlur(img, (0, 0), 1.5), 0, 255).astype(np.uint8)
    acq = seed_acquire(image, cx, cy)
    assert acq.ok, acq.reason
    f = features(acq.q)
    on_target = math.hypot(f.cx - cx, f.cy - cy) < 1.5 and abs(f.area / (math.pi * r * r) - 1) < 0.1
    assert on_target == cut, (f.cx - cx, f.cy - cy, f.area / (math.pi * r * r))


@pytest.mark.parametrize("cut", [False, True])
@pytest.mark.parametrize(("r_nb", "overlap", "side"), [
    (20, 12, (1, 0)), (20, 12, (0, 1)), (20, 12, (-1, 0)), (15, 10, (0, -1)), (15, 10, (1, 0)),
])  # fmt: skip
def test_a_small_neighbour_merged_without_a_waist_is_cut_at_the_corners(
    cut: bool, r_nb: float, overlap: float, side: tuple[int, int],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A target (r 40) and a disc as dark (r 15-20) whose edge overlaps it by 10-12 px, the
    seed at the target's centre (an operator's): no erosion parts them (the waist is hardly
    narrower than the disc), and the region's centroid lies 7-8 px off the seed. Cut along
    the chord between the two corners where the outlines cross, the first contour is the
    target's; without that cut it takes the disc too (valid and 8 px off, before)."""
    import daemon.tracker.split as split_module

    if not cut:
        monkeypatch.setattr(split_module, "_cut_at_corners", lambda region, *_: region)
    cx, cy, r = 320.0, 230.0, 40.0
    d = r + r_nb - overlap
    image = _discs_in_speckle([(cx, cy, r), (cx + side[0] * d, cy + side[1] * d, r_nb)])
    acq = acquire(image, image_area(image, 4), (cx, cy), PARAMS.potential, PARAMS.acquire,
                  centred_seed=True)
    assert acq.ok, acq.reason
    f = features(acq.q)
    area = f.area / (math.pi * r * r)
    on_target = math.hypot(f.cx - cx, f.cy - cy) < 1.5 and abs(area - 1) < 0.06
    assert on_target == cut, (f.cx - cx, f.cy - cy, area)


def _faint_disc(radius_px: float, grey: float, seed: int = 3) -> np.ndarray:
    """Blurred speckle-like noise (grey 150, sd 25) with a disc of the same noise at a lower
    mean (``grey``) at (320, 230): a target of low contrast, or a speckle-sized dark spot."""
    rng = np.random.default_rng(seed)
    img = 150.0 + 25.0 * rng.standard_normal((480, 640))
    yy, xx = np.mgrid[0:480, 0:640]
    inside = np.hypot(xx - 320, yy - 230) <= radius_px
    img[inside] = grey + 25.0 * rng.standard_normal(np.count_nonzero(inside))
    return np.clip(cv2.GaussianBlur(img, (0, 0), 1.5), 0, 255).astype(np.uint8)


def test_the_contrast_a_region_needs_falls_with_its_size() -> None:
    """A faint disc of radius 35 px (ring contrast 2.6 IQR) is a target; a spot of radius 5
    px (3.0 IQR, 134 px: the size of a dark speckle spot) is not. The single threshold of 2.9
    before took the spot and refused the disc."""
    big = seed_acquire(_faint_disc(35.0, 143.0), 320.0, 230.0)
    assert big.ok, big.reason
    f = features(big.q)
    assert math.hypot(f.cx - 320.0, f.cy - 230.0) < 2.0, (f.cx, f.cy)
    assert abs(f.area / (math.pi * 35**2) - 1) < 0.2, f.area
    assert 2.2 < big.contrast < 2.9, big.contrast
    spot = seed_acquire(_faint_disc(5.0, 133.0), 320.0, 230.0)
    assert not spot.ok
    assert "plain speckle" in spot.reason, spot.reason
    assert "a target of its size needs" in spot.reason, spot.reason
    assert spot.contrast > 2.9, spot.contrast
