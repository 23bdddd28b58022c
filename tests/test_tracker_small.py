"""Small targets: the quality's size factor and the speckle grain it is scaled by.

A small target's area is set by a few speckle grains along its edge and inside it: over 52
pymust realisations of targets of radius 8-15 px (0.1 mm/px) the area is off by -12 .. +32 %
with evidence (contrast-to-noise, edge support, edge noise and blur, jitter) no different
from the realisations within 3 %, so the size needed is a number of grains, not of pixels.
``tests/data/pymust_small`` holds the first frames of one such realisation (radius 10 px, area
+28 % off in every frame, see its README): it must never be valid, at its own pixel spacing
nor at half of it (the frames upsampled 2x, radius 20 px and twice the grain), where a
radius prior in pixels would trust it.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator
from dataclasses import replace
from functools import cache
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/ is not installed

from bench.hard_cases import CaseRun, Truth, track, truth_video_frames  # noqa: E402
from daemon.tracker.quality import (  # noqa: E402
    CNR_REF,
    GRAIN_REF_PX,
    Evidence,
    quality,
    speckle_grain_px,
)

DATA = Path(__file__).resolve().parent / "data" / "pymust_small"
CASE = "16_radius_1.0_r1.0"


def speckle(shape: tuple[int, int], sigma_x_px: float, sigma_y_px: float, seed: int,
            dark: tuple[float, float, float] | None = None) -> np.ndarray:
    """Fully developed speckle (complex Gaussian scatterers through a Gaussian PSF), log
    compressed to 8 bit; ``dark`` = (cx, cy, r): a disc of scatterers at 0.05 inside."""
    rng = np.random.default_rng(seed)
    scat = rng.standard_normal((*shape, 2)).astype(np.float32)
    if dark is not None:
        yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
        inside = np.hypot(xx - dark[0], yy - dark[1]) <= dark[2]
        scat[inside] *= 0.05
    field = cv2.GaussianBlur(scat, (0, 0), sigmaX=sigma_x_px, sigmaY=sigma_y_px)
    env = cv2.magnitude(field[..., 0], field[..., 1])
    img = 20.0 * np.log10(np.maximum(env, 1e-6) / np.median(env)) * (255.0 / 45.0) + 112.0
    return np.clip(img, 0, 255).astype(np.uint8)


def circle(cx: float, cy: float, r: float, n: int = 256) -> np.ndarray:
    u = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.stack([cx + r * np.cos(u), cy + r * np.sin(u)], 1)


def test_grain_doubles_with_the_psf_and_ignores_the_target_inside() -> None:
    """The grain is the speckle's, outside the contour: twice the PSF, twice the grain; a
    dark target inside the contour does not change it."""
    pts = circle(60.0, 60.0, 12.0)
    g1 = [speckle((120, 120), 2.0, 0.9, s) for s in range(4)]
    g2 = [speckle((120, 120), 4.0, 1.8, s) for s in range(4)]
    one = np.mean([speckle_grain_px(g, pts) for g in g1])
    two = np.mean([speckle_grain_px(g, pts) for g in g2])
    assert 1.8 < two / one < 2.2, (one, two)
    with_target = np.mean([speckle_grain_px(speckle((120, 120), 2.0, 0.9, s, (60, 60, 12)), pts)
                           for s in range(4)])
    assert with_target == pytest.approx(one, rel=0.05)


def test_grain_is_not_measured_where_it_cannot_matter() -> None:
    img = speckle((200, 200), 2.0, 0.9, 0)
    assert math.isnan(speckle_grain_px(img, circle(100.0, 100.0, 70.0)))
    assert math.isfinite(speckle_grain_px(img, circle(100.0, 100.0, 20.0)))


def test_quality_needs_as_many_grains_across_not_pixels() -> None:
    """Twice the grain needs twice the radius; a grain below the reference is no more trust
    than a pixel; an unknown grain is the reference."""
    r15 = Evidence(1.0, 0.05, 0.1, 0.5, 15.0 * math.sqrt(math.pi), 0.01, 1.0, cnr=CNR_REF)
    at_ref = quality(replace(r15, grain_px=GRAIN_REF_PX))
    assert at_ref >= 0.7
    assert quality(replace(r15, grain_px=math.nan)) == at_ref
    assert quality(replace(r15, grain_px=0.5 * GRAIN_REF_PX)) == at_ref
    assert quality(replace(r15, grain_px=2.0 * GRAIN_REF_PX)) < 0.5
    r30 = replace(r15, size_px=2.0 * r15.size_px, grain_px=2.0 * GRAIN_REF_PX)
    assert quality(r30) == pytest.approx(at_ref)


def upsampled(seq: Iterator[tuple[np.ndarray, Truth]]) -> Iterator[tuple[np.ndarray, Truth]]:
    """Each frame's 320 x 240 px about the target, upsampled 2x (bilinear) to 640 x 480: a
    pixel spacing of half (0.05 mm); the truth mapped the same way (pixel centres)."""
    for img, (cx, cy, area) in seq:
        x0 = min(max(round(cx) - 160, 112), 496 - 320)
        y0 = min(max(round(cy) - 120, 48), 448 - 240)
        big = cv2.resize(img[y0:y0 + 240, x0:x0 + 320], None, fx=2, fy=2,
                         interpolation=cv2.INTER_LINEAR)
        yield big, (2.0 * (cx - x0) + 0.5, 2.0 * (cy - y0) + 0.5, 4.0 * area)


@cache
def run(scale: int) -> CaseRun:
    seq = truth_video_frames(DATA, CASE)
    return track(f"{CASE} x{scale}", upsampled(seq) if scale == 2 else seq)


@pytest.mark.parametrize("scale", [1, 2])
def test_a_small_target_off_by_a_quarter_is_never_valid(scale: int) -> None:
    r = run(scale)
    assert r.acquired, r.reason
    assert r.lost_frames == 0
    assert np.nanmin(r.area_rel[1:]) > 0.2  # that far off after the first frame
    assert r.wrong_valid == 0 and r.valid_fraction == 0.0, (
        f"valid {r.valid_fraction:.0%}, area {np.nanmax(r.area_rel):.0%} off")
    # and each frame says why: the size, not the edge support (full here)
    assert all(": too small for the speckle" in why and "(size " in why
               for why in r.reasons), r.reasons
