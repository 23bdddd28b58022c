"""The blur's inset of a curved edge: measured sigma and the corrected contour, on a dark disc
blurred by a known Gaussian (the level-crossing contour found in the image, not assumed)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from daemon.tracker.edgebias import corrected_contour, edge_sigma_px


def blurred_disc(radius_px: float, sigma_px: float, size: int = 160) -> np.ndarray:
    """A dark disc (50) on a bright field (200), supersampled, blurred by sigma (float32)."""
    s = 8
    big = np.full((size * s, size * s), 200, np.uint8)
    c = (size / 2) * s - 0.5
    cv2.circle(big, (round(c), round(c)), round(radius_px * s), 50, -1)
    img = cv2.resize(big.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
    return cv2.GaussianBlur(img, (0, 0), sigma_px)


def level_radius(img: np.ndarray, level: float) -> float:
    """Where the radial profile from the disc's centre crosses ``level`` (px)."""
    c = img.shape[0] / 2 - 0.5
    r = np.arange(0.0, 40.0, 0.01, dtype=np.float32)
    prof = cv2.remap(img, (c + r)[None, :], np.full((1, r.size), c, np.float32), cv2.INTER_LINEAR)
    return float(r[np.argmax(prof[0] >= level)])


@pytest.mark.parametrize("radius_px", [10.0, 20.0])
def test_sigma_measured_and_inset_corrected(radius_px: float) -> None:
    sigma = 3.0
    img = blurred_disc(radius_px, sigma)
    r_level = level_radius(img, 125.0)  # half-way between inside and outside
    assert r_level < radius_px - 0.1  # the inset the correction is for
    c = img.shape[0] / 2 - 0.5
    u = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    pts = np.stack([c + r_level * np.cos(u), c + r_level * np.sin(u)], 1)
    normals = np.stack([np.cos(u), np.sin(u)], 1)
    measured = edge_sigma_px(img, pts, normals)
    assert measured == pytest.approx(sigma, rel=0.2)
    speed = np.full(256, r_level)
    out, dy_du = corrected_contour(pts, normals, speed, r_level * np.cos(u), measured)
    r_out = float(np.hypot(out[:, 0] - c, out[:, 1] - c).mean())
    assert abs(r_out - radius_px) < 0.5 * abs(r_level - radius_px)
    # dy/du is the corrected contour's own: the area from it matches pi r^2
    area = 2 * np.pi / 256 * float(np.sum(out[:, 0] * dy_du))
    assert area == pytest.approx(math.pi * r_out**2, rel=1e-3)


def test_straight_profile_without_step_gives_nan() -> None:
    img = np.full((64, 64), 100, np.float32)
    pts = np.stack([np.full(32, 32.0), np.linspace(10, 50, 32)], 1)
    normals = np.tile([1.0, 0.0], (32, 1))
    assert math.isnan(edge_sigma_px(img, pts, normals))
