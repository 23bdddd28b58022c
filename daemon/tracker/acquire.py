"""Acquisition: a target's first contour from a seed point (or, without one, the darkest
plausible region nearest the image centre), and the scanner's image area (``imagearea``).

Without a seed: multi-level Otsu on the image area, the darkest class, its compact regions
darker than their surroundings, nearest the image centre first; each taken again as from a
seed at its deepest inside point (below), which parts a neighbour the class joined to it and
checks its contrast (most of the darkest class of plain speckle is speckle spots); the first
that passes is the target, none passing, no target.

From a seed (thesis step 2, made automatic), in a window around it only:
1. the filtered image (speckle filter, Gaussian) smoothed once more, so that a target of low
   contrast (-8 dB, CNR about 2 in the raw speckle) stands well clear of the speckle;
2. the surround's level and the speckle's spread (the median of the medians and of the
   interquartile ranges of the brighter half of the window's 48 px blocks on the image area:
   neither a large dark structure nor the depth gain's trend across the window sets them),
   the seed's level (median of a small square): a seed not clearly
   darker than the surround moves to the darkest point within the search radius (a seed
   beside a small target, a target moved off its last centre), and if that is no darker it
   is in plain speckle and is refused, saying so;
3. the region darker than the level ``level_fraction`` (0.55) of the way from the seed's level
   to the surround's that holds the seed, opened (speckle bridges), closed (notches), its
   holes filled (the
   displayed edge of a blurred, log-compressed target sits inside its true edge, so halfway
   would take it small);
4. split from a touching or overlapping dark neighbour: eroded by two thirds of the target's
   inscribed radius the region falls into cores (a region then still larger than any target
   is refused, below); the seed's part is eroded again, a whole pixel deeper at a time from
   0.2 to 0.9 of it, and falls, at the first depth deeper than the waist, into cores, one
   per blob (a core counts when its own inscribed radius is at least 0.3 of the target's
   and rises 1 px above the erosion: one target, lobed or elongated, keeps a single core at
   every depth on the phantom and the pymust sets, while a neighbour of 20 px beside a 35 px
   target stands above the erosion only over a pixel or two of depth, and a grey one, of
   which the level keeps only the darker speckle, only at shallow depths); each pixel goes
   to the nearest core, which cuts across the waist, and the part nearest the seed is
   eroded again (up to SPLIT_ROUNDS times: one neighbour parted off may leave another
   joined across a wider waist; once one is parted off, a further core must stand above the
   erosion by LATER_MIN_RISE of its own height, which a lobe of the target does not); a
   region whose centroid lies far from a seed put at the target's centre is parted also
   where the neighbour's core clears the erosion by under a pixel, if that brings the
   seed's part's centroid twice as near (and keeps half the region, or is a convex target
   a larger neighbour merged with)
   (``part_at_an_off_centre_seed``), or, where no erosion parts it, along the chord between
   two of its concave corners (a smaller disc merged without a waist); opened at the
   target's scale (``without_appendages``: a dark spot in a grey neighbour, joined by a
   neck of the level's speckle and too small to count as a core, is cut off); then a
   closing seals notches;
5. its outer boundary, re-sampled evenly, its descriptors, with the harmonics limited so no
   harmonic describes a wavelength shorter than ``min_wavelength_px`` of the boundary (small
   targets get fewer) and lowered further until the contour winds once without crossing itself;
6. the region's contrast against its own surrounding ring checked again (a region that
   leaked into the speckle, or a speckle spot, fails it), and its size (a region touching the
   window's inner sides is larger than any target: a shadow, a gap).

A dark structure that fills more than half the window's blocks around a target (a large
shadow beside it) darkens the surround: the seed is then refused as not dark enough, the safe
way to fail.

Nothing plausible gives ``Acquisition(ok=False, reason=...)``, never an exception.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from daemon.tracker.descriptors import (
    from_points,
    make_positive,
    resample_polygon,
    self_intersects,
    to_points,
)
from daemon.tracker.imagearea import fill_holes, image_area  # noqa: F401  (re-exported)
from daemon.tracker.potentials import PotentialParams, disk, smooth
from daemon.tracker.split import (
    LATER_MIN_RISE,
    SPLIT_FRACTION_MAX,
    SPLIT_FRACTION_MIN,
    part_at_an_off_centre_seed,
    solidity,
    split_at_seed,
    without_appendages,
)


@dataclass(frozen=True, slots=True)
class Acquisition:
    ok: bool
    q: np.ndarray | None = None
    reason: str = ""
    area_px: float = 0.0
    harmonics: int = 0  # harmonics the first contour uses (the higher ones are zero)
    contrast: float = 0.0  # (surround - region level) / speckle spread of the filtered image


@dataclass(frozen=True, slots=True)
class AcquireParams:
    """The configured values (no defaults: they live in ``daemon/config.py``), then constants."""

    harmonics: int
    points: int
    otsu_levels: int
    morph_radius_px: int
    min_area_px: float
    max_area_fraction: float = 0.25  # of the image area
    min_solidity: float = 0.6
    search_radius_px: float = 80.0  # how far from the seed a region may be (no seed: any)
    min_contrast: float = 0.8  # (ring - inside level) / interquartile range of the raw area
    max_radius_px: float = 100.0  # the largest target the window around a seed holds
    extra_sigma_px: float = 2.0  # smoothing beyond the tracker's, for the mask only
    min_seed_contrast: float = 1.6  # surround - seed level, in interquartile ranges of the mask
    # surround ring - region, likewise: at least this, and more for a smaller region (the
    # speckle's error of a region's level falls with the square root of the grains it holds):
    # min_region_contrast + region_contrast_px / sqrt(region's pixels) (region_contrast_for)
    min_region_contrast: float = 2.0
    region_contrast_px: float = 13.0
    split_fraction: float = 0.65  # of the inscribed radius: the disk that parts neighbours
    block_px: int = 48  # blocks of the window whose statistics give the surround
    level_fraction: float = 0.55  # the mask's level from the seed's (0) to the surround's (1)
    min_wavelength_px: float = 20.0  # the shortest boundary wavelength a harmonic may take


def polygon_area_mask(shape: tuple[int, int], polygon: np.ndarray) -> np.ndarray:
    out = np.zeros(shape, np.uint8)
    cv2.fillPoly(out, [np.round(np.asarray(polygon)).astype(np.int32)], 1)
    return out


def multi_otsu_thresholds(values: np.ndarray, classes: int) -> np.ndarray:
    """Thresholds (classes - 1) maximising the between-class variance of 8-bit values.

    Dynamic programming over the 256-bin histogram: O(classes * 256^2), exact.
    """
    hist = np.bincount(values.ravel(), minlength=256).astype(float)
    p = hist / max(hist.sum(), 1.0)
    w = np.r_[0.0, np.cumsum(p)]
    mu = np.r_[0.0, np.cumsum(p * np.arange(256))]
    # cost of class [i, j): (mu_j - mu_i)^2 / (w_j - w_i)
    i = np.arange(257)[:, None]
    j = np.arange(257)[None, :]
    dw = w[j] - w[i]
    dm = mu[j] - mu[i]
    with np.errstate(divide="ignore", invalid="ignore"):
        cost = np.where((j > i) & (dw > 0), dm * dm / np.where(dw > 0, dw, 1), -np.inf)
        cost = np.where((j > i) & (dw <= 0), 0.0, cost)
    best = cost[0].copy()  # one class covering [0, j)
    back = []
    for _ in range(classes - 1):
        tot = best[:, None] + cost  # split at i: best[i] + cost[i, j]
        arg = np.argmax(tot, axis=0)
        back.append(arg)
        best = tot[arg, np.arange(257)]
    cuts = []
    jj = 256
    for arg in reversed(back):
        jj = int(arg[jj])
        cuts.append(jj)
    return np.array(sorted(cuts))


# --------------------------------------------------------------------------- shared steps
def harmonics_for(perimeter_px: float, params: AcquireParams) -> int:
    """Harmonics a boundary of this length may carry: none with a wavelength below
    ``min_wavelength_px``, at least 2, at most the design's."""
    return int(min(params.harmonics, max(2, math.floor(perimeter_px / params.min_wavelength_px))))


def limit_harmonics(q: np.ndarray, h_eff: int) -> np.ndarray:
    """q with the harmonics above ``h_eff`` set to zero (same length)."""
    n = q.shape[0] // 2
    h = (n - 1) // 2
    out = q.copy()
    if h_eff < h:
        for base in (0, n):
            out[base + 1 + h_eff : base + 1 + h] = 0.0  # a_l / c_l
            out[base + 1 + h + h_eff : base + n] = 0.0  # b_l / d_l
    return out


def contour_from_boundary(
    boundary: np.ndarray, params: AcquireParams
) -> tuple[np.ndarray, int] | None:
    """Descriptors of a closed pixel boundary, with the harmonics limited by its length and
    lowered until the contour winds once without crossing itself; None if none does."""
    pts = boundary.reshape(-1, 2).astype(float)
    closed = np.vstack([pts, pts[:1]])
    perimeter = float(np.hypot(*np.diff(closed, axis=0).T).sum())
    even = resample_polygon(pts, params.points)
    full = make_positive(from_points(even, params.harmonics))
    step = max(1, params.points // 64)
    for h_eff in range(harmonics_for(perimeter, params), 0, -1):
        q = limit_harmonics(full, h_eff)
        if not self_intersects(to_points(q, params.points)[::step]):
            return make_positive(q), h_eff
    return None


SPLIT_ROUNDS = 3  # neighbours parted off one after another at most
AUTO_CANDIDATES = 6  # regions of the darkest class tried as seeds without one, nearest first
AUTO_CONTRAST_PX = 16.0  # region_contrast_px for those (region_contrast_for)


def _sealed(
    region: np.ndarray, on: np.ndarray, offset: tuple[int, int], seed: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """The region closed (notches), its holes filled, on the image area, and its outer
    boundary that holds the seed (window coordinates + ``offset``)."""
    region = fill_holes(cv2.morphologyEx(region, cv2.MORPH_CLOSE, disk(3)) & on)
    cnts, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE, offset=offset)
    sx, sy = float(seed[0]), float(seed[1])
    inside = [c for c in cnts if cv2.pointPolygonTest(c, (sx, sy), False) >= 0]
    return region, max(inside or cnts, key=cv2.contourArea)


def region_contrast_for(area_px: int, params: AcquireParams, searched: bool = False) -> float:
    """The ring contrast (IQR) a region of ``area_px`` pixels needs to count as a target;
    ``searched``: without an operator's seed, where the darkest regions of a frame are tried
    one after another (AUTO_CANDIDATES) and again on later frames while nothing is found,
    each a chance for a speckle spot to pass: AUTO_CONTRAST_PX instead of
    ``region_contrast_px`` (the least target measured needs 13.6, speckle spots 12.2).

    A spot of plain speckle dark enough to hold a seed reaches a contrast that falls with
    its size, as the speckle's error of its level does (with the square root of the grains
    in it): of 2340 seeds in plain speckle on 79 pymust sequences at 0.1 mm/px (five draws),
    1838 gave a region; those of about 100 px reached 3.19, of 200-400 px 2.75, none was
    over 700 px, and (contrast - 2) sqrt(area) reached 12.2. The targets measure 2.92 (radius 8 px,
    x0.15: 13.6) to 7; the faintest (x0.4, -8 dB) 2.31-2.37 at 3800-5400 px (19-27). The
    single threshold of 2.9 before let 17 of those speckle spots (all under 190 px) through
    and refused the faint targets."""
    k = AUTO_CONTRAST_PX if searched else params.region_contrast_px
    return params.min_region_contrast + k / math.sqrt(max(area_px, 1))


# --------------------------------------------------------------------------- from a seed
def _seed_window(
    shape: tuple[int, int], seed: tuple[float, float], params: AcquireParams
) -> tuple[int, int, int, int]:
    half = int(params.max_radius_px + params.search_radius_px / 2)
    h, w = shape
    sx, sy = int(round(seed[0])), int(round(seed[1]))
    return max(sx - half, 0), max(sy - half, 0), min(sx + half + 1, w), min(sy + half + 1, h)


def acquire_from_seed(
    frame: np.ndarray,
    roi: np.ndarray,
    seed: tuple[float, float],
    pot: PotentialParams,
    params: AcquireParams,
    exclude: np.ndarray | None = None,
    centred_seed: bool = False,
    searched: bool = False,
) -> Acquisition:
    """A first contour around a seed inside the target (steps in the module docstring);
    ``centred_seed``: the seed was put at the target's centre (an operator's, not a lost
    target's last centre), which parts a region far off-centre of it
    (``part_at_an_off_centre_seed``); ``searched``: the seed is one of several regions
    tried without an operator's seed, which asks more contrast of it
    (``region_contrast_for``)."""
    x0, y0, x1, y1 = _seed_window(frame.shape, seed, params)
    sx, sy = int(round(seed[0])) - x0, int(round(seed[1])) - y0
    on = roi[y0:y1, x0:x1] > 0
    if exclude is not None:
        on &= exclude[y0:y1, x0:x1] == 0
    if not on[sy, sx]:
        where = "on a target already tracked" if roi[sy + y0, sx + x0] else "off the image area"
        return Acquisition(False, reason=f"seed ({seed[0]:.0f}, {seed[1]:.0f}) is {where}")
    g = smooth(frame[y0:y1, x0:x1], pot)
    if params.extra_sigma_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), params.extra_sigma_px)
    stats = _surround_stats(g, on, params.block_px)
    if stats is None:
        return Acquisition(False, reason=f"seed ({seed[0]:.0f}, {seed[1]:.0f}) has too little "
                           "image area around it")
    surround, spread = stats
    seed_level = _level_at(g, sx, sy)
    seed_contrast = (float(surround) - seed_level) / spread
    if seed_contrast < params.min_seed_contrast:
        # the seed beside a target (or a target moved off its last centre): the darkest
        # point within the search radius, if that is a target's level
        nx, ny = _darkest_near(g, on, sx, sy, params.search_radius_px)
        level = _level_at(g, nx, ny)
        if (float(surround) - level) / spread < params.min_seed_contrast:
            return Acquisition(
                False,
                reason=f"seed ({seed[0]:.0f}, {seed[1]:.0f}) is in plain speckle: its level "
                f"is {seed_contrast:.2f} interquartile ranges below the surround (a target "
                f"needs {params.min_seed_contrast:g}), and no darker spot within "
                f"{params.search_radius_px:g} px",
                contrast=seed_contrast,
            )
        sx, sy, seed_level = nx, ny, level
        at = (f"seed ({seed[0]:.0f}, {seed[1]:.0f}) is in plain speckle: the darkest spot "
              f"within {params.search_radius_px:g} px, at ({nx + x0}, {ny + y0}),")
        centred = False  # the darkest spot is no target's centre
    else:
        at = f"the dark region at the seed ({seed[0]:.0f}, {seed[1]:.0f})"
        centred = True
    level = seed_level + params.level_fraction * (float(surround) - seed_level)
    dark = ((g < level) & on).astype(np.uint8)
    if params.morph_radius_px > 0:
        opened = cv2.morphologyEx(dark, cv2.MORPH_OPEN, disk(params.morph_radius_px))
        if opened[sy, sx]:  # a target smaller than the disk keeps the unopened mask
            dark = opened
    n, labels = cv2.connectedComponents(dark, connectivity=8)
    k = labels[sy, sx]
    if k == 0:
        return Acquisition(False, reason=f"{at} holds no region darker than the level")
    # the rest on the region's bounding box (and a margin for the closing and the ring)
    bx, by, bw, bh = cv2.boundingRect((labels == k).astype(np.uint8))
    pad = 12
    cx0, cy0 = max(bx - pad, 0), max(by - pad, 0)
    cx1, cy1 = min(bx + bw + pad, on.shape[1]), min(by + bh + pad, on.shape[0])
    crop = np.s_[cy0:cy1, cx0:cx1]
    region = (labels[crop] == k).astype(np.uint8)
    region = fill_holes(cv2.morphologyEx(region, cv2.MORPH_CLOSE, disk(3)))  # notches first
    first = split_at_seed(region, sx - cx0, sy - cy0, params.split_fraction)
    later = first is not region  # a neighbour parted off: a further one must stand higher
    region, c = _sealed(first, on[crop], (cx0, cy0), (sx, sy))
    area = float(cv2.contourArea(c))
    if area < params.min_area_px:
        return Acquisition(
            False, reason=f"{at} is too small for a target ({area:.0f} < "
            f"{params.min_area_px:g} px): plain speckle"
        )
    if area > params.max_area_fraction * float(np.count_nonzero(roi)):
        return Acquisition(False, reason=f"{at} is too large for a target")
    bx, by, bw, bh = cv2.boundingRect(c)
    fh, fw = frame.shape
    # touching a side of the window that is not the frame's own: it goes on beyond the window
    if (bx <= 0 < x0) or (by <= 0 < y0) or (bx + bw >= on.shape[1] and x1 < fw) or (
        by + bh >= on.shape[0] and y1 < fh
    ):
        return Acquisition(
            False, reason=f"{at} is larger than {params.max_radius_px:g} px in radius (it "
            "leaks into its surroundings)"
        )
    # a bounded region (not one that leaks: plain speckle, a shadow) may still hold a
    # neighbour joined across a wider waist, whether the first erosion parted another from
    # it or not: erode deeper, and again on the seed's part (the shallowest depth that
    # parts one neighbour off may leave another, joined across a wider waist)
    parted = region
    for _ in range(SPLIT_ROUNDS):
        part = split_at_seed(parted, sx - cx0, sy - cy0, SPLIT_FRACTION_MIN, SPLIT_FRACTION_MAX,
                             min_rise=LATER_MIN_RISE if later else 0.0)
        if part is parted:
            break
        parted, later = part, True
    if centred and centred_seed:
        parted = part_at_an_off_centre_seed(parted, sx - cx0, sy - cy0)
    parted = without_appendages(parted, sx - cx0, sy - cy0)
    if parted is not region:
        region, c = _sealed(parted, on[crop], (cx0, cy0), (sx, sy))
        area = float(cv2.contourArea(c))
    contrast = _ring_contrast(g[crop], region, on[crop], spread)  # the pad holds the ring
    needed = region_contrast_for(int(np.count_nonzero(region)), params, searched)
    if contrast < needed:
        return Acquisition(
            False, reason=f"{at} is only {contrast:.2f} interquartile ranges darker than its "
            f"surroundings (a target of its size needs {needed:.2f}): plain speckle",
            contrast=contrast,
        )
    fit = contour_from_boundary(c.reshape(-1, 2) + (x0, y0), params)
    if fit is None:
        return Acquisition(False, reason="the region's boundary gives no simple contour")
    q, h_eff = fit
    return Acquisition(True, q=q, area_px=area, harmonics=h_eff, contrast=contrast)


def _surround_stats(g: np.ndarray, on: np.ndarray, block_px: int) -> tuple[float, float] | None:
    """The surround's level and the speckle's spread: the median of the block medians and
    interquartile ranges of the brighter half of the window's blocks (mostly on the image
    area), so neither a large dark structure nor the depth gain's trend across the window
    sets them."""
    meds, iqrs = [], []
    h, w = g.shape
    full = _full_block_stats(g, on, block_px)  # the blocks wholly on the area, in one call
    for y in range(0, h - block_px // 2, block_px):
        for x in range(0, w - block_px // 2, block_px):
            if (y, x) in full:
                lo, mid, hi = full[(y, x)]
            else:
                m = on[y : y + block_px : 2, x : x + block_px : 2]
                if np.count_nonzero(m) < 0.5 * m.size:
                    continue
                lo, mid, hi = np.percentile(
                    g[y : y + block_px : 2, x : x + block_px : 2][m], [25, 50, 75]
                )
            meds.append(mid)
            iqrs.append(hi - lo)
    if len(meds) < 2:
        return None
    order = np.argsort(meds)[len(meds) // 2 :]
    return float(np.median(np.asarray(meds)[order])), max(float(np.median(
        np.asarray(iqrs)[order])), 1.0)


def _full_block_stats(
    g: np.ndarray, on: np.ndarray, block_px: int
) -> dict[tuple[int, int], tuple[float, float, float]]:
    """(25th, 50th, 75th percentile) of every whole block (every other pixel) lying wholly
    on the area, keyed by its top-left (y, x): one percentile call for them all, the same
    values as block by block."""
    if block_px % 2:
        return {}
    b, ny, nx = block_px // 2, g.shape[0] // block_px, g.shape[1] // block_px
    if ny == 0 or nx == 0:
        return {}
    g2 = g[: ny * block_px : 2, : nx * block_px : 2]
    on2 = on[: ny * block_px : 2, : nx * block_px : 2]
    vals = g2.reshape(ny, b, nx, b).transpose(0, 2, 1, 3).reshape(ny * nx, b * b)
    whole = on2.reshape(ny, b, nx, b).all(axis=(1, 3)).ravel()
    idx = np.flatnonzero(whole)
    if idx.size == 0:
        return {}
    pct = np.percentile(vals[idx], [25, 50, 75], axis=1)
    return {
        (int(k // nx) * block_px, int(k % nx) * block_px): (pct[0, j], pct[1, j], pct[2, j])
        for j, k in enumerate(idx)
    }


def _level_at(g: np.ndarray, x: int, y: int, radius_px: int = 3) -> float:
    """Median of the image in a small square around (x, y)."""
    r = radius_px
    return float(np.median(g[max(y - r, 0) : y + r + 1, max(x - r, 0) : x + r + 1]))


def _darkest_near(
    g: np.ndarray, on: np.ndarray, x: int, y: int, radius_px: float
) -> tuple[int, int]:
    """The darkest pixel of ``g`` on the image area within ``radius_px`` of (x, y)."""
    h, w = g.shape
    r = int(radius_px)
    y0, y1, x0, x1 = max(y - r, 0), min(y + r + 1, h), max(x - r, 0), min(x + r + 1, w)
    yy, xx = np.ogrid[y0 - y : y1 - y, x0 - x : x1 - x]
    near = (xx * xx + yy * yy <= r * r) & on[y0:y1, x0:x1]
    patch = np.where(near, g[y0:y1, x0:x1], np.inf)
    k = int(np.argmin(patch))
    return x0 + k % patch.shape[1], y0 + k // patch.shape[1]


def _ring_contrast(g: np.ndarray, region: np.ndarray, on: np.ndarray, spread: float) -> float:
    """(median of the ring 3..9 px outside the region - median inside) / spread."""
    ring = (cv2.dilate(region, disk(9)) > 0) & (cv2.dilate(region, disk(3)) == 0) & on
    if not ring.any():
        return 0.0
    return (float(np.median(g[ring])) - float(np.median(g[region > 0]))) / spread


# --------------------------------------------------------------------------- no seed
def acquire(
    frame: np.ndarray,
    roi: np.ndarray,
    seed_xy: tuple[float, float] | None,
    pot: PotentialParams,
    params: AcquireParams,
    exclude: np.ndarray | None = None,
    centred_seed: bool = False,
) -> Acquisition:
    """A first contour from a seed point (or, with None, nearest the image-area centre;
    ``centred_seed``: see ``acquire_from_seed``).

    ``exclude`` (uint8 0/1) masks regions already tracked, so two targets never share one.
    """
    if not roi.any():
        return Acquisition(False, reason="no image area in the frame")
    if seed_xy is not None:
        seed = (float(seed_xy[0]), float(seed_xy[1]))
        h, w = frame.shape
        if not (math.isfinite(seed[0]) and math.isfinite(seed[1])) or not (
            0 <= seed[0] < w and 0 <= seed[1] < h
        ):
            return Acquisition(
                False, reason=f"seed ({seed[0]:.0f}, {seed[1]:.0f}) outside the frame"
            )
        return acquire_from_seed(frame, roi, seed, pot, params, exclude, centred_seed)
    ys, xs = np.nonzero(roi)
    found, why = _dark_candidates(frame, roi, (float(xs.mean()), float(ys.mean())), pot, params,
                                  exclude)
    # each region found, nearest the centre first, taken again from its inside point as from
    # a seed: the local level, a neighbour that the darkest class joined to it parted, and
    # the checks a seed's region passes (its contrast for its size: most of the darkest
    # class of plain speckle is speckle spots); the first that passes is the target
    for c in found[:AUTO_CANDIDATES]:
        fit = contour_from_boundary(c.reshape(-1, 2), params)
        if fit is None:
            why = "the region's boundary gives no simple contour"
            continue
        x, y = _inside_point(fit[0])
        again = acquire_from_seed(frame, roi, (x, y), pot, params, exclude, searched=True)
        if again.ok:
            return again
        why = again.reason
    return Acquisition(False, reason=why)


def _inside_point(q: np.ndarray) -> tuple[float, float]:
    """The point deepest inside the contour q (its distance map's maximum), in frame px."""
    pts = to_points(q, 128)
    lo = np.floor(pts.min(axis=0)).astype(int) - 2
    hi = np.ceil(pts.max(axis=0)).astype(int) + 3
    m = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), np.uint8)
    cv2.fillPoly(m, [np.round(pts - lo).astype(np.int32)], 1)
    dist = cv2.distanceTransform(m, cv2.DIST_L2, 3)
    k = int(np.argmax(dist))
    return float(lo[0] + k % m.shape[1]), float(lo[1] + k // m.shape[1])


def _dark_candidates(
    frame: np.ndarray,
    roi: np.ndarray,
    centre: tuple[float, float],
    pot: PotentialParams,
    params: AcquireParams,
    exclude: np.ndarray | None,
) -> tuple[list[np.ndarray], str]:
    """Multi-level Otsu on the image area, the darkest class, opened, its compact regions
    darker than their surroundings, cleaned (holes filled, notches closed, outer boundary,
    frame px), nearest ``centre`` first; and why there is none."""
    g = smooth(frame, pot)
    g8 = np.clip(g, 0, 255).astype(np.uint8)
    cuts = multi_otsu_thresholds(g8[roi > 0], params.otsu_levels)
    dark = ((g8 < cuts[0]) & (roi > 0)).astype(np.uint8)
    if exclude is not None:
        dark &= (exclude == 0).astype(np.uint8)
    if params.morph_radius_px > 0:
        dark = cv2.morphologyEx(dark, cv2.MORPH_OPEN, disk(params.morph_radius_px))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(dark, connectivity=8)
    roi_area = float(np.count_nonzero(roi))
    q25, q75 = np.percentile(frame[roi > 0], [25, 75])  # the raw speckle's spread
    spread = max(float(q75 - q25), 1.0)
    found: list[tuple[float, np.ndarray]] = []
    why = "no dark region found"
    for k in range(1, n):
        area = float(stats[k, cv2.CC_STAT_AREA])
        if area < params.min_area_px:
            why = f"dark regions too small (< {params.min_area_px:g} px)"
            continue
        if area > params.max_area_fraction * roi_area:
            why = "dark region too large for a target"
            continue
        x, y, w_, h_ = stats[k, :4]
        pad = 10
        sl = np.s_[max(y - pad, 0) : y + h_ + pad, max(x - pad, 0) : x + w_ + pad]
        local = fill_holes((labels[sl] == k).astype(np.uint8))
        local = cv2.morphologyEx(local, cv2.MORPH_CLOSE, disk(3))
        cnts, _ = cv2.findContours(local, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        c = max(cnts, key=cv2.contourArea)
        if solidity(c) < params.min_solidity:
            why = f"dark regions not compact (solidity < {params.min_solidity:g})"
            continue
        ring = (cv2.dilate(local, disk(8)) > 0) & (cv2.dilate(local, disk(2)) == 0)
        ring &= roi[sl] > 0
        if not ring.any():
            continue
        contrast = (float(np.median(g[sl][ring])) - float(np.median(g[sl][local > 0]))) / spread
        if contrast < params.min_contrast:
            why = f"no region darker than its surroundings (contrast {contrast:.2f} IQR)"
            continue
        c = c + (sl[1].start, sl[0].start)
        found.append((max(-cv2.pointPolygonTest(c, centre, True), 0.0), c))
    found.sort(key=lambda sc: sc[0])
    return [c for _, c in found], why


# --------------------------------------------------------------------------- re-acquisition
def _failure_kind(reason: str) -> str:
    """A loss reason without its figures ("area changed x1.90 in one frame" -> "area changed
    x in one frame"), so the same failure with other numbers counts as the same."""
    return " ".join("".join(ch for ch in reason if not (ch.isdigit() or ch in ".%")).split())


@dataclass(slots=True)
class ReacquireGuard:
    """Stops a re-acquisition loop: a target re-acquired and lost again on its first frame for
    the same reason ``limit`` times in a row is not re-acquired again (the frame's content
    gives the same bad start each time). Any frame tracked after an acquisition resets it.

    The tracker calls ``lost_fresh(reason)`` when a target just acquired (or re-acquired) is
    lost on its first frame, ``tracked()`` after a frame it tracked, and checks ``blocked``
    (the reason to report, or "") before re-acquiring.
    """

    limit: int = 2
    kind: str = ""
    count: int = 0
    blocked: str = ""

    def lost_fresh(self, reason: str) -> bool:
        """Count a loss on the first frame after acquisition; True when it blocks."""
        kind = _failure_kind(reason)
        self.count = self.count + 1 if kind == self.kind else 1
        self.kind = kind
        if self.count >= self.limit:
            self.blocked = (
                f"re-acquisition stopped: lost {self.count} times in a row on the first frame "
                f"after acquisition ({reason})"
            )
        return bool(self.blocked)

    def tracked(self) -> None:
        self.kind, self.count, self.blocked = "", 0, ""
