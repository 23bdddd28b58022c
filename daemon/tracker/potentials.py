"""Image potentials and the force field, computed on a window around the contour.

E = Wroi (1 - ROI) + Wline E_line + Wedge E_edge + Wterm E_term  (thesis 3.28-3.31),
f = -grad E, plus a region force Wregion r(x) n along the contour normal, where
r = clip((tau - I) / delta, -1, 1) compares the filtered intensity with the midpoint of the
inside and outside levels (a region term the thesis lists as a limit of its edge-only
potentials; it makes the capture range and the equilibrium robust in speckle).

Errata fixed: the edge potential is -|grad I|^2 (the listing uses -|grad I|); the termination
term divides by |grad|^3 regularised as (eps + |grad|^2)^(3/2), not 1 + |grad|^3; forces are
sampled with bilinear interpolation, not at rounded pixels.

Targets are handled as dark: a bright target's window is inverted first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

ANCHOR_FRACTION = 0.45  # of the contour-wide contrast: below it a point has no edge across
RISE_FLOOR = 0.5  # of the per-point contrast the contour had in its last trusted frame


@dataclass(frozen=True, slots=True)
class PotentialParams:
    """Pre-processing and potential weights (values from the configuration, no defaults here:
    they live in ``daemon/config.py``)."""

    speckle_filter: str  # median | mean | none
    speckle_radius_px: int
    gaussian_sigma_px: float
    w_roi: float
    w_line: float
    w_edge: float
    w_term: float
    w_region: float
    region_level: float  # boundary between the inside (0) and outside (1) levels
    local_levels: bool  # outside level measured along each normal, not one for all
    bright: bool


@dataclass(slots=True)
class ForceField:
    """Force components and intensity on a window; ``origin_px`` is its top-left in the frame.

    ``stack`` is float32 (H, W, 3): fx, fy (the normalised image force) and the smoothed
    intensity g. The region force at contour point i is w_region clip((tau_i - g) / delta_i,
    -1, 1) along the unit normal, with the level tau_i and half-contrast delta_i measured on
    the contour the field was built for; ``delta`` is the contour-wide half-contrast. For the
    evolution it is kept as clip(offset - gain g, -bound, bound) per point, with
    w_region / |dC/du| folded in (``region_gain``, ``region_offset``, ``region_bound``,
    float32), so multiplying by the rotated tangent (dy/du, -dx/du) gives the force along the
    unit normal.
    """

    stack: np.ndarray
    origin_px: tuple[int, int]
    delta: float
    w_region: float
    region_gain: np.ndarray
    region_offset: np.ndarray
    region_bound: np.ndarray
    smoothed: np.ndarray | None = None  # g (float32, window), for re-taking the levels
    params: PotentialParams | None = None
    ring_px: int = 12
    local: bool = True
    rise: np.ndarray | None = None  # per-point outside minus inside level (local levels)
    rise_floor: np.ndarray | None = None
    # points with no contrast across them (a dark neighbour touching the target there): the
    # evolution holds them where the frame began instead of the region force
    anchor: np.ndarray | None = None

    def relevel(self, points: np.ndarray, rot: np.ndarray) -> None:
        """Re-take the region gains on the contour where it is now (window coordinates,
        points (N, 2) and rotated tangents (dy/du, -dx/du) (N, 2)): the levels then follow a
        contour that moved far from where the frame began."""
        if self.smoothed is None or self.params is None:
            return
        speed = np.hypot(rot[:, 0], rot[:, 1])
        normals = rot / (speed[:, None] + 1e-12)
        m_in, m_out, self.region_gain, self.region_offset, self.region_bound, self.rise = (
            region_terms(
                self.smoothed, points, normals, speed, self.params, self.ring_px, self.local,
                self.rise_floor,
            )
        )  # fmt: skip
        self.anchor = anchors(self.rise, m_in, m_out)


def disk(radius: int) -> np.ndarray:
    """A disk structuring element / kernel of the given radius (uint8)."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def median_u8(img: np.ndarray, ksize: int) -> np.ndarray:
    """cv2.medianBlur of a uint8 image, the same values; the 5 x 5 aperture through uint16.

    OpenCV's uint8 path for a 5 x 5 aperture is slow on a tracking window (about 280-600 us
    on 40-60 px, 70 us on 110 px, one core) where its uint16 path, which handles apertures
    up to 5, takes 10-30 us including the two conversions."""
    if ksize == 5:
        return cv2.medianBlur(img.astype(np.uint16), 5).astype(np.uint8)
    return cv2.medianBlur(img, ksize)


def smooth(image_u8: np.ndarray, p: PotentialParams) -> np.ndarray:
    """Speckle filter then Gaussian smoothing; float32, dark-target convention."""
    img = image_u8
    if p.bright:
        img = cv2.bitwise_not(img)
    r = p.speckle_radius_px
    if r > 0 and p.speckle_filter == "median":
        img = median_u8(img, 2 * r + 1)
    elif r > 0 and p.speckle_filter == "mean":
        k = disk(r).astype(np.float32)
        img = cv2.filter2D(img, -1, k / k.sum(), borderType=cv2.BORDER_REPLICATE)
    if p.gaussian_sigma_px > 0:
        k = _gaussian_kernel(p.gaussian_sigma_px)  # uint8 in, float32 out, one pass
        return cv2.sepFilter2D(img, cv2.CV_32F, k, k, borderType=cv2.BORDER_REPLICATE)
    return img.astype(np.float32)


@lru_cache(maxsize=8)
def _gaussian_kernel(sigma_px: float) -> np.ndarray:
    """A normalised 1-D Gaussian of +-4 sigma (float32)."""
    half = max(1, math.ceil(4 * sigma_px))
    return cv2.getGaussianKernel(2 * half + 1, sigma_px, cv2.CV_32F)


def _grad(img: np.ndarray, scale: float = 0.125) -> tuple[np.ndarray, np.ndarray]:
    """(d/dx, d/dy) per pixel (Sobel / 8); a negative scale gives -grad in the same pass."""
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=scale)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=scale)
    return gx, gy


def upper_median(a: np.ndarray) -> float:
    """The (upper) median of all values: one partition, no wrapper overhead on the hot path."""
    k = a.size // 2
    return float(np.partition(a, k, axis=None)[k])


@lru_cache(maxsize=8)
def _level_offsets(ring_px: int) -> tuple[int, np.ndarray]:
    """Offsets along the normal (px): inside 4 .. ring_px - 2 deep, outside 3 .. ring_px,
    shaped (K, 1, 1) for (K, N, 2) sampling maps (float32)."""
    inner = -np.arange(4.0, max(ring_px - 2, 5) + 0.5, 2.0)
    outer = np.arange(3.0, ring_px + 0.5, 2.0)
    return inner.size, np.r_[inner, outer].astype(np.float32)[:, None, None]


def contour_levels(
    smoothed: np.ndarray, contour: np.ndarray, normals: np.ndarray, ring_px: int
) -> tuple[float, float, np.ndarray, np.ndarray]:
    """(inside level, outside level, outside and inside levels per point) around a contour.

    The smoothed image is sampled along every normal, inside and outside (see
    ``_level_offsets``). The two levels are medians (robust to speckle). The per-point outside
    level is the mean along that normal averaged over the neighbouring points (about +-20
    degrees of arc), so depth gain and nearby structures set a local level. The per-point
    inside level is the inside median shifted with depth as the outside level is: depth gain
    adds the same grey levels inside and outside a target in a log-compressed image, and the
    bright outside shows the trend far better than the dark, speckled inside. The shift is
    kept within a quarter of the contrast, so a bright structure above or below cannot drag
    the inside level far.
    """
    n_in, offsets = _level_offsets(ring_px)
    pts = offsets * normals.astype(np.float32)
    pts += contour.astype(np.float32)  # (K, N, 2): one CV_32FC2 map
    vals = cv2.remap(smoothed, pts, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    v_out = vals[n_in:]
    m_in = upper_median(vals[:n_in])
    m_out = upper_median(v_out)
    n = v_out.shape[1]
    k = max(1, n // 16)
    means = np.add.reduce(v_out, axis=0, dtype=np.float64) * (1.0 / v_out.shape[0])
    cs = np.concatenate([means[-k - 1 :], means, means[:k]]).cumsum()
    local = (cs[2 * k + 1 :] - cs[:n]) * (1.0 / (2 * k + 1))
    depth = contour[:, 1] - float(np.add.reduce(contour[:, 1])) / n
    slope = float(depth @ means) / max(float(depth @ depth), 1e-9)  # grey levels / px
    reach = 0.25 * max(m_out - m_in, 0.0)
    inside = m_in + np.minimum(np.maximum(slope * depth, -reach), reach)
    return m_in, m_out, local, inside


def _placed_levels(g: np.ndarray, m_in: float, m_out: float) -> tuple[float, float]:
    """The inside and outside levels for a contour just placed (acquired, given as an ellipse
    or polygon), which may lie well inside or outside the target: when the two rings around
    it differ by less than half the contrast of the window's two Otsu classes (both rings in
    the target, or both out of it), the class means stand in for the ring that missed."""
    g8 = cv2.convertScaleAbs(g)
    _, dark = cv2.threshold(g8, 0, 1, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    n_dark = int(cv2.countNonZero(dark))
    if n_dark == 0 or n_dark == dark.size:
        return m_in, m_out
    total = float(np.add.reduce(g, axis=None))
    dark_sum = float(cv2.sumElems(cv2.multiply(g, dark, dtype=cv2.CV_32F))[0])
    c_dark = dark_sum / n_dark
    c_bright = (total - dark_sum) / (dark.size - n_dark)
    if m_out - m_in >= 0.5 * (c_bright - c_dark):
        return m_in, m_out
    return min(m_in, c_dark), max(m_out, c_bright)


def region_terms(
    g: np.ndarray,
    contour_window: np.ndarray,
    normals: np.ndarray,
    speed: np.ndarray,
    p: PotentialParams,
    ring_px: int = 12,
    local: bool = True,
    rise_floor: np.ndarray | None = None,
) -> tuple[float, float, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """(inside level, outside level, region gain, offset and bound per point, per-point
    contrast or None) for a contour on the smoothed window ``g``: the region force at point i
    is clip(offset_i - gain_i g, -bound_i, bound_i) along the rotated tangent (see
    ForceField). Cheap (one sampling of the rings), so the evolution re-takes it as the
    contour moves. ``rise_floor`` (per point, with local levels) is the least contrast a
    point's level assumes: where the outside ring is dark, because the contour part lies in
    the target (a sudden stop the prediction did not foresee), the level stays between the
    classes the point saw in its last trusted frame; a dark neighbour touching the target
    from the start has no such floor, and the contour does not flow into it."""
    m_in, m_out, out_i, in_i = contour_levels(g, contour_window, normals, ring_px)
    if not local:
        m_in, m_out = _placed_levels(g, m_in, m_out)
    delta = max((m_out - m_in) / 2.0, 1.0)
    if p.local_levels and local:
        rise = np.maximum(out_i - in_i, 2.0)  # outside minus inside level, per point
        if rise_floor is not None:
            rise = np.maximum(rise, rise_floor)
        inv_delta, level = 2.0 / rise, in_i + p.region_level * rise
    else:
        rise = None
        inv_delta, level = 1.0 / delta, m_in + p.region_level * (m_out - m_in)
    scale = p.w_region / (speed + 1e-6)
    gain = scale * inv_delta
    return (
        m_in, m_out, gain.astype(np.float32), (gain * level).astype(np.float32),
        scale.astype(np.float32), rise,
    )  # fmt: skip


def anchors(rise: np.ndarray | None, m_in: float, m_out: float) -> np.ndarray | None:
    """The points whose per-point contrast is below ANCHOR_FRACTION of the contour-wide one
    (None when there are none, or without local levels)."""
    if rise is None:
        return None
    low = rise < ANCHOR_FRACTION * (m_out - m_in)
    return low if low.any() else None


def force_field(
    window_u8: np.ndarray,
    roi_window: np.ndarray | None,
    contour_window: np.ndarray,
    normals: np.ndarray,
    speed: np.ndarray,
    origin_px: tuple[int, int],
    p: PotentialParams,
    ring_px: int = 12,
    local: bool = True,
    rise_floor: np.ndarray | None = None,
) -> ForceField:
    """The force field of the combined potential on one window.

    ``roi_window`` is the scanner's image area (uint8 0/1) aligned with ``window_u8``, or None
    when the window lies wholly inside it; ``contour_window`` (N, 2) the previous contour in
    window coordinates, at the points the evolution will use, ``normals`` its outward unit
    normals and ``speed`` its |dC/du| at those points: they set the inside and outside
    levels (per point with ``local_levels``, unless ``local`` is False: a contour just
    acquired may still lie well inside the target, where local levels would mislead).
    """
    g = smooth(window_u8, p)
    m_in, m_out, gain, offset, scale, rise = region_terms(
        g, contour_window, normals, speed, p, ring_px, local, rise_floor
    )
    delta = max((m_out - m_in) / 2.0, 1.0)

    # the image force f = -grad E; with an edge term, E is kept divided by its gain c (> 0)
    # and c goes into the last gradient's scale, one pass fewer over the window
    c = 1.0
    if p.w_edge > 0:
        # normalised so a step of 2 delta blurred by sigma has an edge well of depth ~1
        s = max(p.gaussian_sigma_px, 1.0)
        c = p.w_edge * s / (2 * delta / (np.sqrt(2 * np.pi) * s)) ** 2
    neg: np.ndarray | None = None  # -E / c
    if p.w_edge > 0 or p.w_term > 0:
        gx, gy = _grad(g)
        if p.w_edge > 0:
            neg = gx * gx
            neg += gy * gy
        if p.w_term > 0:
            mag2 = gx * gx + gy * gy
            gxx, gxy = _grad(gx)
            _, gyy = _grad(gy)
            eps = (0.05 * delta) ** 2
            curv = (gyy * gx * gx - 2 * gxy * gx * gy + gxx * gy * gy) / (eps + mag2) ** 1.5
            term = np.float32(-p.w_term / c) * np.clip(curv, -1.0, 1.0)
            neg = term if neg is None else neg + term
    if p.w_line > 0:
        line = np.float32(-p.w_line / (delta * c)) * g
        neg = line if neg is None else neg + line
    if p.w_roi > 0 and roi_window is not None and not roi_window.all():
        well = cv2.GaussianBlur(
            (1.0 - roi_window.astype(np.float32)), (0, 0), 3.0, borderType=cv2.BORDER_REPLICATE
        )
        term = np.float32(-p.w_roi * 6.0 / c) * well
        neg = term if neg is None else neg + term
    if neg is not None:
        fx, fy = _grad(neg, 0.125 * c)  # f = -grad E = c grad(-E / c)
    else:
        fx = fy = np.zeros_like(g)
    stack = cv2.merge([fx, fy, g])
    return ForceField(
        stack, origin_px, delta, p.w_region, gain, offset, scale, g, p, ring_px, local, rise,
        rise_floor, anchors(rise, m_in, m_out),
    )  # fmt: skip


def ring_noise(g: np.ndarray, contour: np.ndarray, normals: np.ndarray, ring_px: int) -> float:
    """The standard deviation of the smoothed image along the outward normals, 3 .. ring_px
    out, about each normal's own mean (so the depth trend and the structures along the
    contour do not count), on every fourth normal: the speckle the edge is placed in."""
    n_in, offsets = _level_offsets(ring_px)
    pts = offsets[n_in:] * normals[::4].astype(np.float32)
    pts += contour[::4].astype(np.float32)
    vals = cv2.remap(g, pts, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    dev = vals - np.add.reduce(vals, axis=0) * (1.0 / vals.shape[0])
    return math.sqrt(float(np.add.reduce(dev * dev, axis=None)) / dev.size)
