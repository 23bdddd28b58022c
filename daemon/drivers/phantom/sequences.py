"""Built-in ultrasound phantom: simulated grabber frames of dark balloons in speckle, with truth.

The frames imitate what a USB grabber captures from a scanner's S-Video output: a 640x480
uint8 gray canvas, black outside a linear-probe B-mode rectangle, white scanner overlays (text,
depth scale, logo box) on the black border, never touching the image area (in the base
sequences; the hard cases' scanner layouts draw them against it). Inside the area:

* fully developed speckle: complex Gaussian scatterers (one per pixel) filtered by a separable
  Gaussian PSF (laterally wider than axially), envelope, 45 dB log compression to 8 bit;
* depth attenuation with partial gain compensation (a residual slope and a focal bump, per row);
* hypoechoic "water balloon" targets: scatterer amplitude x0.15 inside an exact (anti-aliased)
  ellipse, so the interior stays slightly speckled and the PSF blurs the boundary;
* the grabber's look: a slight blur (0.7 px in x, 0.3 px in y) and a little noise per frame,
  so no two frames are identical.

Each named sequence in ``SEQUENCES`` scripts one motion of the thesis's test routine (25 fps,
smooth raised-cosine or sinusoidal profiles that return to the start, so looping is seamless).
Where the tissue moves (``lateral``, ``axial``), the speckle is frozen to it: one larger field is
simulated per sequence and cropped at whole-pixel offsets. Elsewhere the tissue is still and only
the target's shape or pose changes (the out-of-plane decorrelation of real speckle is not modelled).

The hard cases (``HARD_CASES``, scripted in ``phantom_cases``) are played the same way and
add, per case: scatterer amplitudes per truth kind (low-contrast targets, dark neighbours,
bright bands outside the targets), speckle that decorrelates from frame to frame (an AR(1)
scatterer field, ``speckle_correlation``), and two scanner layouts whose overlays touch the
image: ``scanner`` (the B-mode rectangle with the ruler on its edge) and ``sector`` (a
curvilinear probe's fan inside the rectangle, black beside it; ``image_area_mask`` gives it).

Truth conventions (``TargetTruth``): canvas pixels, x right, y down, integer coordinates are pixel
centres; ``a_px >= b_px``; ``angle_deg`` in (-90, 90] is the direction of the a-axis, positive
counter-clockwise as seen on screen (unit vector (cos, -sin) in pixel coordinates; pass
``-angle_deg`` to ``cv2.ellipse``); circles have angle 0; ``area_px = pi a b``.

Per frame only a crop, the target masks in a local window, and noise are computed (about 1 ms;
about 10 ms in the hard cases whose speckle decorrelates: one AR(1) step of the field);
everything else is cached per (sequence, seed).
"""

from __future__ import annotations

import logging
import math
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from daemon.errors import SourceError
from daemon.frames import Frame

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------- geometry of the canvas
CANVAS_HEIGHT_PX = 480
CANVAS_WIDTH_PX = 640
BMODE_X0_PX, BMODE_Y0_PX, BMODE_X1_PX, BMODE_Y1_PX = 112, 48, 495, 447  # inclusive bbox
BMODE_WIDTH_PX = BMODE_X1_PX - BMODE_X0_PX + 1  # 384 px = 38.4 mm
BMODE_HEIGHT_PX = BMODE_Y1_PX - BMODE_Y0_PX + 1  # 400 px = 40.0 mm
PIXEL_SPACING_MM = 0.1
DEFAULT_FPS = 25.0

# --------------------------------------------------------------------------- imaging model
PSF_SIGMA_X_PX = 2.2  # lateral Gaussian PSF of the complex field (speckle grain ~0.6 mm wide)
PSF_SIGMA_Y_PX = 0.9  # axial (grain ~0.2 mm tall)
_PSF_HALF_X_PX = int(math.ceil(3 * PSF_SIGMA_X_PX))
_PSF_HALF_Y_PX = int(math.ceil(3 * PSF_SIGMA_Y_PX))
DYNAMIC_RANGE_DB = 45.0
MEDIAN_GRAY = 112.0  # gray level of the background speckle median at unit gain
# scatterer amplitude inside a balloon: -16.5 dB, displayed ~-14 dB (as the pymust sample)
TARGET_AMPLITUDE = 0.15
_DARKENING = np.float32(1.0 - TARGET_AMPLITUDE)
RESIDUAL_ATTENUATION_DB_PER_MM = 0.12  # what the scanner's TGC leaves uncompensated
FOCUS_DEPTH_MM = 20.0
FOCUS_GAIN_DB = 2.5
FOCUS_WIDTH_MM = 9.0
NOISE_SIGMA_GRAY = 1.5
GRABBER_BLUR_SIGMA_X_PX = 0.7  # analogue video bandwidth and scaler, after log compression
GRABBER_BLUR_SIGMA_Y_PX = 0.3
_NOISE_MARGIN_PX = 64
_WINDOW_MARGIN_PX = 3  # beyond the ellipse's bbox, before the PSF pad


@dataclass(frozen=True, slots=True)
class TargetTruth:
    """Ground truth of one target in one frame (conventions in the module docstring)."""

    target_id: int
    kind: str
    cx_px: float
    cy_px: float
    a_px: float
    b_px: float
    angle_deg: float
    area_px: float


def make_truth(
    target_id: int, kind: str, cx_px: float, cy_px: float, a_px: float, b_px: float,
    angle_deg: float,
) -> TargetTruth:
    """A normalised ``TargetTruth``: a >= b, angle in (-90, 90], 0 for circles, area pi a b."""
    if b_px > a_px:
        a_px, b_px, angle_deg = b_px, a_px, angle_deg + 90.0
    angle_deg = math.fmod(angle_deg, 180.0)
    if angle_deg <= -90.0:
        angle_deg += 180.0
    elif angle_deg > 90.0:
        angle_deg -= 180.0
    if a_px == b_px:
        angle_deg = 0.0
    return TargetTruth(
        target_id=int(target_id), kind=str(kind), cx_px=float(cx_px), cy_px=float(cy_px),
        a_px=float(a_px), b_px=float(b_px), angle_deg=float(angle_deg),
        area_px=float(math.pi * a_px * b_px),
    )


def ellipse_half_extent_px(truth: TargetTruth) -> tuple[float, float]:
    """Half width and half height of the ellipse's axis-aligned bounding box."""
    t = math.radians(truth.angle_deg)
    c, s = math.cos(t), math.sin(t)
    hx = math.sqrt((truth.a_px * c) ** 2 + (truth.b_px * s) ** 2)
    hy = math.sqrt((truth.a_px * s) ** 2 + (truth.b_px * c) ** 2)
    return hx, hy


def ellipse_coverage(truth: TargetTruth, xs_px: np.ndarray, ys_px: np.ndarray) -> np.ndarray:
    """Fraction of each pixel inside the ellipse (anti-aliased over ~1 px), float32.

    ``xs_px`` (row vector) and ``ys_px`` (column vector) are pixel-centre coordinates; the
    result broadcasts to (len(ys), len(xs)). The edge ramp uses the first-order distance to the
    boundary, so centroid, area and orientation of the coverage match the truth closely.
    """
    t = math.radians(truth.angle_deg)
    c, s = math.cos(t), math.sin(t)
    dx = xs_px.astype(np.float32) - np.float32(truth.cx_px)
    dy = ys_px.astype(np.float32) - np.float32(truth.cy_px)
    u = dx * np.float32(c) - dy * np.float32(s)  # along the a-axis, (cos, -sin) in pixels
    v = dx * np.float32(s) + dy * np.float32(c)
    ua = u / np.float32(truth.a_px)
    vb = v / np.float32(truth.b_px)
    q = np.sqrt(ua * ua + vb * vb)
    gu = ua / np.float32(truth.a_px)
    gv = vb / np.float32(truth.b_px)
    grad = np.sqrt(gu * gu + gv * gv) / np.maximum(q, np.float32(1e-6))
    dist = (q - np.float32(1.0)) / np.maximum(grad, np.float32(1e-6))
    return np.clip(np.float32(0.5) - dist, 0.0, 1.0).astype(np.float32, copy=False)


# --------------------------------------------------------------------------- motion scripts
def _raised_cosine(phase: float) -> float:
    """0 -> 1 -> 0 over one period (phase in [0, 1)), zero velocity at both ends."""
    return 0.5 * (1.0 - math.cos(2.0 * math.pi * phase))


@dataclass(frozen=True, slots=True)
class SequenceSpec:
    """One scripted motion: ``truths(phase)`` gives every target's truth, phase in [0, 1).

    With ``tissue_follows`` the speckle moves rigidly (whole pixels) with target 0's centre,
    as when the probe translates over the phantom.
    """

    name: str
    n_frames: int
    description: str
    truths: Callable[[float], list[TargetTruth]]
    tissue_follows: bool = False
    # scatterer amplitude per truth kind, beyond TARGET_AMPLITUDE for every dark kind; a kind
    # above 1 is a bright structure, bright only outside the dark targets
    amplitudes: dict[str, float] = field(default_factory=dict)
    layout: str = "linear"  # "linear" (as the pymust samples), "scanner" or "sector"
    # complex correlation of the scatterers from one frame to the next (1: frozen speckle);
    # below 1 the speckle decorrelates as with out-of-plane motion: S_k = r S_k-1 + sqrt(1-r^2) W_k
    speckle_correlation: float = 1.0


def _lateral(p: float) -> list[TargetTruth]:
    cx = 248.0 + 110.0 * _raised_cosine(p)
    return [make_truth(0, "target", cx, 232.0, 46.0, 38.0, 12.0)]


def _axial(p: float) -> list[TargetTruth]:
    cy = 185.0 + 110.0 * _raised_cosine(p)
    return [make_truth(0, "target", 303.5, cy, 46.0, 38.0, 12.0)]


def _tilt(p: float) -> list[TargetTruth]:
    angle = 30.0 * math.sin(2.0 * math.pi * p)
    return [make_truth(0, "target", 303.5, 245.0, 54.0, 32.0, angle)]


def _elongation(p: float) -> list[TargetTruth]:
    b = 36.0
    a = b * (1.0 + 0.8 * _raised_cosine(p))
    return [make_truth(0, "target", 303.5, 240.0, a, b, 0.0)]


def _contraction(p: float) -> list[TargetTruth]:
    sphere_r, min_r = 40.0, 25.0
    offset = math.sqrt(sphere_r**2 - min_r**2) * _raised_cosine(p)  # out-of-plane, px
    r = math.sqrt(max(sphere_r**2 - offset**2, 0.0))
    return [make_truth(0, "target", 303.5, 240.0, r, r, 0.0)]


def _distractor(p: float) -> list[TargetTruth]:
    target = make_truth(0, "target", 235.0, 235.0, 42.0, 36.0, 0.0)
    gap = 65.0 + 15.0 * math.cos(2.0 * math.pi * p)  # edge gap along x: 80 -> 50 -> 80 px
    a1, b1 = 36.0, 30.0
    cx1 = target.cx_px + target.a_px + gap + a1
    cy1 = 235.0 + 10.0 * math.sin(2.0 * math.pi * p)
    return [target, make_truth(1, "distractor", cx1, cy1, a1, b1, 0.0)]


SEQUENCES: dict[str, SequenceSpec] = {
    s.name: s
    for s in (
        SequenceSpec("lateral", 100, "target and tissue translate 11 mm in x and back",
                     _lateral, tissue_follows=True),
        SequenceSpec("axial", 100, "target and tissue translate 11 mm in depth and back",
                     _axial, tissue_follows=True),
        SequenceSpec("tilt", 100, "in-plane rotation of an elliptic target, -30..+30 deg",
                     _tilt),
        SequenceSpec("elongation", 100, "out-of-plane rotation: axis ratio 1.0 -> 1.8 -> 1.0",
                     _elongation),
        SequenceSpec("contraction", 100,
                     "out-of-plane translation through a sphere: radius 40 -> 25 -> 40 px",
                     _contraction),
        SequenceSpec("distractor", 100,
                     "a second balloon (id 1) moves beside the still target, edges 5-8 mm apart",
                     _distractor),
    )
}


def _spec(sequence: str) -> SequenceSpec:
    try:
        return SEQUENCES[sequence]
    except (KeyError, TypeError):
        pass
    try:
        return HARD_CASES[sequence]
    except (KeyError, TypeError):
        raise SourceError(
            f"phantom: unknown sequence {sequence!r}; available: {', '.join(SEQUENCES)}, "
            f"or a hard case ({', '.join(HARD_CASES)})"
        ) from None


def sequence_length(sequence: str) -> int:
    """Number of frames in one pass of ``sequence`` (raises SourceError if unknown)."""
    return _spec(sequence).n_frames


def sequence_truth(sequence: str, index: int) -> list[TargetTruth]:
    """The scripted truth of frame ``index`` (no rendering)."""
    spec = _spec(sequence)
    _check_index(spec, index)
    return spec.truths(index / spec.n_frames)


def _check_index(spec: SequenceSpec, index: int) -> None:
    if not isinstance(index, int | np.integer) or not 0 <= index < spec.n_frames:
        raise SourceError(
            f"phantom: frame index {index!r} out of range for sequence {spec.name!r} "
            f"(0..{spec.n_frames - 1})"
        )


# --------------------------------------------------------------------------- overlays
_WHITE = 255
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _draw_overlays(sequence: str) -> np.ndarray:
    """The black canvas with the scanner's white annotations, all outside the B-mode area."""
    img = np.zeros((CANVAS_HEIGHT_PX, CANVAS_WIDTH_PX), np.uint8)
    aa = cv2.LINE_AA
    cv2.putText(img, "SONOTRACK L7.5 7.6MHz DEPTH 4.0cm", (10, 20), _FONT, 0.5, _WHITE, 1, aa)
    cv2.putText(img, f"PHANTOM {sequence.upper()}", (10, 38), _FONT, 0.4, _WHITE, 1, aa)
    status = f"GAIN 50  DR {DYNAMIC_RANGE_DB:.0f}  FR 25"
    cv2.putText(img, status, (10, 468), _FONT, 0.4, _WHITE, 1, aa)
    # logo box, top right
    cv2.rectangle(img, (560, 8), (630, 30), _WHITE, 1)
    cv2.rectangle(img, (565, 13), (577, 25), _WHITE, -1)
    cv2.putText(img, "SIM", (584, 25), _FONT, 0.45, _WHITE, 1, aa)
    # orientation dot beside the top-left corner of the image
    cv2.circle(img, (102, 54), 3, _WHITE, -1, aa)
    # depth scale: ticks every 5 mm, labels every cm
    tick_x0 = BMODE_X1_PX + 5
    for k in range(0, 9):
        y = BMODE_Y0_PX + int(round(k * 5.0 / PIXEL_SPACING_MM))
        y = min(y, BMODE_Y1_PX)
        length = 9 if k % 2 == 0 else 5
        cv2.line(img, (tick_x0, y), (tick_x0 + length, y), _WHITE, 1)
        if k % 2 == 0 and k > 0:
            cv2.putText(img, str(k // 2), (tick_x0 + 14, y + 4), _FONT, 0.35, _WHITE, 1, aa)
    # focus marker (triangle pointing at the image) at the focal depth
    yf = BMODE_Y0_PX + int(round(FOCUS_DEPTH_MM / PIXEL_SPACING_MM))
    tri = np.array([[tick_x0 + 24, yf], [tick_x0 + 32, yf - 5], [tick_x0 + 32, yf + 5]], np.int32)
    cv2.fillPoly(img, [tri], _WHITE, aa)
    return img


# fan of a curvilinear probe inscribed in the B-mode box: apex above the box, radii R0..R1
FAN_APEX_X_PX = (BMODE_X0_PX + BMODE_X1_PX) / 2.0
FAN_INNER_RADIUS_PX = 80.0
FAN_APEX_Y_PX = BMODE_Y0_PX - FAN_INNER_RADIUS_PX
FAN_OUTER_RADIUS_PX = BMODE_Y1_PX + 0.5 - FAN_APEX_Y_PX
FAN_HALF_ANGLE_RAD = math.asin((BMODE_X1_PX + 0.5 - FAN_APEX_X_PX) / FAN_OUTER_RADIUS_PX)


def _fan_mask() -> np.ndarray:
    """Boolean mask over the B-mode box of a curvilinear probe's sector (black beside it)."""
    xs = np.arange(BMODE_X0_PX, BMODE_X1_PX + 1, dtype=float)[None, :] - FAN_APEX_X_PX
    ys = np.arange(BMODE_Y0_PX, BMODE_Y1_PX + 1, dtype=float)[:, None] - FAN_APEX_Y_PX
    r = np.hypot(xs, ys)
    ang = np.abs(np.arctan2(xs, ys))
    return (r >= FAN_INNER_RADIUS_PX) & (r <= FAN_OUTER_RADIUS_PX) & (ang <= FAN_HALF_ANGLE_RAD)


def _draw_scanner_overlays(spec: SequenceSpec) -> np.ndarray:
    """A real scanner's layout: the depth ruler drawn on the image's right edge (its line and
    ticks touch the image), an annotation line and the orientation mark touching its top
    and left, a focus marker on the ruler, text elsewhere. A blurred threshold joins them all
    to the image, and the hull of that joins the black gap beside the image (or the sector)."""
    img = np.zeros((CANVAS_HEIGHT_PX, CANVAS_WIDTH_PX), np.uint8)
    aa = cv2.LINE_AA
    probe = "C5-2 3.5MHz" if spec.layout == "sector" else "L12-5 7.5MHz"
    cv2.putText(img, f"{probe} DEPTH 4.0cm", (10, 20), _FONT, 0.5, _WHITE, 1, aa)
    cv2.putText(img, f"HARD {spec.name.upper()}", (10, 468), _FONT, 0.4, _WHITE, 1, aa)
    # annotation touching the image top (its glyphs end on the row above the image)
    cv2.putText(img, "TIS0.4 MI0.9", (int(FAN_APEX_X_PX) - 50, BMODE_Y0_PX - 1), _FONT,
                0.4, _WHITE, 1, aa)
    cv2.circle(img, (BMODE_X0_PX - 3, BMODE_Y0_PX + 8), 3, _WHITE, -1, aa)
    x = BMODE_X1_PX + 1  # the ruler's line lies against the image
    cv2.line(img, (x, BMODE_Y0_PX), (x, BMODE_Y1_PX), _WHITE, 1)
    for k in range(0, 9):
        y = min(BMODE_Y0_PX + int(round(k * 5.0 / PIXEL_SPACING_MM)), BMODE_Y1_PX)
        length = 10 if k % 2 == 0 else 6
        cv2.line(img, (x, y), (x + length, y), _WHITE, 1)
        if k % 2 == 0 and k > 0:
            cv2.putText(img, str(k // 2), (x + 13, y + 4), _FONT, 0.35, _WHITE, 1, aa)
    yf = BMODE_Y0_PX + int(round(FOCUS_DEPTH_MM / PIXEL_SPACING_MM))
    tri = np.array([[x + 1, yf], [x + 9, yf - 5], [x + 9, yf + 5]], np.int32)
    cv2.fillPoly(img, [tri], _WHITE, aa)
    return img


def _layout_overlays(spec: SequenceSpec) -> np.ndarray:
    if spec.layout == "linear":
        return _draw_overlays(spec.name)
    return _draw_scanner_overlays(spec)


def image_area_mask(sequence: str) -> np.ndarray:
    """Boolean canvas mask of the scanner's image area (the B-mode box, or its sector)."""
    spec = _spec(sequence)
    mask = bmode_mask()
    if spec.layout == "sector":
        mask[BMODE_Y0_PX : BMODE_Y1_PX + 1, BMODE_X0_PX : BMODE_X1_PX + 1] = _fan_mask()
    return mask


# --------------------------------------------------------------------------- the renderer
class _Phantom:
    """Everything precomputed for one (sequence, seed); ``render(index)`` makes one frame."""

    def __init__(self, spec: SequenceSpec, seed: int) -> None:
        self.spec = spec
        self.seed = int(seed)
        rng = np.random.default_rng([self.seed, zlib.crc32(spec.name.encode())])
        self.truths = [spec.truths(i / spec.n_frames) for i in range(spec.n_frames)]
        if spec.tissue_follows:
            t0 = self.truths[0][0]
            shifts = [
                (int(round(t[0].cx_px - t0.cx_px)), int(round(t[0].cy_px - t0.cy_px)))
                for t in self.truths
            ]
        else:
            shifts = [(0, 0)] * spec.n_frames
        self.shifts = shifts
        pad_x = _PSF_HALF_X_PX + 2
        pad_y = _PSF_HALF_Y_PX + 2
        sx = [s[0] for s in shifts]
        sy = [s[1] for s in shifts]
        # field pixel (fx, fy) shows at canvas (fx - ox + shift_x, fy - oy + shift_y)
        self.ox = pad_x + max(sx) - BMODE_X0_PX
        self.oy = pad_y + max(sy) - BMODE_Y0_PX
        field_w = BMODE_WIDTH_PX + 2 * pad_x + max(sx) - min(sx)
        field_h = BMODE_HEIGHT_PX + 2 * pad_y + max(sy) - min(sy)
        scat = rng.standard_normal((field_h, field_w, 2), dtype=np.float32)
        self.scatterers = scat * np.float32(math.sqrt(0.5))  # unit-power complex field
        self.kx = cv2.getGaussianKernel(2 * _PSF_HALF_X_PX + 1, PSF_SIGMA_X_PX, cv2.CV_32F)
        self.ky = cv2.getGaussianKernel(2 * _PSF_HALF_Y_PX + 1, PSF_SIGMA_Y_PX, cv2.CV_32F)
        env = self._envelope(self.scatterers)
        self.gray_per_log10 = np.float32(20.0 * 255.0 / DYNAMIC_RANGE_DB)
        self.gray_offset = np.float32(MEDIAN_GRAY) - self.gray_per_log10 * np.float32(
            np.log10(np.median(env))
        )
        self.log_field = self._compress(env)
        depth_mm = np.arange(BMODE_HEIGHT_PX, dtype=np.float32) * np.float32(PIXEL_SPACING_MM)
        gain_db = -RESIDUAL_ATTENUATION_DB_PER_MM * depth_mm + FOCUS_GAIN_DB * np.exp(
            -0.5 * ((depth_mm - FOCUS_DEPTH_MM) / FOCUS_WIDTH_MM) ** 2
        )
        self.gain_gray = (gain_db * (255.0 / DYNAMIC_RANGE_DB)).astype(np.float32)[:, None]
        self.noise = (
            rng.standard_normal(
                (BMODE_HEIGHT_PX + _NOISE_MARGIN_PX, BMODE_WIDTH_PX + _NOISE_MARGIN_PX),
                dtype=np.float32,
            )
            * np.float32(NOISE_SIGMA_GRAY)
            + np.float32(0.5)  # rounds on the cast to uint8
        )
        self.overlays = _layout_overlays(spec)
        self._last_field: tuple[int, np.ndarray] = (0, self.scatterers)
        self.fan = _fan_mask() if spec.layout == "sector" else None

    def _envelope(self, scat: np.ndarray) -> np.ndarray:
        filt = cv2.sepFilter2D(scat, cv2.CV_32F, self.kx, self.ky, borderType=cv2.BORDER_REFLECT)
        return cv2.magnitude(filt[..., 0], filt[..., 1])

    def _compress(self, env: np.ndarray) -> np.ndarray:
        logs = np.log10(np.maximum(env, np.float32(1e-12)))
        return logs * self.gray_per_log10 + self.gray_offset

    def _field_at(self, index: int) -> np.ndarray:
        """The scatterers of frame ``index`` when the speckle decorrelates (AR(1) from frame
        0, each step's innovation seeded by its index; the last frame's field is kept, so
        playing in order costs one step a frame)."""
        r = np.float32(self.spec.speckle_correlation)
        k, scat = self._last_field
        if k > index:
            k, scat = 0, self.scatterers
        innovation = np.float32(math.sqrt(max(1.0 - float(r) ** 2, 0.0)))
        while k < index:
            k += 1
            rng = np.random.default_rng([self.seed, 11, k])
            w = rng.standard_normal(scat.shape, dtype=np.float32) * np.float32(math.sqrt(0.5))
            scat = scat * r + w * innovation
        self._last_field = (k, scat)
        return scat

    def render(self, index: int) -> tuple[np.ndarray, list[TargetTruth]]:
        truths = self.truths[index]
        shift_x, shift_y = self.shifts[index]
        fx0 = BMODE_X0_PX + self.ox - shift_x
        fy0 = BMODE_Y0_PX + self.oy - shift_y
        if self.spec.speckle_correlation >= 1.0:
            scat = self.scatterers
            img = self.log_field[fy0 : fy0 + BMODE_HEIGHT_PX, fx0 : fx0 + BMODE_WIDTH_PX].copy()
        else:
            scat = self._field_at(index)
            px, py = _PSF_HALF_X_PX, _PSF_HALF_Y_PX
            crop = scat[fy0 - py : fy0 + BMODE_HEIGHT_PX + py, fx0 - px : fx0 + BMODE_WIDTH_PX + px]
            img = self._compress(self._envelope(crop)[py:-py, px:-px])
        self._draw_targets(img, truths, fx0, fy0, scat)
        img = cv2.GaussianBlur(
            img, (5, 3), sigmaX=GRABBER_BLUR_SIGMA_X_PX, sigmaY=GRABBER_BLUR_SIGMA_Y_PX,
            borderType=cv2.BORDER_REFLECT,
        )
        rng = np.random.default_rng([self.seed, 7, index])
        nx, ny = (int(v) for v in rng.integers(0, _NOISE_MARGIN_PX, 2))
        img += self.noise[ny : ny + BMODE_HEIGHT_PX, nx : nx + BMODE_WIDTH_PX]
        img += self.gain_gray
        np.clip(img, 0.0, 255.0, out=img)
        canvas = self.overlays.copy()
        if self.fan is not None:  # black beside the sector, apart from the overlays
            box = canvas[BMODE_Y0_PX : BMODE_Y1_PX + 1, BMODE_X0_PX : BMODE_X1_PX + 1]
            box[self.fan] = img[self.fan]
        else:
            canvas[BMODE_Y0_PX : BMODE_Y1_PX + 1, BMODE_X0_PX : BMODE_X1_PX + 1] = img
        return canvas, list(truths)

    def _draw_targets(
        self, img: np.ndarray, truths: list[TargetTruth], fx0: int, fy0: int,
        scatterers: np.ndarray,
    ) -> None:
        """Re-simulate the window around all targets with their scatterers darkened."""
        if not truths:
            return
        boxes = []
        for t in truths:
            hx, hy = ellipse_half_extent_px(t)
            boxes.append((t.cx_px - hx, t.cy_px - hy, t.cx_px + hx, t.cy_px + hy))
        m = _WINDOW_MARGIN_PX
        x0 = max(int(math.floor(min(b[0] for b in boxes))) - m, BMODE_X0_PX)
        y0 = max(int(math.floor(min(b[1] for b in boxes))) - m, BMODE_Y0_PX)
        x1 = min(int(math.ceil(max(b[2] for b in boxes))) + m, BMODE_X1_PX)
        y1 = min(int(math.ceil(max(b[3] for b in boxes))) + m, BMODE_Y1_PX)
        if x1 < x0 or y1 < y0:
            return
        px, py = _PSF_HALF_X_PX, _PSF_HALF_Y_PX
        xs = np.arange(x0 - px, x1 + px + 1, dtype=np.float32)[None, :]
        ys = np.arange(y0 - py, y1 + py + 1, dtype=np.float32)[:, None]
        amp = np.ones((ys.shape[0], xs.shape[1]), np.float32)
        amplitudes = self.spec.amplitudes
        bright = [t for t in truths if amplitudes.get(t.kind, TARGET_AMPLITUDE) > 1.0]
        clear = np.ones_like(amp) if bright else None  # 1 off every dark target, 0 on one
        for t in truths:
            a = amplitudes.get(t.kind, TARGET_AMPLITUDE)
            if a > 1.0:
                continue
            cov = ellipse_coverage(t, xs, ys)
            darkening = _DARKENING if t.kind not in amplitudes else np.float32(1.0 - a)
            amp *= np.float32(1.0) - darkening * cov
            if clear is not None:
                clear *= np.float32(1.0) - cov
        for t in bright:
            gain = np.float32(amplitudes[t.kind] - 1.0)
            amp *= np.float32(1.0) + gain * ellipse_coverage(t, xs, ys) * clear
        # canvas (x, y) -> field (x - BMODE_X0 + fx0, y - BMODE_Y0 + fy0)
        sx0 = x0 - px - BMODE_X0_PX + fx0
        sy0 = y0 - py - BMODE_Y0_PX + fy0
        scat = scatterers[sy0 : sy0 + amp.shape[0], sx0 : sx0 + amp.shape[1]] * amp[..., None]
        env = self._envelope(scat)[py:-py, px:-px]
        img[y0 - BMODE_Y0_PX : y1 - BMODE_Y0_PX + 1, x0 - BMODE_X0_PX : x1 - BMODE_X0_PX + 1] = (
            self._compress(env)
        )


@lru_cache(maxsize=4)
def _phantom(sequence: str, seed: int) -> _Phantom:
    return _Phantom(_spec(sequence), seed)


def render(sequence: str, index: int, seed: int = 1) -> tuple[np.ndarray, list[TargetTruth]]:
    """Frame ``index`` of ``sequence``: (640x480 uint8 canvas, truth per target).

    Deterministic: the same arguments give identical bytes. Raises SourceError for an unknown
    sequence or an index outside 0..sequence_length-1.
    """
    spec = _spec(sequence)
    _check_index(spec, index)
    return _phantom(spec.name, int(seed)).render(int(index))


def overlay_image(sequence: str) -> np.ndarray:
    """The canvas with only the scanner overlays (black elsewhere), as every frame shows it."""
    return _layout_overlays(_spec(sequence))


def bmode_mask() -> np.ndarray:
    """Boolean canvas mask of the B-mode image area."""
    mask = np.zeros((CANVAS_HEIGHT_PX, CANVAS_WIDTH_PX), bool)
    mask[BMODE_Y0_PX : BMODE_Y1_PX + 1, BMODE_X0_PX : BMODE_X1_PX + 1] = True
    return mask


# --------------------------------------------------------------------------- the frame source
def latest_due(t0_s: float, fps: float, next_seq: int) -> int:
    """The frame count to deliver on a frame clock started at ``t0_s``: ``next_seq``, or the
    latest one due if the reader is late (the latest frame wins: nobody read the others)."""
    return max(next_seq, int(math.floor((time.monotonic() - t0_s) * fps)))


def wait_due(t0_s: float, fps: float, seq: int, timeout_s: float) -> bool:
    """Wait until frame ``seq`` falls due; False (after waiting ``timeout_s``) if it does
    not within ``timeout_s``. A simulated source's pacing: the frame clock is the point."""
    wait_s = t0_s + seq / fps - time.monotonic()
    if wait_s > max(timeout_s, 0.0):
        time.sleep(max(timeout_s, 0.0))
        return False
    if wait_s > 0:
        time.sleep(wait_s)
    return True


class PhantomSource:
    """FrameSource that plays a phantom sequence, optionally paced like a real scanner.

    With ``realtime`` frames fall due on a fixed clock at ``fps`` (started by ``open``), as a
    scanner produces them whether or not anyone reads: a late reader gets the newest due frame,
    and the skipped ones show as gaps in ``Frame.seq`` (and the motion follows wall time).
    Without ``realtime`` every frame is delivered in turn as fast as asked for.
    ``Frame.meta`` holds ``sequence``, ``index`` (frame within the sequence) and ``seed``.
    """

    def __init__(
        self,
        sequence: str = "lateral",
        seed: int = 1,
        loop: bool = True,
        realtime: bool = True,
        fps: float = DEFAULT_FPS,
    ) -> None:
        self._spec = _spec(sequence)
        if not (isinstance(fps, int | float) and math.isfinite(fps) and fps > 0):
            raise SourceError(f"phantom: fps must be a positive number, got {fps!r}")
        self.sequence = self._spec.name
        self.seed = int(seed)
        self.loop = bool(loop)
        self.realtime = bool(realtime)
        self.fps = float(fps)
        self.name = f"phantom:{self.sequence}"
        self._phantom: _Phantom | None = None
        self._t0_s = 0.0
        self._next = 0  # the next frame count (seq) to deliver

    def open(self) -> None:
        """Prepare the sequence (speckle field, overlays) and start the frame clock."""
        self._phantom = _phantom(self.sequence, self.seed)
        self._next = 0
        self._t0_s = time.monotonic()
        log.info("phantom source %s open (seed %d, %s)", self.sequence, self.seed,
                 f"{self.fps:g} fps" if self.realtime else "as fast as read")

    def read(self, timeout_s: float) -> Frame | None:
        """The next frame, or None if none falls due within ``timeout_s``; EOFError at the end."""
        if self._phantom is None:
            raise SourceError(f"phantom source {self.sequence!r} is not open")
        n = self._spec.n_frames
        seq = latest_due(self._t0_s, self.fps, self._next) if self.realtime else self._next
        if not self.loop and seq >= n:
            raise EOFError(f"phantom sequence {self.sequence!r} ended after {n} frames")
        if self.realtime and not wait_due(self._t0_s, self.fps, seq, timeout_s):
            return None
        index = seq % n
        image, truth = self._phantom.render(index)
        self._next = seq + 1
        return Frame(
            image=image, seq=seq, t_capture_s=time.monotonic(), truth=truth,
            meta={"sequence": self.sequence, "index": index, "seed": self.seed},
        )

    def close(self) -> None:
        """Stop delivering frames; idempotent."""
        self._phantom = None


# the hard cases (motion, neighbours, contrast, size, scanner layouts) script themselves on
# the classes above
from daemon.drivers.phantom.cases import HARD_CASES  # noqa: E402
