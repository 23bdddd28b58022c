"""The blur's inset of a curved edge, measured and corrected for the published shape.

A dark region blurred by the scanner's PSF and the tracker's own filters (an effective
Gaussian of width sigma along the normal) crosses a level half-way between inside and
outside not at its geometric edge but about sigma^2 kappa / 2 inside it, where kappa is the
edge's curvature (convex parts move in, concave ones out). Summed along a closed contour
(the integral of kappa is 2 pi) the area falls short by about pi sigma^2, whatever the size:
2 % of a 40 px radius, 15 % of a 10 px one. The evolution is left to settle where the
intensity says; its contour is then moved out along each normal by sigma^2 kappa / 2, with
sigma measured on this frame's filtered image from the contour's mean edge profile (a
blurred step of height c has a greatest slope c / (sqrt(2 pi) sigma)), so no PSF is assumed.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np

PROFILE_HALF_PX = 8  # the profile is sampled from -8 to +8 px along each normal
SIGMA_RANGE_PX = (0.5, 6.0)  # a measured sigma outside this is clipped
MAX_SHIFT_PX = 2.0  # no point moves further than this


@lru_cache(maxsize=2)
def _offsets() -> np.ndarray:
    return np.arange(-PROFILE_HALF_PX, PROFILE_HALF_PX + 0.5, 1.0, dtype=np.float32)[:, None, None]


def edge_sigma_px(g: np.ndarray, points: np.ndarray, normals: np.ndarray) -> float:
    """The effective blur (px) across the contour ``points`` (window coordinates of the
    filtered image ``g``, outward unit ``normals``): from the mean profile's step height
    (medians of its 4 outer samples each side) and its greatest slope. NaN when the profile
    has no step."""
    # every other point: the mean profile of 128 normals is as good, at half the sampling
    pts = _offsets() * normals[::2].astype(np.float32) + points[::2].astype(np.float32)
    prof = cv2.remap(g, pts, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    mean = (np.add.reduce(prof, axis=1, dtype=np.float64) / prof.shape[1]).tolist()
    lo, hi = sorted(mean[:4]), sorted(mean[-4:])
    step = (hi[1] + hi[2] - lo[1] - lo[2]) / 2.0  # medians of four
    slope = max(b - a for a, b in zip(mean[:-2], mean[2:], strict=True)) / 2.0
    if step <= 0 or slope <= 0:
        return math.nan
    s = step / (math.sqrt(2 * math.pi) * slope)
    return min(max(s, SIGMA_RANGE_PX[0]), SIGMA_RANGE_PX[1])


def corrected_contour(
    points: np.ndarray,
    normals: np.ndarray,
    speed: np.ndarray,
    dy_du: np.ndarray,
    sigma_px: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The contour (N points evenly spaced in u over 0..2 pi, outward unit ``normals``,
    ``speed`` |dC/du|, ``dy_du``) moved out along each normal by sigma^2 kappa / 2 (at most
    MAX_SHIFT_PX), and its dy/du (for the moments). The curvature and the shift's own
    derivative come from central differences (the contour is smooth: h << N)."""
    n = points.shape[0]
    du = 2.0 * math.pi / n
    dd = (_next(points) - 2.0 * points + _prev(points)) * (1.0 / (du * du))
    # the outward normal is (dy/du, -dx/du) / speed, so dx/du = -n_y speed, dy/du = n_x speed
    kappa = (-normals[:, 1] * dd[:, 1] - normals[:, 0] * dd[:, 0]) / (speed * speed)
    shift = np.clip(0.5 * sigma_px * sigma_px * kappa, -MAX_SHIFT_PX, MAX_SHIFT_PX)
    move = normals * shift[:, None]
    my = move[:, 1]
    return points + move, dy_du + (_next(my) - _prev(my)) * (0.5 / du)


def _next(a: np.ndarray) -> np.ndarray:
    """a[i + 1] at i, cyclically (np.roll(a, -1, axis=0) at a fraction of its overhead)."""
    return np.concatenate((a[1:], a[:1]))


def _prev(a: np.ndarray) -> np.ndarray:
    """a[i - 1] at i, cyclically."""
    return np.concatenate((a[-1:], a[:-1]))
