"""How far to trust a tracked contour: a per-frame quality in 0..1 from the evidence at hand.

The region and edge forces balance on a contour wherever it settles, so convergence alone
says nothing about being on the target (a contour half off it, or spilled into a touching
dark neighbour, converges too). What does:

- edge support: the fraction of normals whose intensity profile crosses the region level
  near the contour (darker a few px inside, brighter a few px outside, by a good part of the
  target's contrast). A contour part lying in the target, in the speckle, or across a dark
  neighbour it has merged with has no such crossing;
- residual creep: the last windowed mean displacement against the tolerance;
- the prediction's miss (px, against the target's size) and the area rate beyond the
  predicted one: a jump the motion model did not expect;
- the region contrast against the contrast at acquisition;
- the area's growth since a dark neighbour began to touch the target (part of the contour
  without an edge across it): a contour creeping into the neighbour grows, the target
  alone seldom does at that moment;
- the target's size: the filter chain places an edge within about a pixel, so below a radius
  of about 12 px the area cannot be trusted within 15 % (2 dr / r), whatever else says; in
  fainter or grainier speckle (contrast-to-noise below CNR_REF, measured on the smoothed
  image) the edge is placed that much less well (the precision of a level crossing is the
  blur over the contrast-to-noise ratio), and the size needed grows with it. The size is the
  smaller of this frame's and the last valid frame's: a contour does not earn trust by
  growing.

Each gives a factor in 0..1 and the quality is their product: any one piece of evidence
against the contour is enough to lower it (fail safe).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

SUPPORT_FULL = 0.85  # edge support at which the support factor reaches 1
SUPPORT_NONE = 0.45  # ... and 0
EDGE_PRECISION_PX = 1.0  # how well the filtered image places an edge (bias included)
MIN_STEP_FRACTION = 0.3  # a crossing needs a step of this part of the reference contrast
# contrast-to-noise (smoothed image: contrast over the speckle's spread along the normals) at
# which an edge is placed within EDGE_PRECISION_PX: the phantom's -14 dB targets measure
# 11.5-13, its -8 dB ones 9, the pymust samples' (grainier speckle) 8.5-9
CNR_REF = 10.0


@lru_cache(maxsize=4)
def _profile_offsets() -> tuple[int, np.ndarray]:
    """Offsets along the normal (px), inside then outside, shaped (K, 1, 1) (float32)."""
    inner = np.array([-7.0, -5.0, -3.0])
    outer = np.array([3.0, 5.0, 7.0])
    return inner.size, np.r_[inner, outer].astype(np.float32)[:, None, None]


def edge_support(
    smoothed: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    level: np.ndarray,
    contrast: float,
) -> np.ndarray:
    """Per point: True where the profile along the outward normal crosses ``level`` (per
    point) near the contour, by a step of at least MIN_STEP_FRACTION of ``contrast``.
    ``points`` in the window coordinates of ``smoothed`` (the filtered window, float32)."""
    n_in, offsets = _profile_offsets()
    pts = offsets * normals.astype(np.float32)
    pts += points.astype(np.float32)
    vals = cv2.remap(smoothed, pts, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    inside = np.add.reduce(vals[:n_in], axis=0) * (1.0 / n_in)
    outside = np.add.reduce(vals[n_in:], axis=0) * (1.0 / (vals.shape[0] - n_in))
    step = MIN_STEP_FRACTION * max(contrast, 1.0)
    return (inside < level) & (outside > level) & (outside - inside > step)


@dataclass(frozen=True, slots=True)
class Evidence:
    """What the tracker knows about one converged (or stopped) contour in one frame."""

    support: float  # fraction of normals crossing the level near the contour
    creep_px: float  # last windowed mean displacement of the evolution
    tolerance_px: float
    miss_px: float  # predicted centroid vs result
    size_px: float  # sqrt(area) of the result
    area_rate: float  # |log(area / predicted area)|
    contrast_ratio: float  # region contrast now / at acquisition
    # area now / area when a dark neighbour began to touch (points with no contrast across
    # them appeared); 1.0 while nothing touches
    touch_growth: float = 1.0
    cnr: float = CNR_REF  # contrast over the speckle's spread (smoothed image)
    size_ref_px: float = math.inf  # sqrt(area) of the last valid frame (inf: none yet)


def _ramp(x: float, zero: float, one: float) -> float:
    """0 at ``zero``, 1 at ``one``, linear between, clipped (either order)."""
    t = (x - zero) / (one - zero)
    return min(max(t, 0.0), 1.0)


def quality(e: Evidence) -> float:
    """The product of the evidence's factors, in 0..1."""
    f_support = _ramp(e.support, SUPPORT_NONE, SUPPORT_FULL)
    creep = e.creep_px if math.isfinite(e.creep_px) else 10.0 * e.tolerance_px
    f_creep = _ramp(creep, 5.0 * e.tolerance_px, e.tolerance_px)
    # a miss beyond a few px and a third of the size is a jump no motion model expects
    f_miss = 1.0 - 0.5 * _ramp(e.miss_px, 3.0 + 0.1 * e.size_px, 3.0 + 0.4 * e.size_px)
    f_area = _ramp(e.area_rate, 0.25, 0.08)
    f_contrast = _ramp(e.contrast_ratio, 0.35, 0.6)
    # relative area precision of the edge placement on a disc of the same area
    radius_px = min(e.size_px, e.size_ref_px) / math.sqrt(math.pi)
    precision_px = EDGE_PRECISION_PX * max(1.0, CNR_REF / max(e.cnr, 1e-9))
    f_size = _ramp(2.0 * precision_px / max(radius_px, 1e-9), 0.17, 0.12)
    # area rising while part of the contour has no edge across it: spilling into the neighbour
    f_touch = _ramp(e.touch_growth, 1.07, 1.03)
    return f_support * f_creep * f_miss * f_area * f_contrast * f_size * f_touch
