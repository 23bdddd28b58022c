"""Acquisition: the scanner's image area, and a target's first contour from a seed point.

From a seed inside the target (thesis step 2, made automatic): multi-level Otsu on the
filtered image inside the image area, the darkest class, an opening with a disk, the connected
region containing (or nearest to) the seed, its outer boundary, re-sampled evenly, its
descriptors. Without a seed the darkest plausible region nearest the image centre is taken.
Nothing plausible gives ``Acquisition(ok=False, reason=...)``, never an exception.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from daemon.tracker.descriptors import from_points, make_positive, resample_polygon
from daemon.tracker.potentials import PotentialParams, disk, smooth


@dataclass(frozen=True, slots=True)
class Acquisition:
    ok: bool
    q: np.ndarray | None = None
    reason: str = ""
    area_px: float = 0.0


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
    search_radius_px: float = 80.0  # how far from the seed a region may be
    min_contrast: float = 0.8  # (ring - inside level) / interquartile range of the raw area


def image_area(frame: np.ndarray, margin_px: int = 4, threshold: int = 6) -> np.ndarray:
    """The scanner's image area as a uint8 0/1 mask: the largest bright-ish connected region,
    closed and made convex (B-mode sectors and rectangles are convex), eroded by a margin.

    Overlays (text, scales) are separate, smaller regions and drop out.
    """
    mask = (cv2.blur(frame, (5, 5)) > threshold).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=4)
    out = np.zeros(frame.shape, np.uint8)
    if n <= 1:
        out[:] = 1
        return out
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    pts = cv2.findNonZero((labels == k).astype(np.uint8))
    hull = cv2.convexHull(pts)
    cv2.fillPoly(out, [hull], 1)
    if margin_px > 0:
        out = cv2.erode(out, disk(margin_px))
    return out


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


def acquire(
    frame: np.ndarray,
    roi: np.ndarray,
    seed_xy: tuple[float, float] | None,
    pot: PotentialParams,
    params: AcquireParams,
    exclude: np.ndarray | None = None,
) -> Acquisition:
    """A first contour from a seed point (or, with None, nearest the image-area centre).

    ``exclude`` (uint8 0/1) masks regions already tracked, so two targets never share one.
    """
    ys, xs = np.nonzero(roi)
    if xs.size == 0:
        return Acquisition(False, reason="no image area in the frame")
    if seed_xy is None:
        seed = (float(xs.mean()), float(ys.mean()))
        search = float("inf")
    else:
        seed = (float(seed_xy[0]), float(seed_xy[1]))
        search = params.search_radius_px
        h, w = frame.shape
        if not (0 <= seed[0] < w and 0 <= seed[1] < h):
            return Acquisition(
                False, reason=f"seed ({seed[0]:.0f}, {seed[1]:.0f}) outside the frame"
            )
    g = smooth(frame, pot)
    g8 = np.clip(g, 0, 255).astype(np.uint8)
    inside = g8[roi > 0]
    cuts = multi_otsu_thresholds(inside, params.otsu_levels)
    dark = ((g8 < cuts[0]) & (roi > 0)).astype(np.uint8)
    if exclude is not None:
        dark &= (exclude == 0).astype(np.uint8)
    if params.morph_radius_px > 0:
        dark = cv2.morphologyEx(dark, cv2.MORPH_OPEN, disk(params.morph_radius_px))
    n, labels, stats, cents = cv2.connectedComponentsWithStats(dark, connectivity=8)
    roi_area = float(xs.size)
    q25, q75 = np.percentile(frame[roi > 0], [25, 75])  # the raw speckle's spread
    spread = max(float(q75 - q25), 1.0)
    best, best_score, why = None, np.inf, "no dark region found"
    sx, sy = int(round(seed[0])), int(round(seed[1]))
    seed_label = labels[sy, sx] if 0 <= sy < labels.shape[0] and 0 <= sx < labels.shape[1] else 0
    for k in range(1, n):
        area = float(stats[k, cv2.CC_STAT_AREA])
        if area < params.min_area_px:
            why = f"dark regions too small (< {params.min_area_px:g} px)"
            continue
        if area > params.max_area_fraction * roi_area:
            why = "dark region too large for a target"
            continue
        comp = (labels == k).astype(np.uint8)
        cnts, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        c = max(cnts, key=cv2.contourArea)
        hull_area = cv2.contourArea(cv2.convexHull(c))
        solidity = cv2.contourArea(c) / hull_area if hull_area > 0 else 0.0
        if solidity < params.min_solidity:
            why = f"dark regions not compact (solidity < {params.min_solidity:g})"
            continue
        x, y, w_, h_ = stats[k, :4]
        pad = 10
        sl = np.s_[max(y - pad, 0) : y + h_ + pad, max(x - pad, 0) : x + w_ + pad]
        local = comp[sl]
        ring = (cv2.dilate(local, disk(8)) > 0) & (cv2.dilate(local, disk(2)) == 0)
        ring &= roi[sl] > 0
        if not ring.any():
            continue
        contrast = (float(np.median(g[sl][ring])) - float(np.median(g[sl][local > 0]))) / spread
        if contrast < params.min_contrast:
            why = f"no region darker than its surroundings (contrast {contrast:.2f} IQR)"
            continue
        if k == seed_label:
            dist = 0.0
        else:
            d = cv2.pointPolygonTest(c, seed, True)
            dist = max(-d, 0.0)
        if dist > search:
            why = f"no dark region within {search:g} px of the seed"
            continue
        # nearest first; among regions containing the seed, the seed's own
        score = dist
        if score < best_score:
            best, best_score = c, score
    if best is None:
        return Acquisition(False, reason=why)
    boundary = best.reshape(-1, 2).astype(float)
    even = resample_polygon(boundary, params.points)
    q = make_positive(from_points(even, params.harmonics))
    return Acquisition(True, q=q, area_px=float(cv2.contourArea(best)))
