"""A synthetic N-wire phantom: bright wire cross-sections at known spacings and known mm/px.

For the calibration tests and the technician's self-test. The picture imitates a scanner's
video output: a rectangular B-mode region (dark water with Rayleigh speckle-like noise) on a
black canvas with white overlays around it (text, logo box, orientation dot, depth scale with
tick marks, focus triangle), and the wires as bright blobs (a Gaussian point-spread function,
wider laterally than axially, as real scanners image a thin wire). Options add what makes real
pictures hard: missing wires, extra reflections (reverberations below a wire and stray bright
specks), a slight tilt of the phantom and machining errors of the wire positions.

Coordinates are canvas pixels, x right, y down, integer coordinates at pixel centres; the
truth is the exact sub-pixel centre of every rendered wire.

``python -m tools.nwire_phantom OUT.png --pattern horizontal --mm-per-px 0.24`` writes one.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from tools.nwire import DEFAULT_SPACING_MM, PATTERNS, Pattern

#: the phantom's step between consecutive wires (dx_mm, dy_mm) per pattern
DEFAULT_STEP_MM: dict[str, tuple[float, float]] = {
    p: (x or 0.0, y or 0.0) for p, (x, y) in DEFAULT_SPACING_MM.items()
}

#: B-mode region of the default 640x480 canvas: x0, y0, x1, y1 inclusive
DEFAULT_REGION_PX: tuple[int, int, int, int] = (96, 40, 543, 447)


@dataclass(frozen=True)
class PhantomSpec:
    """What to draw. Spacings in mm, pixel size in mm/px, region in canvas pixels."""

    pattern: Pattern = "horizontal"
    sx_mm_per_px: float = 0.24
    sy_mm_per_px: float | None = None  # None: square pixels (= sx)
    step_mm: tuple[float, float] | None = None  # None: DEFAULT_STEP_MM[pattern]
    n_wires: int | None = None  # None: as many as fit, at most 9
    missing: tuple[int, ...] = ()  # indices of wires not drawn
    extra_reflections: int = 0  # reverberations below wires and stray specks
    tilt_deg: float = 0.0  # in-plane rotation of the phantom
    position_jitter_mm: float = 0.0  # machining error of each wire position (sd)
    overlays: bool = True
    canvas_px: tuple[int, int] = (640, 480)  # width, height
    region_px: tuple[int, int, int, int] = DEFAULT_REGION_PX
    water_level: float = 22.0  # mean gray of the speckle background
    wire_gain: float = 190.0  # peak gray of a wire above the background
    psf_mm: tuple[float, float] = (0.6, 0.3)  # Gaussian sd of a wire image, lateral, axial
    offset_mm: tuple[float, float] = (0.0, 0.0)  # shift of the pattern from the region centre
    seed: int = 0

    @property
    def sy(self) -> float:
        return self.sx_mm_per_px if self.sy_mm_per_px is None else self.sy_mm_per_px

    @property
    def step(self) -> tuple[float, float]:
        return self.step_mm if self.step_mm is not None else DEFAULT_STEP_MM[self.pattern]


@dataclass(frozen=True)
class NWirePhantom:
    """One rendered picture and its truth."""

    image: np.ndarray  # uint8, (height, width)
    wires_px: np.ndarray  # (n, 2) x, y of the wires drawn
    extras_px: np.ndarray  # (m, 2) x, y of the extra reflections drawn
    spec: PhantomSpec = field(repr=False)

    @property
    def sx_mm_per_px(self) -> float:
        return self.spec.sx_mm_per_px

    @property
    def sy_mm_per_px(self) -> float:
        return self.spec.sy


def wire_offsets_mm(spec: PhantomSpec) -> np.ndarray:
    """Positions (n, 2) of all wires in mm, relative to the pattern centre, before tilt."""
    dx, dy = spec.step
    n = spec.n_wires if spec.n_wires is not None else _wires_that_fit(spec)
    k = np.arange(n, dtype=float) - (n - 1) / 2.0
    return np.stack([k * dx, k * dy], axis=1)


def _wires_that_fit(spec: PhantomSpec) -> int:
    x0, y0, x1, y1 = spec.region_px
    width_mm = (x1 - x0 - 40) * spec.sx_mm_per_px
    height_mm = (y1 - y0 - 40) * spec.sy
    dx, dy = spec.step
    fit = [width_mm / dx if dx else math.inf, height_mm / dy if dy else math.inf]
    return int(max(2, min(9, math.floor(min(fit)) + 1)))


def render(spec: PhantomSpec) -> NWirePhantom:
    """Draw the phantom described by ``spec`` (deterministic for a given seed)."""
    rng = np.random.default_rng(spec.seed)
    w, h = spec.canvas_px
    x0, y0, x1, y1 = spec.region_px
    if not (0 <= x0 < x1 < w and 0 <= y0 < y1 < h):
        raise ValueError(f"region {spec.region_px} does not fit the canvas {spec.canvas_px}")
    sx, sy = spec.sx_mm_per_px, spec.sy

    offsets = wire_offsets_mm(spec)
    if spec.position_jitter_mm > 0:
        offsets = offsets + rng.normal(0.0, spec.position_jitter_mm, offsets.shape)
    t = math.radians(spec.tilt_deg)
    rot = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    offsets = offsets @ rot.T
    cx = (x0 + x1) / 2.0 + spec.offset_mm[0] / sx
    cy = (y0 + y1) / 2.0 + spec.offset_mm[1] / sy
    all_px = np.stack([cx + offsets[:, 0] / sx, cy + offsets[:, 1] / sy], axis=1)
    inside = (
        (all_px[:, 0] >= x0 + 8) & (all_px[:, 0] <= x1 - 8)
        & (all_px[:, 1] >= y0 + 8) & (all_px[:, 1] <= y1 - 8)
    )
    if not inside.all():
        raise ValueError(
            f"{int((~inside).sum())} of {len(all_px)} wires fall outside the region "
            f"{spec.region_px}: fewer wires, a smaller spacing or a larger mm/px"
        )
    keep = np.ones(len(all_px), bool)
    keep[[i for i in spec.missing if 0 <= i < len(all_px)]] = False
    wires = all_px[keep]

    region_h, region_w = y1 - y0 + 1, x1 - x0 + 1
    field_ = _speckle(rng, region_h, region_w, spec.water_level)
    sig_x, sig_y = spec.psf_mm[0] / sx, spec.psf_mm[1] / sy
    # attenuation: deeper wires come out somewhat weaker
    for x, y in wires:
        gain = spec.wire_gain * (1.0 - 0.25 * (y - y0) / region_h)
        _add_gaussian(field_, x - x0, y - y0, sig_x, sig_y, gain)

    extras = _extra_positions(rng, spec, all_px, wires)
    for i, (x, y) in enumerate(extras):
        gain = spec.wire_gain * (0.7 if i % 2 == 0 else 0.85)
        _add_gaussian(field_, x - x0, y - y0, sig_x * 1.1, sig_y * 1.1, gain)

    canvas = np.zeros((h, w), np.uint8)
    canvas[y0 : y1 + 1, x0 : x1 + 1] = np.clip(field_, 0, 255).astype(np.uint8)
    if spec.overlays:
        _draw_overlays(canvas, spec)
    return NWirePhantom(canvas, wires, np.asarray(extras, float).reshape(-1, 2), spec)


def _speckle(rng: np.random.Generator, h: int, w: int, level: float) -> np.ndarray:
    """Rayleigh-distributed amplitude of a smoothed complex Gaussian field (fully developed
    speckle), laterally longer grains than axially, scaled to mean ``level``."""
    re = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 1.6, 0.8)
    im = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 1.6, 0.8)
    amp = np.sqrt(re * re + im * im)
    return amp * (level / float(amp.mean()))


def _add_gaussian(img: np.ndarray, x: float, y: float, sx: float, sy: float, gain: float) -> None:
    h, w = img.shape
    rx, ry = int(math.ceil(5 * sx)) + 1, int(math.ceil(5 * sy)) + 1
    xa, xb = max(0, int(x) - rx), min(w, int(x) + rx + 1)
    ya, yb = max(0, int(y) - ry), min(h, int(y) + ry + 1)
    if xa >= xb or ya >= yb:
        return
    gx = np.exp(-0.5 * ((np.arange(xa, xb) - x) / sx) ** 2)
    gy = np.exp(-0.5 * ((np.arange(ya, yb) - y) / sy) ** 2)
    img[ya:yb, xa:xb] += gain * np.outer(gy, gx).astype(np.float32)


def _extra_positions(
    rng: np.random.Generator, spec: PhantomSpec, all_px: np.ndarray, wires: np.ndarray
) -> list[tuple[float, float]]:
    """Half reverberations (2.5-3.5 mm below a drawn wire), half stray specks at least 4 mm
    from every wire position, all inside the region."""
    x0, y0, x1, y1 = spec.region_px
    sx, sy = spec.sx_mm_per_px, spec.sy
    out: list[tuple[float, float]] = []
    tries = 0
    while len(out) < spec.extra_reflections and tries < 10000:
        tries += 1
        if len(out) % 2 == 0 and len(wires):
            wx, wy = wires[rng.integers(len(wires))]
            p = (wx + rng.normal(0, 0.3) / sx, wy + rng.uniform(2.5, 3.5) / sy)
        else:
            p = (rng.uniform(x0 + 12, x1 - 12), rng.uniform(y0 + 12, y1 - 12))
            d_mm = np.hypot((all_px[:, 0] - p[0]) * sx, (all_px[:, 1] - p[1]) * sy)
            if d_mm.min() < 4.0:
                continue
        if not (x0 + 10 <= p[0] <= x1 - 10 and y0 + 10 <= p[1] <= y1 - 10):
            continue
        if any(math.hypot((p[0] - q[0]) * sx, (p[1] - q[1]) * sy) < 4.0 for q in out):
            continue
        out.append((float(p[0]), float(p[1])))
    return out


def _draw_overlays(canvas: np.ndarray, spec: PhantomSpec) -> None:
    """Scanner-style annotations on the black canvas, none touching the region."""
    x0, y0, x1, y1 = spec.region_px
    h, w = canvas.shape
    font = cv2.FONT_HERSHEY_SIMPLEX
    depth_cm = (y1 - y0 + 1) * spec.sy / 10.0
    cv2.putText(canvas, f"L38 7MHz DEPTH {depth_cm:.1f}cm", (8, 18), font, 0.45, 255, 1)
    cv2.putText(canvas, "NWIRE CAL", (8, 34), font, 0.35, 200, 1)
    cv2.putText(canvas, "GAIN 52 DR 60 FR 25", (8, h - 8), font, 0.35, 230, 1)
    cv2.rectangle(canvas, (w - 80, 6), (w - 10, 26), 255, 1)
    cv2.putText(canvas, "SIM", (w - 60, 22), font, 0.4, 255, 1)
    # orientation dot: a bright round dot just outside the region's top-left corner
    cv2.circle(canvas, (x0 - 9, y0 + 6), 3, 255, -1)
    # depth scale: a tick every 5 mm, a bright square every 10 mm, labels in cm
    sx_scale = x1 + 8
    if sx_scale + 20 < w:
        mm = 0.0
        while True:
            y = int(round(y0 + mm / spec.sy))
            if y > y1:
                break
            if int(round(mm)) % 10 == 0:
                cv2.rectangle(canvas, (sx_scale, y - 1), (sx_scale + 2, y + 1), 255, -1)
                if mm > 0:
                    cv2.putText(canvas, f"{int(mm // 10)}", (sx_scale + 8, y + 4), font, 0.3, 220)
            else:
                cv2.line(canvas, (sx_scale, y), (sx_scale + 4, y), 200, 1)
            mm += 5.0
        yf = (y0 + y1) // 2
        tri = np.array([[sx_scale + 28, yf], [sx_scale + 34, yf - 4], [sx_scale + 34, yf + 4]])
        cv2.fillPoly(canvas, [tri.astype(np.int32)], 255)
    # gray bar on the left
    if x0 > 30:
        bar = np.linspace(255, 0, max(1, min(120, y1 - y0)), dtype=np.float32)
        canvas[y0 : y0 + len(bar), 10:18] = bar[:, None].astype(np.uint8)


def main(argv: list[str] | None = None) -> int:
    """Write one phantom picture (and print its truth) for training or a manual test."""
    p = argparse.ArgumentParser(prog="python -m tools.nwire_phantom", description=__doc__)
    p.add_argument("out", help="output image file (.png)")
    p.add_argument("--pattern", choices=PATTERNS, default="horizontal")
    p.add_argument("--mm-per-px", type=float, default=0.24, help="sx (and sy unless given)")
    p.add_argument("--sy-mm-per-px", type=float, default=None)
    p.add_argument("--missing", type=int, nargs="*", default=[])
    p.add_argument("--extra", type=int, default=0, help="extra reflections")
    p.add_argument("--tilt-deg", type=float, default=0.0)
    p.add_argument("--no-overlays", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    spec = PhantomSpec(
        pattern=a.pattern,
        sx_mm_per_px=a.mm_per_px,
        sy_mm_per_px=a.sy_mm_per_px,
        missing=tuple(a.missing),
        extra_reflections=a.extra,
        tilt_deg=a.tilt_deg,
        overlays=not a.no_overlays,
        seed=a.seed,
    )
    ph = render(spec)
    if not cv2.imwrite(a.out, ph.image):
        p.error(f"{a.out}: cannot write image")
    print(f"{a.out}: {a.pattern}, sx {spec.sx_mm_per_px} sy {spec.sy} mm/px, "
          f"{len(ph.wires_px)} wires, {len(ph.extras_px)} extra reflections")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
