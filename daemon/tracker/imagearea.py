"""The scanner's image area in a grabbed frame: the B-mode rectangle or sector, without the
depth scale, the annotations and the black gaps around it.

A real scanner draws its depth ruler, focus marker, orientation mark and text right against
the image; a blurred threshold joins them to it, and the convex hull of that takes in the
black gap between the image and the ruler (which then becomes the darkest class of any
threshold). So: a median filter (its 5x5 window removes the 1-2 px strokes of text, ticks and
ruler lines, and the odd black speckle pixel), a threshold just above black, an opening that
cuts what thin bridges remain, the largest connected region, its holes filled (a dark cyst
is part of the image), a closing that seals notches (a closing stays inside the convex hull,
so the sector keeps its shape and no black gap wider than the disk comes in), and a margin.
White pixels and their anti-aliased fringe are taken out first: overlays are drawn white,
and log-compressed speckle all but never saturates (a white speckle pixel inside the image
leaves a hole, which is filled).
"""

from __future__ import annotations

import cv2
import numpy as np

from daemon.tracker.potentials import disk

BLACK_LEVEL = 6  # gray levels at or below this are the black surround
OPEN_RADIUS_PX = 3  # cuts bridges up to about 6 px wide to overlays
CLOSE_RADIUS_PX = 6  # seals notches and dark speckle at the border up to about 12 px
WHITE_LEVEL = 230  # overlays are drawn white; log-compressed speckle all but never gets here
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
    ``margin_px``. A frame without a plausible image (blank, or no bright region of at least
    5 % of the frame) gives the whole frame, as before."""
    nonblack = (cv2.medianBlur(frame, 5) > threshold).astype(np.uint8)
    white = cv2.dilate((frame >= WHITE_LEVEL).astype(np.uint8), disk(2))  # + anti-aliasing
    nonblack &= 1 - white
    nonblack = cv2.morphologyEx(nonblack, cv2.MORPH_OPEN, disk(OPEN_RADIUS_PX))
    region, area = largest_component(nonblack)
    if area < MIN_AREA_FRACTION * frame.size:
        return np.ones(frame.shape, np.uint8)
    region = fill_holes(region)
    region = cv2.morphologyEx(
        region, cv2.MORPH_CLOSE, disk(CLOSE_RADIUS_PX), borderType=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    region = fill_holes(region)
    if margin_px > 0:
        region = cv2.erode(region, disk(margin_px), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return region
