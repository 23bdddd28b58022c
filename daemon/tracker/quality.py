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
- the area's change since a dark neighbour began to touch the target (part of the contour
  without an edge across it): a contour creeping into the neighbour grows, one receding
  from a darker neighbour shrinks, the target alone seldom does either at that moment;
- the pull toward the unsupported arc: a contour whose lower part slid into a touching
  neighbour as dark as the target (no level crossing there, so no anchored points either)
  moves its centroid toward the arc without an edge across it, beyond the prediction, while
  the far side holds on the target's edge; kept from that frame until the centroid is back
  as near the far side as in the last valid frame (``PullLatch``), as the prediction
  follows the contour after the first frame. On the first frame after acquisition the
  reference is the region as found, grown evenly to the refined contour (the tracker loses
  a target still pulled after PULL_LATCH_FRAMES frames, and acquires it again);
- the drift since a neighbour began to touch (``touch_drift_px``): a contour creeping into
  it a little every frame, which the prediction follows and the pull never shows, moves its
  centroid away from the far side of the arc without an edge; judged like the pull;
- the longest arc without an edge across it (``hidden_arc``): a neighbour hiding a fifth of
  the target's contour in one arc leaves its edge there to a guess, however steady; and the
  same at one level for the whole contour (``hidden_one``): a contour part settled inside
  the target (a turn the prediction missed) crosses its own per-point levels, taken with
  the blurred rim for the outside, but not that one;
- no edge at either end of an axis (``opposed_gap``): a target pressed between two dark
  neighbours, or along a neighbour's length, has nothing to hold its contour from sliding
  along that axis, and the prediction follows the slide;
- the outline's roughness (``roughness``): its radial modes 4 and up once its own ellipse is
  made a circle. Cysts, vessels and lobed targets are smooth at that scale (an ellipse of any
  elongation measures 0, sample01's three lobes 0.04), while a contour that took in a
  touching dark disc has a bump with two sharp concave corners, and one that leaked into
  dark speckle around a faint target follows the speckle's spots: both measure 0.06-0.08;
- the target's size: the filter chain places an edge within about a pixel, so below a radius
  of about 12 px the area cannot be trusted within 15 % (2 dr / r), whatever else says; in
  fainter or grainier speckle (contrast-to-noise below CNR_REF, measured on the smoothed
  image) the edge is placed that much less well (the precision of a level crossing is the
  blur over the contrast-to-noise ratio), and the size needed grows with it. The size is the
  smaller of this frame's and the last valid frame's: a contour does not earn trust by
  growing. That pixel is the precision at the speckle grain of the 0.1 mm/px images it was
  measured on; the speckle's error is set by its grain, not by the pixel (a target needs as
  many grains across at any pixel spacing), so the precision is at least the grain measured
  on this frame (``speckle_grain_px``) over GRAIN_REF_PX. Measured on the frame, nothing
  else tells a small target's good frames from its bad ones: over 52 speckle realisations
  of pymust targets of radius 8-15 px (frozen speckle, one draw each) the area is off by
  -12 .. +32 % (the median of each; radius 10 px: 24 realisations, mean +5 %, sd 12 %) at
  the same contrast-to-noise, edge noise over slope, edge blur, edge support,
  frame-to-frame jitter and contour irregularity as the realisations within 3 %.

Each gives a factor in 0..1 and the quality is their product: any one piece of evidence
against the contour is enough to lower it (fail safe).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from daemon.tracker.descriptors import basis, harmonics_of

# the area's |log| change beyond the predicted one at which the area factor is 1 ... and 0
AREA_RATE_FULL = 0.08
AREA_RATE_NONE = 0.25
SUPPORT_FULL = 0.85  # edge support at which the support factor reaches 1
SUPPORT_NONE = 0.45  # ... and 0
EDGE_PRECISION_PX = 1.0  # how well the filtered image places an edge (bias included)
MIN_STEP_FRACTION = 0.3  # a crossing needs a step of this part of the reference contrast
# contrast-to-noise (smoothed image: contrast over the speckle's spread along the normals) at
# which an edge is placed within EDGE_PRECISION_PX: the phantom's -14 dB targets measure
# 11.5-13, its -8 dB ones 9, the pymust samples' (grainier speckle) 8.5-9
CNR_REF = 10.0
# speckle grain (speckle_grain_px) at which an edge is placed within EDGE_PRECISION_PX: the top
# of the images that precision was measured on (per frame, the phantom's 1.26-1.59 px,
# pymust's 1.34-1.60 px at 0.1 mm/px), so they are judged as before but where the window
# takes in the image's border (up to 2.15 px); pymust frames at 0.05 mm/px (upsampled 2x)
# measure 2.8-3.2 px
GRAIN_REF_PX = 1.6
GRAIN_MARGIN_PX = 4.0  # the grain is measured this far and more outside the contour
GRAIN_MAX_RADIUS_PX = 60.0  # beyond this radius the grain cannot make the size factor bite
PULL_FULL_PX = 1.0  # centroid pull toward the unsupported arc at which the pull factor is 1
PULL_NONE_PX = 2.0  # ... and 0
PULL_DECAY_PX = 0.5  # how fast a pull seen fades (px a frame) while the contour is latched
OPPOSED_FULL = 0.25  # opposed_gap at which its factor is 1 (valid frames: 99 % below 0.23)
OPPOSED_NONE = 0.35  # ... and 0
OPPOSED_COS = math.cos(math.radians(45.0))  # a point faces an axis' end within this angle
OPPOSED_AXES = tuple(np.array([math.cos(a), math.sin(a)]) for a in np.radians([0, 45, 90, 135]))
# the axes' two ends as columns, each way: a normal faces an end when its product passes cos
_OPPOSED_ENDS = np.concatenate([np.array(OPPOSED_AXES).T, -np.array(OPPOSED_AXES).T], axis=1)
HIDDEN_FULL = 0.17  # the longest arc without an edge, of the contour, at which its factor is 1
HIDDEN_NONE = 0.21  # ... and 0 (valid frames on the benches: 95 % at or below 0.14)
GAP_ARC_FULL = 0.1  # part of the contour without an edge that counts as a whole arc
# the longest arc without an edge at one level for the whole contour (the median of the
# per-point ones), of the contour, at which its factor is 1 ... and 0: valid frames within
# bounds on the benches reach 0.215, contours settled inside a target that turned back 0.29
HIDDEN_ONE_FULL = 0.23
HIDDEN_ONE_NONE = 0.28
# roughness at which its factor is 1 ... and 0: valid frames within bounds on the benches
# (phantom, samples, neighbours, held-out sets; 6700) are 99 % at or below 0.049, lobed
# targets reach 0.051, and only faint or small targets more than 0.057 (up to 0.081, that
# one 12.7 % large); contours merged with a disc or leaked into speckle 0.056-0.071
ROUGH_FULL = 0.055
ROUGH_NONE = 0.07
ROUGH_POINTS = 128  # points of the outline whose harmonics the roughness takes
ROUGH_HARMONICS = 6  # ... up to this one (the default tracking harmonics: the same at more)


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
    return crossings(*edge_profiles(smoothed, points, normals), level, contrast)


def edge_profiles(
    smoothed: np.ndarray, points: np.ndarray, normals: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per point, the mean of the profile along the outward normal 3-7 px inside and 3-7 px
    outside the contour (``points`` in the window coordinates of ``smoothed``)."""
    n_in, offsets = _profile_offsets()
    pts = offsets * normals.astype(np.float32)
    pts += points.astype(np.float32)
    vals = cv2.remap(smoothed, pts, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    inside = np.add.reduce(vals[:n_in], axis=0) * (1.0 / n_in)
    outside = np.add.reduce(vals[n_in:], axis=0) * (1.0 / (vals.shape[0] - n_in))
    return inside, outside


def crossings(
    inside: np.ndarray, outside: np.ndarray, level: np.ndarray | float, contrast: float
) -> np.ndarray:
    """Per point: darker than ``level`` inside, brighter outside, by a step of at least
    MIN_STEP_FRACTION of ``contrast`` (``edge_profiles``)."""
    step = MIN_STEP_FRACTION * max(contrast, 1.0)
    return (inside < level) & (outside > level) & (outside - inside > step)


def gap_direction(supported: np.ndarray, normals: np.ndarray) -> tuple[float, float, float]:
    """The unit direction of the part of the contour without an edge across it (the mean
    outward normal over its points) and how much that part gathers on one side (the mean's
    length, 0..1: 0 when there is none or it is scattered all round by the speckle), scaled
    down while it is shorter than GAP_ARC_FULL of the contour (a few points the speckle
    left without an edge are no arc a neighbour could have taken)."""
    gap = ~supported
    n_gap = int(np.count_nonzero(gap))
    if n_gap == 0:
        return 0.0, 0.0, 0.0
    u = normals[gap].sum(axis=0) / n_gap
    reach = float(math.hypot(u[0], u[1]))
    if reach < 1e-9:
        return 0.0, 0.0, 0.0
    arc = min(n_gap / (GAP_ARC_FULL * gap.shape[0]), 1.0)
    return float(u[0]) / reach, float(u[1]) / reach, reach * arc


def hidden_arc(supported: np.ndarray) -> float:
    """The longest run of points without an edge across them, as a fraction of the contour
    (cyclic): 0 when every point has one, 1 when none has. From the gaps between the
    supported points, the one across the start included (a few microseconds a frame)."""
    n = supported.shape[0]
    idx = np.flatnonzero(supported)
    if idx.size == 0:
        return 1.0
    across = int(idx[0]) + n - int(idx[-1]) - 1
    inner = int(np.diff(idx).max()) - 1 if idx.size > 1 else 0
    return max(across, inner) / n


def opposed_gap(supported: np.ndarray, normals: np.ndarray) -> float:
    """How free the contour is to slide between two arcs without an edge across them, on
    opposite sides (a target between two neighbours, or pressed into one along its length):
    over four axes, the smaller of the unsupported parts of the points facing either way
    along it (normal within 45 deg), the largest over the axes. 0 when every such pair of
    ends has an edge on one side at least, which then holds the contour."""
    facing = (normals @ _OPPOSED_ENDS > OPPOSED_COS).astype(np.float64)  # (N, 8 ends)
    n_end = np.add.reduce(facing, axis=0)
    unsupported = 1.0 - (supported.astype(np.float64) @ facing) / np.maximum(n_end, 1.0)
    unsupported[n_end == 0] = 0.0
    return float(np.minimum(unsupported[:4], unsupported[4:]).max())


def reach_from_far_side(
    cx_px: float, cy_px: float, points: np.ndarray, ux: float, uy: float, far_points: int = 1
) -> float:
    """How far (px) the centroid lies, along (ux, uy), from the contour's farthest point the
    other way (the edge opposite the unsupported arc, where the contour holds), or from the
    mean of its ``far_points`` farthest (an arc, not the one point the speckle moves most)."""
    proj = points @ np.array([ux, uy])
    far = float(np.min(proj)) if far_points <= 1 else float(
        np.partition(proj, far_points)[:far_points].mean())
    return cx_px * ux + cy_px * uy - far


def touch_drift_px(
    ref: tuple[float, float, np.ndarray] | None, cx_px: float, cy_px: float,
    points: np.ndarray, gap: tuple[float, float, float],
) -> float:
    """How much farther (px) the centroid lies from the far side of the unsupported arc than
    in ``ref`` (centre and points when a neighbour began to touch), along that arc's
    direction now (``gap_direction``) and weighted by how much it gathers on one side. The
    target's own motion moves the far side with it; a contour creeping into the neighbour a
    little every frame moves its centroid away from it, which the prediction follows and the
    pull latch, set off by a pull larger than the speckle's, does not see."""
    ux, uy, gathered = gap
    if ref is None or gathered <= 0.0:
        return 0.0
    cx0, cy0, pts0 = ref
    k = max(3, points.shape[0] // 16)  # the far side: the farthest sixteenth of the points
    drift = reach_from_far_side(cx_px, cy_px, points, ux, uy, k) - reach_from_far_side(
        cx0, cy0, pts0, ux, uy, k)
    return max(drift, 0.0) * gathered


@dataclass(slots=True)
class PullLatch:
    """Kept from the frame a contour's centroid was pulled toward its unsupported arc until
    it is back. A contour whose lower part slid into a touching neighbour as dark as the
    target moves its centroid toward the arc without an edge across it while the far side
    holds on the target's edge: the centroid's distance from that far side grows, whatever
    the target's own motion (which moves both). In the frames after, the prediction follows
    the contour and only that distance, against the last valid frame's, still shows it."""

    ux: float  # unit direction of the unsupported arc when it pulled
    uy: float
    reach_ref_px: float  # reach_from_far_side of the last valid frame, along (ux, uy)
    frames: int = 0  # frames latched
    peak_px: float = 0.0  # the strongest pull seen while latched, less PULL_DECAY_PX a frame

    def drift_px(self, cx_px: float, cy_px: float, points: np.ndarray) -> float:
        """How much farther the centroid is from the far side than when last trusted (px)."""
        return reach_from_far_side(cx_px, cy_px, points, self.ux, self.uy) - self.reach_ref_px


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
    pull_px: float = 0.0  # centroid miss toward the unsupported arc (pull_toward_gap)
    opposed: float = 0.0  # unsupported share of an axis' two ends, the smaller (opposed_gap)
    grain_px: float = math.nan  # speckle grain around the target (speckle_grain_px; NaN: unknown)
    # centroid drift away from the unsupported arc's far side since the touch began (px)
    touch_drift_px: float = 0.0
    hidden: float = 0.0  # the longest arc without an edge across it, of the contour (hidden_arc)
    hidden_one: float = 0.0  # the same at one level for the whole contour
    rough: float = 0.0  # the outline's radial modes 4 and up beyond its ellipse (roughness)


def speckle_grain_px(win: np.ndarray, points: np.ndarray) -> float:
    """The speckle grain around a contour (px): the geometric mean of the half-widths at half
    maximum of the raw window's autocorrelation across (x) and along (y) the beam, outside
    the contour (``points``, window coordinates) grown by GRAIN_MARGIN_PX, each row's and
    column's mean removed, from the correlation at lags 1 and 2 px each way fitted by a
    Gaussian. NaN when the contour is larger than GRAIN_MAX_RADIUS_PX (it cannot matter
    there) or too few pixels remain."""
    centre = points.mean(axis=0)
    reach = float(np.sqrt(np.max(np.sum((points - centre) ** 2, axis=1))))
    if reach > GRAIN_MAX_RADIUS_PX:
        return math.nan
    reach += GRAIN_MARGIN_PX
    h, w = win.shape
    yy = (np.arange(h, dtype=np.float32) - np.float32(centre[1]))[:, None]
    xx = (np.arange(w, dtype=np.float32) - np.float32(centre[0]))[None, :]
    keep = xx * xx + yy * yy > np.float32(reach * reach)
    n = int(np.count_nonzero(keep))
    if n < 200:
        return math.nan
    d = win.astype(np.float32) * keep  # 0 inside: a product with it does not count
    # less each row's and each column's mean: a depth gain or a lateral shading is no grain
    for axis in (1, 0):
        count = np.maximum(np.add.reduce(keep, axis=axis, dtype=np.float32), 1.0)
        mean = np.add.reduce(d, axis=axis) / count
        d -= np.expand_dims(mean, axis) * keep
    var = float(np.add.reduce(d * d, axis=None)) / n
    if var <= 0.0:
        return math.nan
    hwhm = []
    for across in (True, False):
        num = den = 0.0
        for k in (1, 2):
            if across:
                pair, both = d[:, :-k] * d[:, k:], keep[:, :-k] & keep[:, k:]
            else:
                pair, both = d[:-k] * d[k:], keep[:-k] & keep[k:]
            c = float(np.add.reduce(pair, axis=None)) / max(int(np.count_nonzero(both)), 1) / var
            y = -2.0 * math.log(min(max(c, 0.01), 0.999))  # c = exp(-k^2 / (2 s^2))
            num += k * k * y
            den += k**4
        hwhm.append(math.sqrt(2.0 * math.log(2.0) * den / num))
    return math.sqrt(hwhm[0] * hwhm[1])


_NEXT = np.r_[1:ROUGH_POINTS, 0]  # each point's successor around the closed outline


@lru_cache(maxsize=8)
def _complex_basis(h: int) -> np.ndarray:
    """basis(h, ROUGH_POINTS) as complex (a product with complex descriptors needs no cast)."""
    b = basis(h, ROUGH_POINTS).astype(complex)
    b.setflags(write=False)
    return b


def roughness(q: np.ndarray) -> float:
    """How rough an outline is beyond its own ellipse: the contour (descriptors ``q``) mapped
    by the inverse of its first harmonic, which makes that ellipse the unit circle, and
    described again by arc length there (so an ellipse of any elongation is a circle, not a
    circle with the harmonics an elongated ellipse's arc-length parametrisation has); the RMS
    of its radial modes 4 and up (harmonics 5 and up turning with the circle, 3 and up
    against it, to ROUGH_HARMONICS) over the circle's radius. 0 for an ellipse; lobes of
    mode 2 or 3 (sample01's) do not count; a bump or a notch does. The harmonics are those
    of the polygon through ROUGH_POINTS points of the mapped contour, exact for it
    (integrated by parts over each edge, as elliptic Fourier descriptors of a chain are)."""
    h = harmonics_of(q)
    n = 2 * h + 1
    a1, b1, c1, d1 = q[1], q[h + 1], q[n + 1], q[n + h + 1]
    det = a1 * d1 - b1 * c1
    if h < 3 or abs(det) < 1e-9:
        return 0.0
    # the mapped contour's x + i y at ROUGH_POINTS points: the inverse of [[a1, b1], [c1, d1]]
    # applied to q's blocks, then the basis; its first harmonic is then cos u + i sin u,
    # e^{+i u}, whichever way the contour runs
    z = _complex_basis(h) @ (q.reshape(2, n).T @ np.array([d1 - 1j * c1, 1j * a1 - b1]) / det)
    dz = z[_NEXT] - z
    ds = np.abs(dz)
    s_end = ds.cumsum()
    length = float(s_end[-1])
    if length <= 0:
        return 0.0
    # harmonic l of z(s) by arc length s: the sum over edges of dz/ds (E(s_end) - E(s_start))
    # / (w^2 L), E = exp(-i w s), w = 2 pi l / L, for l = 1..h (rows) and -1..-h (conj);
    # E for l > 1 as powers of E for l = 1
    w1 = 2 * math.pi / length
    first = np.exp(-1j * w1 * np.concatenate([s_end, s_end - ds]))
    top = min(h, ROUGH_HARMONICS)
    power = np.empty((top, 2 * ROUGH_POINTS), complex)
    power[0] = first
    for k in range(1, top):
        np.multiply(power[k - 1], first, out=power[k])
    coef = power[:, :ROUGH_POINTS] - power[:, ROUGH_POINTS:]
    t = dz / np.maximum(ds, 1e-12)
    scale = 1.0 / (w1 * w1 * length * np.arange(1, top + 1) ** 2)
    forward = np.abs(coef @ t * scale) ** 2  # e^{+i l u}, l = 1..top
    backward = np.abs(coef.conj() @ t * scale) ** 2  # e^{-i l u}
    return float(math.sqrt((forward[4:].sum() + backward[2:].sum()) / forward[0]))


def edge_precision_px(grain_px: float) -> float:
    """How well an edge is placed at the reference contrast-to-noise (px): a pixel, or more
    where the speckle grain is larger than GRAIN_REF_PX (a finer pixel spacing)."""
    if not math.isfinite(grain_px):
        return EDGE_PRECISION_PX
    return EDGE_PRECISION_PX * max(1.0, grain_px / GRAIN_REF_PX)


def _ramp(x: float, zero: float, one: float) -> float:
    """0 at ``zero``, 1 at ``one``, linear between, clipped (either order)."""
    t = (x - zero) / (one - zero)
    return min(max(t, 0.0), 1.0)


#: what a low factor says of the contour, for a not-valid target's reason (one line)
FACTOR_MEANINGS = {
    "support": "few normals cross the target's edge",
    "creep": "still creeping when it stopped",
    "miss": "far from where the motion predicted it",
    "area": "its area jumped beyond the predicted one (or the last valid frame's, after a jump)",
    "contrast": "its contrast fell since acquisition",
    "size": "too small for the speckle's contrast-to-noise to place its edge",
    "touch": "its area changed since a dark neighbour began to touch it",
    "pull": "drawn toward an arc without an edge across it",
    "opposed": "no edge at either end of an axis: free to slide along it",
    "hidden": "a long arc without an edge across it: its edge there is a guess",
    "hidden_one": "a long arc without an edge at the contour's own level: it lies inside the "
    "target there",
    "rough": "an outline rougher than a target's: it took in a neighbour or follows the speckle",
}


def quality(e: Evidence) -> float:
    """The product of the evidence's factors, in 0..1."""
    return math.prod(factors(e).values())


def weakest(e: Evidence) -> tuple[str, float]:
    """The factor that lowers the quality most, and its value (the first on a tie)."""
    name, value = min(factors(e).items(), key=lambda kv: kv[1])
    return name, value


def factors(e: Evidence) -> dict[str, float]:
    """Each piece of evidence's factor in 0..1, by name (FACTOR_MEANINGS says what a low one
    means); the quality is their product."""
    f_support = _ramp(e.support, SUPPORT_NONE, SUPPORT_FULL)
    creep = e.creep_px if math.isfinite(e.creep_px) else 10.0 * e.tolerance_px
    f_creep = _ramp(creep, 5.0 * e.tolerance_px, e.tolerance_px)
    # a miss beyond a few px and a third of the size is a jump no motion model expects
    f_miss = 1.0 - 0.5 * _ramp(e.miss_px, 3.0 + 0.1 * e.size_px, 3.0 + 0.4 * e.size_px)
    f_area = _ramp(e.area_rate, AREA_RATE_NONE, AREA_RATE_FULL)
    f_contrast = _ramp(e.contrast_ratio, 0.35, 0.6)
    # relative area precision of the edge placement on a disc of the same area
    radius_px = min(e.size_px, e.size_ref_px) / math.sqrt(math.pi)
    precision_px = edge_precision_px(e.grain_px) * max(1.0, CNR_REF / max(e.cnr, 1e-9))
    f_size = _ramp(2.0 * precision_px / max(radius_px, 1e-9), 0.17, 0.12)
    # area rising while part of the contour has no edge across it: spilling into the neighbour
    # ... or falling: the contour receding from an arc without an edge across it (a darker
    # neighbour there draws the region level past the target's own edge)
    f_touch = _ramp(max(e.touch_growth, 1.0 / max(e.touch_growth, 1e-9)), 1.07, 1.03)
    # the centroid drawn toward the arc with no edge across it: the contour slid into the
    # neighbour there (a 3 px error is a third of that arc's shift on a centroid)
    f_pull = _ramp(max(e.pull_px, e.touch_drift_px), PULL_NONE_PX, PULL_FULL_PX)
    # no edge at either end of an axis: nothing holds the contour from sliding along it
    f_opposed = _ramp(e.opposed, OPPOSED_NONE, OPPOSED_FULL)
    # a fifth of the contour in one arc without an edge (a neighbour hiding that much of the
    # target): its edge there is guessed, not seen
    f_hidden = _ramp(e.hidden, HIDDEN_NONE, HIDDEN_FULL)
    # ... and at one level: per-point levels taken on a contour part that lies inside the
    # target (the prediction missed a turn) see the blurred rim as the outside, and cross
    # there; a level for the whole contour does not
    f_hidden_one = _ramp(e.hidden_one, HIDDEN_ONE_NONE, HIDDEN_ONE_FULL)
    # fine bumps and notches beyond the outline's ellipse: a disc taken in, or speckle spots
    f_rough = _ramp(e.rough, ROUGH_NONE, ROUGH_FULL)
    return {
        "support": f_support, "creep": f_creep, "miss": f_miss, "area": f_area,
        "contrast": f_contrast, "size": f_size, "touch": f_touch, "pull": f_pull,
        "opposed": f_opposed, "hidden": f_hidden, "hidden_one": f_hidden_one,
        "rough": f_rough,
    }  # fmt: skip
