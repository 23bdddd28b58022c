"""The scanner's image area in a grabbed frame: the B-mode rectangle or sector, without the
depth scale, the annotations and the black gaps around it.

A real scanner draws its depth ruler, focus marker, orientation mark and text right against
the image; a blurred threshold joins them to it, and the convex hull of that takes in the
black gap between the image and the ruler (which then becomes the darkest class of any
threshold). So, at half resolution: bright (overlay-white) pixels and their anti-aliased
fringe taken out (log-compressed speckle seldom gets that bright; a white speckle pixel
inside the image leaves a hole, which is filled), a 3x3 median (6x6 at full resolution:
removes the 1-2 px strokes of text, ticks and ruler lines, and the odd black speckle pixel),
a threshold just above black, an opening that cuts what thin bridges remain, the largest
connected region, its holes filled (a dark cyst is part of the image), a closing that seals
notches (a closing stays inside the convex hull, so the sector keeps its shape and no black
gap wider than the disk comes in); then, at full resolution, the margin."""

from __future__ import annotations

import cv2
import numpy as np

from daemon.tracker.potentials import disk

BLACK_LEVEL = 6  # gray levels at or below this are the black surround
OPEN_RADIUS_PX = 3  # (full-resolution px) cuts bridges up to about 6 px wide to overlays
CLOSE_RADIUS_PX = 6  # (full-resolution px) seals notches at the border up to about 12 px
WHITE_LEVEL = 200  # overlays are drawn white; log-compressed speckle seldom gets this bright
MIN_AREA_FRACTION = 0.05  # of the frame: a smaller bright region is no image


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """The uint8 0/1 mask with every hole (background not reachable from the frame's border)
    filled."""
    h, w = mask.shape
    padded = np.zeros((h + 2, w + 2), np.uint8)
    padded[1:-1, 1:-1] = mask
    flood = padded.copy()
    ff = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(flood, ff, (0, 0), 1)
    holes = flood == 0
    padded[holes] = 1
    return padded[1:-1, 1:-1]


def largest_component(mask: np.ndarray, connectivity: int = 4) -> tuple[np.ndarray, int]:
    """The largest connected region of a uint8 0/1 mask (uint8 0/1) and its area in px."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=connectivity)
    if n <= 1:
        return np.zeros_like(mask), 0
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return (labels == k).astype(np.uint8), int(stats[k, cv2.CC_STAT_AREA])


def image_area(frame: np.ndarray, margin_px: int = 4, threshold: int = BLACK_LEVEL) -> np.ndarray:
    """The scanner's image area as a uint8 0/1 mask (see the module docstring), eroded by
    ``margin_px``. Found at half resolution (every other row and column; a pixel of the
    outline is within the margin), the margin taken at full resolution. A frame without a
    plausible image (blank, or no bright region of at least 5 % of the frame) gives the whole
    frame, as before."""
    h, w = frame.shape
    small = np.ascontiguousarray(frame[::2, ::2])
    nonblack = (cv2.medianBlur(small, 3) > threshold).astype(np.uint8)
    white = cv2.dilate((small >= WHITE_LEVEL).astype(np.uint8), disk(1))  # + anti-aliasing
    nonblack &= 1 - white
    nonblack = cv2.morphologyEx(nonblack, cv2.MORPH_OPEN, disk(max(OPEN_RADIUS_PX // 2, 1)))
    region, area = largest_component(nonblack)
    if area < MIN_AREA_FRACTION * small.size:
        return np.ones(frame.shape, np.uint8)
    region = fill_holes(region)
    region = cv2.morphologyEx(
        region, cv2.MORPH_CLOSE, disk(CLOSE_RADIUS_PX // 2), borderType=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    region = fill_holes(region)
    region = cv2.resize(region, (w, h), interpolation=cv2.INTER_NEAREST)
    if margin_px > 0:
        region = cv2.erode(region, disk(margin_px), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return region


def area_origin(frame: np.ndarray, roi: np.ndarray, margin_px: int) -> tuple[float, float]:
    """The top-left corner (px, x right, y down, pixel centres at integers) of the image area
    that ``roi`` (found by ``image_area`` with ``margin_px``, or a configured polygon with
    0) was taken from: where millimetres start, so ``cx_mm`` is lateral from the image's left
    edge and ``cy_mm`` the depth from its top. The erosion's margin is undone, the half
    resolution's rounding refined on the frame itself (the first column and row, near the
    area's own, mostly above half the area's mean level: the grabber's blur spreads the
    edge into the black by a pixel), and the half pixel from the first pixel's centre
    to its edge taken off. (0, 0) for an empty area."""
    bx, by, bw, bh = cv2.boundingRect(roi)  # of the nonzero pixels: fast, on the loop
    if bw == 0 or bh == 0:
        return 0.0, 0.0
    x_lo, x_hi = bx - margin_px, bx + bw - 1 + margin_px
    y_lo, y_hi = by - margin_px, by + bh - 1 + margin_px
    if margin_px > 0:  # found in the frame: refine the edges the half resolution rounded
        h, w = frame.shape
        level = max(cv2.mean(frame, roi)[0] / 2.0, BLACK_LEVEL)
        rows = frame[max(y_lo, 0) : y_hi + 1]
        cols = frame[:, max(x_lo, 0) : x_hi + 1]
        x_lo = _first_lit(rows, x_lo, w, 0, level)
        y_lo = _first_lit(cols, y_lo, h, 1, level)
    return x_lo - 0.5, y_lo - 0.5


def _first_lit(
    band: np.ndarray, start: int, size: int, axis: int, level: float, reach: int = 2
) -> int:
    """The first index within ``reach`` of ``start`` (columns of a band of rows with axis 0,
    rows of a band of columns with axis 1) whose pixels are mostly above ``level``."""
    lo, hi = max(start - reach, 0), min(start + reach, size - 1)
    for i in range(lo, hi + 1):
        line = band[:, i] if axis == 0 else band[i, :]
        if line.size and np.count_nonzero(line > level) * 2 > line.size:
            return i
    return max(start, 0)
