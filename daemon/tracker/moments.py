"""Exact region moments and shape features from Fourier descriptors (thesis section 2.5).

Green's theorem turns each area moment into a contour integral,
m_pq = integral of x^(p+1) y^q / (p+1) dy, whose integrand is a trigonometric polynomial of
degree at most 4h for p + q <= 2. The trapezoid rule with M > 4h evenly spaced samples is exact
for such polynomials, so these moments are exact up to rounding (the thesis's recursive scheme
of Soldea et al. gives the same numbers).

Conventions: image axes x right, y down, origin at the centre of the top-left pixel. Angles
from the +x axis, positive counter-clockwise *as seen on screen*, in (-90, 90]. Central moments
are normalised by the area (px^2). Errata fixed: 3.66's denominator is mu20 - mu02, and the
orientation uses atan2 over the full range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from daemon.tracker.descriptors import harmonics_of, split


@dataclass(frozen=True, slots=True)
class ShapeFeatures:
    """Area, centroid, normalised central moments and the moment-equivalent ellipse."""

    area: float
    cx: float
    cy: float
    mu20: float
    mu02: float
    mu11: float
    theta_deg: float
    semi_major: float
    semi_minor: float
    eccentricity: float


@lru_cache(maxsize=32)
def _trig_tables(h: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """cos(l u), sin(l u) and their u-derivatives at M = 8h + 8 > 4h evenly spaced u."""
    m = 8 * h + 8
    u = 2 * np.pi * np.arange(m) / m
    ell = np.arange(1, h + 1)
    cos, sin = np.cos(np.outer(u, ell)), np.sin(np.outer(u, ell))
    return cos, sin, -sin * ell, cos * ell, m


def raw_moments(q: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """(m00, m10, m01, m20, m11, m02) of the region enclosed by the contour, exactly.

    The signs are those of a positively oriented contour; a negative one gives all moments
    negated, which ``features`` undoes.
    """
    h = harmonics_of(q)
    cos, sin, dcos, dsin, _ = _trig_tables(h)
    qx, qy = split(q)
    x = qx[0] + cos @ qx[1 : h + 1] + sin @ qx[h + 1 :]
    y = qy[0] + cos @ qy[1 : h + 1] + sin @ qy[h + 1 :]
    dy = dcos @ qy[1 : h + 1] + dsin @ qy[h + 1 :]
    return sampled_moments(x, y, dy)


def sampled_moments(
    x: np.ndarray, y: np.ndarray, dy_du: np.ndarray
) -> tuple[float, float, float, float, float, float]:
    """The raw moments from M evenly spaced samples of x, y and dy/du along the contour.

    Exact (trapezoid rule on a trigonometric polynomial) when M > 4h: the contour's own
    points and tangents, already computed, serve as well as the tables.
    """
    xw = x * dy_du
    xxw = x * xw
    c = 2 * np.pi / x.shape[0]
    m00 = c * float(np.add.reduce(xw))
    m10 = c * float(np.add.reduce(xxw)) / 2
    m01 = c * float(xw @ y)
    m20 = c * float(xxw @ x) / 3
    m11 = c * float(xxw @ y) / 2
    m02 = c * float((xw * y) @ y)
    return m00, m10, m01, m20, m11, m02


def features_from_moments(
    m00: float, m10: float, m01: float, m20: float, m11: float, m02: float
) -> ShapeFeatures:
    """Centroid, orientation and equivalent-ellipse axes (3.64-3.67) from raw moments."""
    if m00 < 0:
        m00, m10, m01, m20, m11, m02 = (-m00, -m10, -m01, -m20, -m11, -m02)
    if m00 <= 0:
        raise ValueError("degenerate contour: zero area")
    cx, cy = m10 / m00, m01 / m00
    return features_from_central(
        m00, cx, cy, m20 / m00 - cx * cx, m02 / m00 - cy * cy, m11 / m00 - cx * cy
    )


def features_from_central(
    area: float, cx: float, cy: float, mu20: float, mu02: float, mu11: float
) -> ShapeFeatures:
    """Orientation and equivalent-ellipse axes from area, centroid and the normalised central
    moments."""
    root = math.sqrt(max((mu20 - mu02) ** 2 + 4 * mu11 * mu11, 0.0))
    lam1 = (mu20 + mu02 + root) / 2
    lam2 = max((mu20 + mu02 - root) / 2, 0.0)
    a = 2 * math.sqrt(max(lam1, 0.0))
    b = 2 * math.sqrt(lam2)
    # image-axis angle of the major axis (y down), then flipped to CCW-on-screen
    phi_img = 0.5 * math.degrees(math.atan2(2 * mu11, mu20 - mu02))
    theta = wrap_axis_deg(-phi_img)
    if root <= 1e-12 * max(mu20 + mu02, 1e-300):
        theta = 0.0  # a circle: no axis
    ecc = math.sqrt(max(1.0 - (b * b) / (a * a), 0.0)) if a > 0 else 0.0
    return ShapeFeatures(area, cx, cy, mu20, mu02, mu11, theta, a, b, ecc)


def wrap_axis_deg(theta: float) -> float:
    """An axis direction in degrees mapped into (-90, 90]."""
    t = math.fmod(theta, 180.0)
    if t <= -90.0 + 1e-9:  # (-90, 90]: -90 and rounding just above it is +90
        t += 180.0
    elif t > 90.0:
        t -= 180.0
    return t


def features(q: np.ndarray) -> ShapeFeatures:
    """Exact shape features of the contour q, in pixels."""
    return features_from_moments(*raw_moments(q))


def to_mm(
    f: ShapeFeatures, sx_mm_per_px: float, sy_mm_per_px: float, origin_px: tuple[float, float]
) -> ShapeFeatures:
    """Pixel features mapped to millimetres, with anisotropic pixels handled exactly.

    The map x_mm = sx (x - x0), y_mm = sy (y - y0) is linear, so the moments of the mapped
    region follow from those in pixels: area * sx sy, centroid mapped, mu20 * sx^2,
    mu02 * sy^2, mu11 * sx sy; orientation and axes are then taken from those (physical, not
    the pixel ones scaled). ``origin_px`` is where (0, 0) mm lies in the image, e.g. the image
    area's top-left corner.
    """
    x0, y0 = origin_px
    sx, sy = sx_mm_per_px, sy_mm_per_px
    return features_from_central(
        f.area * sx * sy,
        sx * (f.cx - x0),
        sy * (f.cy - y0),
        f.mu20 * sx * sx,
        f.mu02 * sy * sy,
        f.mu11 * sx * sy,
    )
