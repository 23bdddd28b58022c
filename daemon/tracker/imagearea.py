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
