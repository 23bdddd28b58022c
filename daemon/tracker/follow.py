"""Where a region found on an earlier frame is now: a template match.

An acquisition runs off the loop (``daemon.acquirer``) on the frame it was asked on, and its
result comes back frames later: 5-15 on a loaded machine. A target moving 3 px a frame is
then 15-45 px from the contour found, and the first refinement, started there, takes the part
it overlaps and grows into the rest from one side, which the tracker reads as a spill into a
neighbour: lost, re-acquired late again, lost again for as long as the target moves. Matched
against the frame it is adopted on, the region and a margin of the speckle around it (the
dark region dominates the normalised correlation) give the displacement to start from.
"""

from __future__ import annotations

import cv2
import numpy as np

MARGIN_PX = 6  # speckle around the region kept in the template (its edge is the signal)
MIN_SCORE = 0.4  # normalised correlation below which no displacement is trusted
REFINE_PX = 2  # full-resolution search around the half-resolution peak, each way


def _box(points: np.ndarray, pad: float, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    h, w = shape
    x0, y0 = np.floor(points.min(axis=0) - pad).astype(int)
    x1, y1 = np.ceil(points.max(axis=0) + pad).astype(int) + 1
    return max(int(x0), 0), max(int(y0), 0), min(int(x1), w), min(int(y1), h)


def _peak(image: np.ndarray, template: np.ndarray) -> tuple[int, int, float]:
    score = cv2.matchTemplate(image, template, cv2.TM_CCOEFF_NORMED)
    _, best, _, (x, y) = cv2.minMaxLoc(score)
    return int(x), int(y), float(best)


def displacement_px(
    before: np.ndarray, after: np.ndarray, points: np.ndarray, search_px: float
) -> tuple[float, float] | None:
    """How far (dx, dy px) the region outlined by ``points`` (frame coordinates) on
    ``before`` moved by ``after`` (same shape), within ``search_px`` each way: the peak of
    the normalised correlation of the region and MARGIN_PX around it, at half resolution,
    then refined at full resolution. None when nothing there correlates (MIN_SCORE): the
    region left the search, or the frames do not belong together."""
    shape = before.shape[:2]
    tx0, ty0, tx1, ty1 = _box(points, MARGIN_PX, shape)
    sx0, sy0, sx1, sy1 = _box(points, MARGIN_PX + search_px, shape)
    tw, th = tx1 - tx0, ty1 - ty0
    if tw < 8 or th < 8 or sx1 - sx0 <= tw or sy1 - sy0 <= th:
        return None
    template = before[ty0:ty1, tx0:tx1]
    region = after[sy0:sy1, sx0:sx1]
    # half resolution: a quarter of the pixels at a quarter of the positions
    hx, hy, score = _peak(cv2.pyrDown(region), cv2.pyrDown(template))
    if score < MIN_SCORE:
        return None
    # full resolution around it (x, y: the template's corner in the search window)
    cx, cy = 2 * hx, 2 * hy
    rx0, ry0 = max(cx - REFINE_PX, 0), max(cy - REFINE_PX, 0)
    rx1 = min(cx + REFINE_PX + tw, region.shape[1])
    ry1 = min(cy + REFINE_PX + th, region.shape[0])
    if rx1 - rx0 < tw or ry1 - ry0 < th:
        return None
    fx, fy, score = _peak(region[ry0:ry1, rx0:rx1], template)
    if score < MIN_SCORE:
        return None
    return float(sx0 + rx0 + fx - tx0), float(sy0 + ry0 + fy - ty0)
