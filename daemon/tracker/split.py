"""Parting a dark region from what it was merged with: a touching or overlapping dark
neighbour joined across a waist (the erosion split), one merged on one side of a seed put at
the target's centre (at a deeper erosion, or across the chord between the two corners where
its outline crosses the target's), and a dark spot joined by a thin neck of speckle (the
opening at the target's scale). Each takes a region (uint8 0/1) and a seed inside it and
gives the seed's part; ``acquire.acquire_from_seed`` says in which order (its docstring,
step 4)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from daemon.tracker.potentials import disk

# the erosions tried to part a merged neighbour from a bounded region (after the first at
# ``split_fraction``), as fractions of the inscribed radius, shallowest first
SPLIT_FRACTION_MIN = 0.2
SPLIT_FRACTION_MAX = 0.9
SPLIT_MIN_PEAK = 0.3  # a core counts when its inscribed radius is this part of the target's
SPLIT_MIN_DEPTH_PX = 1.0  # ... and stands this far above the erosion's depth
# once a neighbour was parted off, a further one's core must stand above the erosion by this
# part of its own peak as well: a lobe of a three-lobed target stands 1.6 px (0.07) above the
# erosion that parts it from the body, a second neighbour across a wider waist 0.25 or more
LATER_MIN_RISE = 0.12
# an appendage joined to the target by a neck narrower than twice this part of its inscribed
# radius is speckle bridged to a dark spot (in a grey neighbour, say), not the target
NECK_FRACTION = 0.25
NECK_KEEP_PX = 2  # the region's pixels this near the opened part are kept (its corners)
# a region whose centroid is this part of its equivalent radius from the seed (taken for the
# target's centre) may hold a neighbour on one side (part_at_an_off_centre_seed)
SEED_OFFSET_MAX = 0.15
# a concave corner of the region counts for a cut (_cut_at_corners) when the convex hull
# stands this part of the equivalent radius off it (the boundary's speckle roughness: less),
# and CORNER_DEPTH_MIN_PX at least (a small target's ragged boundary has corners that deep
# in its own pixels). 0.08 missed the second corner of a grey 1.5 mm disc overlapping a
# 3.3 mm target by 1.2 mm (2.1 px, 0.062): merged, 4.2 px off and valid
CORNER_DEPTH_FRACTION = 0.06
CORNER_DEPTH_MIN_PX = 2.0
# a region whose centroid is this part of its equivalent radius from the seed may be cut at
# its corners (a small neighbour merged on one side draws the centroid less far than
# SEED_OFFSET_MAX; a target alone, seeded at its centre, measures under 0.05)
CUT_OFFSET_MIN = 0.05
# the piece a cut takes off must be a blob (a merged disc: its inscribed radius 0.7-0.9 of
# its equivalent one), not the flat cap a chord between two notches of a ragged target cuts
# off under a seed put off its centre (0.55-0.65)
CUT_PIECE_COMPACT = 0.7
# ... and leave a convex target (a round one measures 0.96-0.98 after the cut): a lobed
# target merged with a disc is not cut, as the disc cannot be told from one of its lobes
CUT_PART_SOLIDITY = 0.95
# a seed's part under half the region (a larger neighbour merged with the target) must be
# convex to this much: the cut between it and the neighbour's core bends (a 3.5 mm ellipse
# parted from a 4.4 mm disc: 0.94)
SMALLER_PART_SOLIDITY = 0.92
CUT_CORNERS_MAX = 6  # the deepest corners tried, pair by pair (15 cuts at most: a few ms)
CUT_WIDTH_PX = 3  # the cut's width: wide enough that 8-connected pixels do not cross it


def inscribed_radius(dist: np.ndarray, x: int, y: int) -> tuple[float, int, int]:
    """Climb the distance map from (x, y) to its local maximum: (radius, x, y)."""
    h, w = dist.shape
    for _ in range(8):
        r = max(int(dist[y, x]), 1)
        y0, y1, x0, x1 = max(y - r, 0), min(y + r + 1, h), max(x - r, 0), min(x + r + 1, w)
        patch = dist[y0:y1, x0:x1]
        k = int(np.argmax(patch))
        ny, nx = y0 + k // patch.shape[1], x0 + k % patch.shape[1]
        if dist[ny, nx] <= dist[y, x]:
            break
        x, y = nx, ny
    return float(dist[y, x]), x, y


def _cores(
    dist: np.ndarray, r_in: float, cx: int, cy: int, fraction: float, max_fraction: float,
    min_depth_px: float = SPLIT_MIN_DEPTH_PX, min_rise: float = 0.0,
) -> tuple[int, np.ndarray, int] | None:
    """The region's cores at the shallowest erosion, from ``fraction`` of the inscribed
    radius up to ``max_fraction``, that parts it in two or more: (count + 1, labels, the
    seed's label), or None. One target, lobed or not, keeps one core at every depth (its
    lobes are narrower than its body); a neighbour as large as the target merged with it
    across a wide waist (overlapping discs) only parts once the erosion is deeper than that
    waist's half width, which may be up to ~0.85 of the inscribed radius. ``min_rise``: a
    core counts only where it stands above the erosion by that part of its own peak too."""
    # every whole pixel of depth: a neighbour's core stands only a little above the erosion
    # that parts it from the target, over a pixel or two of depth
    for rho in range(max(int(fraction * r_in), 2), int(max_fraction * r_in) + 1):
        core = (dist > rho).astype(np.uint8)  # the erosion by a disk of radius rho
        n, labels = cv2.connectedComponents(core, connectivity=8)
        k = int(labels[cy, cx])
        if k == 0:
            return None
        if n > 2:
            # only cores of a blob comparable to the target's count (not a lobe's tip or a
            # speckle bump on the boundary): the others' pixels go to the nearest that counts
            # nor a core that barely clears the erosion (a bump on an elongated target's
            # ridge, whose height is the thresholded boundary's roughness)
            least = max(SPLIT_MIN_PEAK * r_in, rho + min_depth_px)
            for j in range(1, n):
                if j == k:
                    continue
                peak = float(dist[labels == j].max())
                if peak < least or peak - rho < min_rise * peak:
                    labels[labels == j] = 0
            kept = np.unique(labels)
            if kept.size > 2:
                return int(kept.max()) + 1, labels, k
    return None


def split_at_seed(
    region: np.ndarray, x: int, y: int, fraction: float, max_fraction: float | None = None,
    min_rise: float = 0.0,
) -> np.ndarray:
    """The seed's part of ``region`` (uint8 0/1) when a neighbour joins it by a waist: the
    region eroded by ``fraction`` of the inscribed radius at the seed or more (``_cores``)
    falls into cores, and each pixel goes to the nearest core, which parts the region across
    the waist; the part whose core is nearest the seed is kept (``min_rise``: ``_cores``)."""
    dist = cv2.distanceTransform(region, cv2.DIST_L2, 3)
    r_in, cx, cy = inscribed_radius(dist, x, y)
    found = _cores(dist, r_in, cx, cy, fraction,
                   fraction if max_fraction is None else max_fraction, min_rise=min_rise)
    if found is None:
        return region  # one core at every depth: nothing to part
    return _seed_part(region, x, y, *found)


def _seed_part(region: np.ndarray, x: int, y: int, n: int, labels: np.ndarray, k: int
               ) -> np.ndarray:
    """The part of ``region`` nearer the seed's core than any other (``_cores``' labels)."""
    # each pixel of the region goes to the nearest core: the cut runs across the waist
    nearest = np.full(region.shape, np.inf, np.float32)
    owner = np.zeros(region.shape, np.int32)
    for j in range(1, n):
        d = cv2.distanceTransform((labels != j).astype(np.uint8), cv2.DIST_L2, 3)
        closer = d < nearest
        nearest[closer] = d[closer]
        owner[closer] = j
    # the seed's own part: the climb to the largest inscribed circle may have ended in a
    # neighbour larger than the target (its core is the deepest of the union)
    mine = int(owner[y, x]) if region[y, x] else 0
    return ((owner == (mine or k)) & (region > 0)).astype(np.uint8)


def without_appendages(region: np.ndarray, x: int, y: int) -> np.ndarray:
    """``region`` (uint8 0/1) opened by a disk of NECK_FRACTION of its inscribed radius at
    the seed, the part that holds the seed's inscribed circle: a blob joined to the target
    by a thin neck (the level's bridge through the speckle to a dark spot in a grey
    neighbour) is cut off, which the erosion split cannot do (the blob is too small to
    count as a core); the target, whose boundary bends no tighter than that disk, keeps its
    shape."""
    dist = cv2.distanceTransform(region, cv2.DIST_L2, 3)
    r_in, cx, cy = inscribed_radius(dist, x, y)
    rho = NECK_FRACTION * r_in
    if rho <= 1.0:
        return region
    core = (dist > rho).astype(np.uint8)
    # the opening: every pixel within rho of the eroded region (the disks' union)
    reach = cv2.distanceTransform(1 - core, cv2.DIST_L2, 3)
    opened = ((reach <= rho) & (region > 0)).astype(np.uint8)
    n, labels = cv2.connectedComponents(opened, connectivity=8)
    k = int(labels[cy, cx])
    if k == 0:
        return region  # the seed's circle is the whole region's width: nothing to open
    # the seed's part, and the region's pixels within a pixel or two of it (the opening's
    # corners), not the neck: left there, a stub draws the contour out along it
    mine = (labels == k).astype(np.uint8)
    near = cv2.dilate(mine, disk(NECK_KEEP_PX))
    return (near & (labels == 0) & (region > 0)).astype(np.uint8) | mine


def _centroid_area(mask: np.ndarray) -> tuple[float, float, float]:
    m = cv2.moments(mask, True)
    area = float(m["m00"])
    if area <= 0.0:
        return math.nan, math.nan, 0.0
    return float(m["m10"]) / area, float(m["m01"]) / area, area


def part_at_an_off_centre_seed(region: np.ndarray, x: int, y: int) -> np.ndarray:
    """The seed's part of ``region`` when the seed, put at the target's centre, lies far
    from the region's (SEED_OFFSET_MAX of its equivalent radius): a neighbour merged on one
    side across a waist hardly narrower than itself (a 20 px disc overlapping a 40 px target
    by 8-12 px: its core clears the erosion by under a pixel, which a lobed target's ridge
    does too, so the erosion alone keeps them joined). Parted as ``split_at_seed`` does, at
    the shallowest depth whose seed's part keeps half the area or more (or less, when it is a
    target a larger neighbour merged with: ``_smaller_target``) and has its centroid at
    least twice as near the seed; where no depth does (the neighbour's core never clears
    the erosion), and from CUT_OFFSET_MIN of the radius on (a smaller disc, 15 px, draws the
    centroid less far), across the chord between two of the region's concave corners
    (``_cut_at_corners``), on the same terms; otherwise the region as it is."""
    cx, cy, area = _centroid_area(region)
    off = math.hypot(cx - x, cy - y)
    r_eq = math.sqrt(area / math.pi)
    if not off > CUT_OFFSET_MIN * r_eq:
        return region
    if not off > SEED_OFFSET_MAX * r_eq:
        return _cut_at_corners(region, x, y, area, off)
    dist = cv2.distanceTransform(region, cv2.DIST_L2, 3)
    r_in, rx, ry = inscribed_radius(dist, x, y)
    for rho in range(max(int(SPLIT_FRACTION_MIN * r_in), 2), int(SPLIT_FRACTION_MAX * r_in) + 1):
        f = (rho + 0.5) / r_in  # that one depth
        found = _cores(dist, r_in, rx, ry, f, f, min_depth_px=0.0)
        if found is None:
            continue
        part = _seed_part(region, x, y, *found)
        px, py, part_area = _centroid_area(part)
        if math.hypot(px - x, py - y) <= 0.5 * off and (
                part_area >= 0.5 * area or _smaller_target(region, part)):
            return part
    return _cut_at_corners(region, x, y, area, off)


def _smaller_target(region: np.ndarray, part: np.ndarray) -> bool:
    """Whether ``part``, the seed's part of ``region`` and under half of it, is a target that
    a larger neighbour merged with: convex (SMALLER_PART_SOLIDITY), the rest one blob
    (CUT_PIECE_COMPACT). A 3.5 mm ellipse overlapping a 4.4 mm disc by 0.8 mm kept less than
    a third of the region, was not parted and was tracked as the disc, 45 px off and valid."""
    return (_mask_solidity(part) >= SMALLER_PART_SOLIDITY
            and _compactness(region & (1 - part)) >= CUT_PIECE_COMPACT)


def _cut_at_corners(region: np.ndarray, x: int, y: int, area: float, off: float) -> np.ndarray:
    """The seed's part of ``region`` cut along the chord between two of its concave corners
    (the convex hull's defects at least CORNER_DEPTH_FRACTION of the equivalent radius and
    CORNER_DEPTH_MIN_PX deep):
    where a disc merges with the target, the two outlines cross at two such corners, and the
    chord between them is the target's own edge there, near enough. Of the cuts whose seed's
    part keeps half the area or more and has its centroid at least twice as near the seed
    (``off``: the region's centroid from the seed), whose piece cut off is a blob
    (CUT_PIECE_COMPACT) and whose part is convex (CUT_PART_SOLIDITY), the one that keeps the
    most; the region as it is when none does. The last two keep a seed put a little off the
    centre of a ragged or lobed target alone from cutting a cap or a lobe off it."""
    cnts, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cnts:
        return region
    c = max(cnts, key=cv2.contourArea)
    hull = cv2.convexHull(c, clockwise=False, returnPoints=False)
    if hull is None or len(hull) < 3 or len(c) < 8:
        return region
    try:
        defects = cv2.convexityDefects(c, np.sort(hull, axis=0))
    except cv2.error:  # a hull OpenCV takes as not monotonous (a self-touching outline)
        return region
    if defects is None:
        return region
    least = max(CORNER_DEPTH_FRACTION * math.sqrt(area / math.pi), CORNER_DEPTH_MIN_PX)
    deep = sorted(((d, f) for _, _, f, d in defects[:, 0] if d / 256.0 >= least), reverse=True)
    corners = [(int(c[f, 0, 0]), int(c[f, 0, 1])) for _, f in deep[:CUT_CORNERS_MAX]]
    best, best_area = region, 0.0
    for i in range(len(corners)):
        for j in range(i + 1, len(corners)):
            cut = region.copy()
            cv2.line(cut, corners[i], corners[j], 0, CUT_WIDTH_PX)
            if not cut[y, x]:
                continue
            _, labels = cv2.connectedComponents(cut, connectivity=8)
            part = (labels == labels[y, x]).astype(np.uint8)
            # the cut's own pixels next to the seed's part go with it
            part |= cv2.dilate(part, disk(CUT_WIDTH_PX // 2 + 1)) & region & (1 - cut)
            px, py, part_area = _centroid_area(part)
            if (best_area < part_area < area - 1 and part_area >= 0.5 * area
                    and math.hypot(px - x, py - y) <= 0.5 * off
                    and _compactness(region & (1 - part)) >= CUT_PIECE_COMPACT
                    and _mask_solidity(part) >= CUT_PART_SOLIDITY):
                best, best_area = part, part_area
    return best


def solidity(contour: np.ndarray) -> float:
    """The area inside ``contour`` (OpenCV points) over its convex hull's (0 for none)."""
    hull_area = float(cv2.contourArea(cv2.convexHull(contour)))
    return float(cv2.contourArea(contour)) / hull_area if hull_area > 0 else 0.0


def _mask_solidity(mask: np.ndarray) -> float:
    """The solidity of ``mask``'s largest outer boundary."""
    cnts, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return solidity(max(cnts, key=cv2.contourArea)) if cnts else 0.0


def _compactness(piece: np.ndarray) -> float:
    """The inscribed radius of ``piece``'s largest blob over its equivalent radius: 1 for a
    disc, about 0.5 for the flat cap a chord cuts off a disc."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(piece, connectivity=8)
    if n < 2:
        return 0.0
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    blob = (labels == k).astype(np.uint8)
    inscribed = float(cv2.distanceTransform(blob, cv2.DIST_L2, 3).max())
    return inscribed / math.sqrt(float(stats[k, cv2.CC_STAT_AREA]) / math.pi)
