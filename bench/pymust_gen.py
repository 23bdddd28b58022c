"""Held-out pymust-simulated sequences, harder than the shipped samples, in their exact format.

    /work/pmenv/bin/python bench/pymust_gen.py [--set 1|2|3|4] [--out DIR] [CASE ...]
    python bench/pymust_gen.py [--out DIR] --trim NAME FIRST COUNT   (tests/data/pymust_eval)
    /work/pmenv/bin/python bench/pymust_gen.py --check DEPTH_MM       (the model against SIMUS)

An offline tool: it runs only where pymust (LGPL) is installed, in its own venv, never as a
dependency of the product or of its test/bench extras. Writes, per case, into DIR
(default /work/pymust_eval): ``NN_name.avi`` (FFV1, gray, 25 fps), ``NN_name/truth.json``
(per-frame polygons, area, centroid, moments, ellipse, as ``pymust_sample``) and
``NN_name/frame_0000.png``. ``--set 2`` (CASES2, default DIR /work/pymust_eval2, 47 cases,
about 7 min on two processes): dark neighbours (r 1.5-4.5 mm, x0.01-x0.35) touching or
overlapping round and three-lobed targets on every side, some drifting past, in or away; small
targets (r 0.8-1.5 mm, x0.05 / x0.15, frozen or rho 0.8, still or moving, 10-30 mm deep); faint
targets (x0.3 / x0.4) moving 6-10 px a frame. ``--set 3`` (CASES3, /work/pymust_eval3, 24
cases, about 2 min): what sets 1 and 2 leave out (x0.45-x0.56 contrast, 12-16 px a frame in
every direction, turning and pulsing shapes, targets near the B-mode region's sides, a 7 mm
target, a neighbour at the leading edge of fast motion, two targets moving fast). ``--set 4``
(CASES4, /work/pymust_pop, 80 cases, about 1 min): still faint or small targets (r 1.5-4 mm,
x0.05-x0.45) drawn at random, 6 frames each: how often such a contour is valid and wrong.
``--set 5`` (CASES5, /work/pymust_nbpop, 60 cases, about 1 min): round, elliptical or lobed
targets with a disc touching or overlapping them, drawn at random, 10 frames each.
``--draw N --out DIR`` (sets 4 and 5): another draw of the population, with speckle of its
own; ``--set 4 --draw 8 --out /work/pymust_pop2`` and ``--set 5 --draw 12 --out
/work/pymust_nbpop2`` are the fresh draws no rule was tuned on.

Image formation. The compounded point-spread function is pymust's own: SIMUS (2-D, L11-5v
type array widened to 192 elements, 7.6 MHz) for one scatterer at each of several depths,
7 plane waves -9..+9 deg, delay-and-sum with ``pymust.dasmtx`` (f-number 1.2) onto a
0.05 mm grid, coherently compounded. The field's IQ image is the scatterer map (22 / mm^2,
Gaussian reflection coefficients, x0.05 inside the targets, masked with the exact curves)
convolved with that PSF, blended linearly between the simulated depths. SIMUS is linear in
the scatterers, so this is exact up to the PSF's shift-variance (``--check 20``: envelope
correlation 0.994 with full SIMUS on a 4 x 4 mm patch at 20 mm, between the PSF depths 12 and
24 mm; log-envelope 0.946; that SIMUS run took 380 s for 370 scatterers on the loaded
machine). The shipped samples ran SIMUS on every scatterer (~100 s per sequence on an idle
core); here one plane wave over 2200 scatterers took 46 s, so a full field would take hours,
while the model takes seconds a field. Then, as the samples: envelope, depth gain from the
background median, 45 dB log compression, paste onto the 640x480 canvas (B-mode region
384x400 at x0=112, y0=48), the shipped sample's scanner overlays, grabber blur (sigma 0.7 x,
0.3 y), +2 pedestal, noise sigma 1.5.

Frozen speckle (as the samples): one field per sequence, cropped at integer-pixel offsets.
Cases with ``rho < 1`` or drifting / pulsing shapes simulate every frame on its own: the
scatterers' Gaussians an AR(1) process of correlation rho frame to frame (out-of-plane
motion), the shapes where they are at that frame.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

try:
    import cv2
    import numpy as np
except ImportError as _err:  # run outside its venv: one line, no traceback
    sys.exit(f"pymust_gen: {_err.name} is not installed here (an offline tool: run it with "
             "/work/pmenv/bin/python, see its docstring)")

OUT = Path("/work/pymust_eval")
SAMPLE_FRAME = Path("/work/shared/data/pymust_sample/sample01_irregular/frame_0000.png")
W, H = 640, 480
X0, Y0, BW, BH = 112, 48, 384, 400
PX_MM = 0.1
FINE = 2  # scatterer grid: 0.05 mm
DENSITY_PER_MM2 = 22.0
RC_INSIDE = 0.05
DR_DB = 45.0
BG_GRAY = 113.0  # the shipped samples' background median grey
ANGLES_DEG = (-9, -6, -3, 0, 3, 6, 9)
PSF_DEPTHS_MM = (4.0, 12.0, 24.0, 36.0, 48.0, 62.0)
PSF_LAT_MM, PSF_UP_MM, PSF_DOWN_MM = 2.5, 1.5, 7.0
SEED = 20261216
PAD = 16  # px of simulated field around every window (the PSF's reach)
N_POLY = 512


@dataclass(frozen=True)
class Shape:
    """A region of the field (field mm, x right, z down): an ellipse or a star curve."""

    x_mm: float
    z_mm: float
    a_mm: float
    b_mm: float
    angle_deg: float = 0.0  # CCW on screen
    rc: float = RC_INSIDE  # reflectivity factor inside
    kind: str = "target"  # target / neighbour / bright
    lobes: tuple[float, ...] = ()  # star: r(phi) = a (1 + sum c_k cos(k phi)), k = 1..
    drift_mm: tuple[float, float] = (0.0, 0.0)  # motion against target 0, mm per frame
    pulse: float = 0.0  # relative amplitude of the b-axis' sine over the sequence
    spin_deg: float = 0.0  # rotation, degrees per frame (CCW on screen)

    def at(self, k: int, n: int) -> Shape:
        """The shape at frame k of n (its drift and pulsation applied)."""
        if not self.pulse and not self.spin_deg and self.drift_mm == (0.0, 0.0):
            return self
        b = self.b_mm * (1 + self.pulse * math.sin(2 * math.pi * k / max(n - 1, 1)))
        return replace(self, x_mm=self.x_mm + k * self.drift_mm[0],
                       z_mm=self.z_mm + k * self.drift_mm[1], b_mm=b,
                       angle_deg=self.angle_deg + k * self.spin_deg)

    def radius_mm(self, phi: np.ndarray) -> np.ndarray:
        """Polar radius of the curve at angle phi (shape frame)."""
        if self.lobes:
            r = np.ones_like(phi)
            for k, c in enumerate(self.lobes, start=1):
                r = r + c * np.cos(k * phi)
            return self.a_mm * r
        return self.a_mm * self.b_mm / np.hypot(self.b_mm * np.cos(phi), self.a_mm * np.sin(phi))

    def inside(self, x_mm: np.ndarray, z_mm: np.ndarray) -> np.ndarray:
        t = math.radians(self.angle_deg)
        dx, dz = x_mm - self.x_mm, z_mm - self.z_mm
        u = dx * math.cos(t) - dz * math.sin(t)  # along the a-axis (CCW on screen: up)
        v = -dx * math.sin(t) - dz * math.cos(t)
        return np.hypot(u, v) <= self.radius_mm(np.arctan2(v, u))

    def outline_mm(self, n: int = 8192) -> np.ndarray:
        phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
        r = self.radius_mm(phi)
        u, v = r * np.cos(phi), r * np.sin(phi)
        t = math.radians(self.angle_deg)
        x = self.x_mm + u * math.cos(t) - v * math.sin(t)
        z = self.z_mm - u * math.sin(t) - v * math.cos(t)
        return np.stack([x, z], axis=1)


@dataclass(frozen=True)
class Case:
    """One sequence: shapes in a field, and the screen motion of the whole field per frame."""

    name: str
    description: str
    shapes: tuple[Shape, ...]
    frames: int = 32
    motion: str = "cycle"  # cycle: raised cosine there and back; ramp: raised cosine one way;
    # constant: constant velocity from the first frame
    peak_px: float = 0.0  # peak speed, px per frame
    direction: tuple[float, float] = (0.0, 1.0)  # screen (dx, dy), first leg
    start_px: tuple[float, float] = (0.0, 0.0)  # target 0's screen offset from the centre
    rho: float = 1.0  # speckle correlation from frame to frame (< 1: out-of-plane motion)
    extras: dict = field(default_factory=dict)
    targets_on_top: bool = False  # a target's reflectivity replaces an overlapping shape's
    # (set 2: the truth polygon's interior is uniform); False: the factors multiply (set 1)

    @property
    def per_frame(self) -> bool:
        """Each frame simulated on its own (decorrelating speckle or shapes that change)."""
        return self.rho < 1.0 or any(s.pulse or s.spin_deg or s.drift_mm != (0.0, 0.0)
                                     for s in self.shapes)

    def shapes_at(self, k: int) -> tuple[Shape, ...]:
        return tuple(s.at(k, self.frames) for s in self.shapes)


def _target(a: float, b: float | None = None, **kw) -> Shape:
    return Shape(0.0, 0.0, a, a if b is None else b, **kw)


DEPTH = "in depth, down then back up (raised-cosine cycle)"
CASES: dict[str, Case] = {c.name: c for c in (
    Case("depth_8", f"round target r 3.5 mm moving {DEPTH}, peak 8 px/frame",
         (_target(3.5),), 36, "cycle", 8.0, (0, 1), (0, -50)),
    Case("depth_12", f"round target r 3.5 mm moving {DEPTH}, peak 12 px/frame",
         (_target(3.5),), 36, "cycle", 12.0, (0, 1), (0, -70)),
    Case("neighbour_overlap", "round target r 3.5 mm; a dark disc r 2.5 mm (x0.05) "
         "overlapping its right edge by 0.8 mm; slow depth motion (cycle, peak 3 px/frame)",
         (_target(3.5), Shape(5.2, 0.0, 2.5, 2.5, kind="neighbour")), 32, "cycle", 3.0,
         (0, 1), (0, -20)),
    Case("contrast_0.2", "round target r 3.5 mm, inside reflectivity x0.2 (grey contrast "
         "about -12 dB, CNR 2.0, on frame 0); depth cycle, peak 5 px/frame",
         (_target(3.5, rc=0.2),), 32, "cycle", 5.0, (0, 1), (0, -35)),
    Case("radius_1.0", "small round target r 1.0 mm; lateral cycle, peak 3 px/frame",
         (_target(1.0),), 32, "cycle", 3.0, (1, 0), (-20, 0)),
    Case("depth_5", f"round target r 3.5 mm moving {DEPTH}, peak 5 px/frame",
         (_target(3.5),), 36, "cycle", 5.0, (0, 1), (0, -35)),
    Case("lateral_8", "round target r 3.5 mm moving right then back left (raised-cosine "
         "cycle), peak 8 px/frame", (_target(3.5),), 36, "cycle", 8.0, (1, 0), (-50, 0)),
    Case("oblique_6", "ellipse 4 x 3 mm tilted 20 deg, constant velocity 6 px/frame down "
         "and to the left (45 deg) from the first frame", (_target(4.0, 3.0, angle_deg=20),),
         30, "constant", 6.0, (-0.7071, 0.7071), (60, -60)),
    Case("neighbour_touch", "round target r 3.5 mm; a dark disc r 2.5 mm (x0.05) touching "
         "its lower-left edge; depth cycle, peak 3 px/frame",
         (_target(3.5), Shape(-4.243, 4.243, 2.5, 2.5, kind="neighbour")), 32, "cycle", 3.0,
         (0, 1), (0, -20)),
    Case("bright_edge", "round target r 3.5 mm; a bright band (x4 reflectivity, 1.2 x 6 mm, "
         "tilted 60 deg) over its upper-right edge; depth cycle, peak 3 px/frame",
         (_target(3.5), Shape(2.5, -2.5, 3.0, 0.6, angle_deg=-45, rc=4.0, kind="bright")),
         32, "cycle", 3.0, (0, 1), (0, -20)),
    Case("contrast_0.35", "round target r 3.5 mm, inside reflectivity x0.35 (grey contrast "
         "about -9 dB, CNR 1.3, on frame 0); depth cycle, peak 3 px/frame",
         (_target(3.5, rc=0.35),), 32, "cycle", 3.0, (0, 1), (0, -20)),
    Case("radius_1.5", "small round target r 1.5 mm; depth cycle, peak 3 px/frame",
         (_target(1.5),), 32, "cycle", 3.0, (0, 1), (0, -20)),
    Case("vessel", "elongated ellipse 6 x 1.6 mm (vessel-like), tilted 8 deg; lateral "
         "cycle, peak 5 px/frame", (_target(6.0, 1.6, angle_deg=8),), 32, "cycle", 5.0,
         (1, 0), (-35, 0)),
    Case("two_close", "two round targets r 3.0 mm and 2.5 mm side by side, edges 1.2 mm "
         "apart (both tracked: targets 0 and 1); depth cycle, peak 4 px/frame",
         (_target(3.0), Shape(6.7, 0.4, 2.5, 2.5)), 32, "cycle", 4.0, (0, 1), (-30, -25)),
    # each frame simulated on its own: speckle decorrelating (out-of-plane motion), shapes
    # that move against each other or change
    Case("decor_depth_8", f"as depth_8, speckle correlation 0.8 frame to frame; {DEPTH}",
         (_target(3.5),), 36, "cycle", 8.0, (0, 1), (0, -50), rho=0.8),
    Case("decor_lateral_8", "as lateral_8, speckle correlation 0.8 frame to frame",
         (_target(3.5),), 36, "cycle", 8.0, (1, 0), (-50, 0), rho=0.8),
    Case("decor_depth_12", f"as depth_12, speckle correlation 0.8 frame to frame; {DEPTH}",
         (_target(3.5),), 36, "cycle", 12.0, (0, 1), (0, -70), rho=0.8),
    Case("decor_still", "still round target r 3.5 mm, speckle correlation 0.5 frame to "
         "frame (boiling speckle)", (_target(3.5),), 28, "constant", 0.0, rho=0.5),
    Case("decor_contrast_0.2", "as contrast_0.2 (x0.2 inside), speckle correlation 0.8",
         (_target(3.5, rc=0.2),), 32, "cycle", 5.0, (0, 1), (0, -35), rho=0.8),
    Case("decor_radius_1.5", "as radius_1.5, speckle correlation 0.8",
         (_target(1.5),), 32, "cycle", 3.0, (0, 1), (0, -20), rho=0.8),
    Case("neighbour_approach", "round target r 3.5 mm; a dark disc r 3.5 mm starting 2 mm "
         "right of its edge drifts left 0.1 mm/frame into a 1.1 mm overlap; slow depth "
         "cycle (peak 2 px/frame), speckle correlation 0.9",
         (_target(3.5), Shape(9.0, 0.0, 3.5, 3.5, kind="neighbour", drift_mm=(-0.1, 0.0))),
         32, "cycle", 2.0, (0, 1), (-30, -15), rho=0.9),
    Case("neighbour_overlap_big", "round target r 3.5 mm; a dark disc r 3.5 mm overlapping "
         "its lower edge by 0.8 mm; depth cycle, peak 5 px/frame",
         (_target(3.5), Shape(0.0, 6.2, 3.5, 3.5, kind="neighbour")), 32, "cycle", 5.0,
         (0, 1), (0, -60)),
    Case("vessel_pulse", "vessel-like ellipse 6 x 1.8 mm whose diameter pulses +-20 % "
         "(one sine over the sequence); lateral cycle, peak 3 px/frame, speckle "
         "correlation 0.9", (_target(6.0, 1.8, pulse=0.2),), 32, "cycle", 3.0, (1, 0),
         (-20, 0), rho=0.9),
    Case("neighbour_above_overlap", "round target r 3.5 mm; a dark disc r 3.5 mm overlapping "
         "its upper edge by 0.8 mm; depth cycle, peak 5 px/frame",
         (_target(3.5), Shape(0.0, -6.2, 3.5, 3.5, kind="neighbour")), 32, "cycle", 5.0,
         (0, 1), (0, 0)),
    Case("neighbour_below_touch", "round target r 3.5 mm; a dark disc r 3.5 mm touching its "
         "lower edge; depth cycle, peak 5 px/frame",
         (_target(3.5), Shape(0.0, 7.0, 3.5, 3.5, kind="neighbour")), 32, "cycle", 5.0,
         (0, 1), (0, -60)),
    Case("neighbour_side_overlap_big", "round target r 3.5 mm; a dark disc r 3.5 mm "
         "overlapping its right edge by 0.8 mm; depth cycle, peak 5 px/frame",
         (_target(3.5), Shape(6.2, 0.0, 3.5, 3.5, kind="neighbour")), 32, "cycle", 5.0,
         (0, 1), (-40, -35)),
    Case("neighbour_above_touch", "round target r 3.5 mm; a dark disc r 3.5 mm touching its "
         "upper edge; depth cycle, peak 5 px/frame",
         (_target(3.5), Shape(0.0, -7.0, 3.5, 3.5, kind="neighbour")), 32, "cycle", 5.0,
         (0, 1), (0, 0)),
    Case("neighbour_above_small", "round target r 3.5 mm; a dark disc r 2.5 mm overlapping "
         "its upper edge by 0.8 mm; depth cycle, peak 5 px/frame",
         (_target(3.5), Shape(0.0, -5.2, 2.5, 2.5, kind="neighbour")), 32, "cycle", 5.0,
         (0, 1), (0, 0)),
    Case("neighbour_upper_left_overlap", "round target r 3.5 mm; a dark disc r 3.5 mm "
         "overlapping its upper-left edge (45 deg) by 0.8 mm; lateral cycle, peak 5 px/frame",
         (_target(3.5), Shape(-4.384, -4.384, 3.5, 3.5, kind="neighbour")), 32, "cycle", 5.0,
         (1, 0), (-20, 20)),
)}


def motion_px(case: Case) -> np.ndarray:
    """Screen displacement of the field per frame (frames x 2, px), from 0."""
    k = np.arange(case.frames, dtype=float)
    n = case.frames - 1
    if case.motion == "cycle":  # s = D/2 (1 - cos 2 pi k/n): peak speed D pi / n
        s = case.peak_px * n / np.pi / 2 * (1 - np.cos(2 * np.pi * k / n))
    elif case.motion == "ramp":  # s = D/2 (1 - cos pi k/n): peak speed D pi / (2 n)
        s = case.peak_px * n / np.pi * (1 - np.cos(np.pi * k / n))
    else:
        s = case.peak_px * k
    d = np.asarray(case.direction, float)
    return s[:, None] * d[None, :]


# ---- set 2 (``--set 2``, /work/pymust_eval2): harder where the tracker is weakest ----
# Dark neighbours touching or overlapping the target (some drifting past it), small targets,
# low-contrast targets moving fast. The targets' reflectivity replaces a neighbour's where
# they overlap (targets_on_top), so the truth polygon's interior is uniform.

OUT2 = Path("/work/pymust_eval2")
SEED2 = SEED + 1000  # speckle fields not shared with set 1
MARGIN_PX = 4  # every shape inside the B-mode region on every frame, by this much
# sample01's three-lobed balloon: mean radius 4.3 mm, harmonics 2 and 3 of 0.14 and 0.27
LOBED = dict(a=4.2, lobes=(0.03, 0.14, 0.26), angle_deg=20.0)
SIDES = {0: "right", 45: "upper-right", 90: "upper", 135: "upper-left", 180: "left",
         225: "lower-left", 270: "lower", 315: "lower-right"}
SHORT = {0: "R", 45: "UR", 90: "U", 135: "UL", 180: "L", 225: "DL", 270: "D", 315: "DR"}


def _side(deg: float) -> str:
    """A side of the target in words (screen degrees, 0 right, 90 up)."""
    return SIDES.get(deg, f"{deg:g} deg")


def _compass(d: tuple[float, float]) -> str:
    """A screen direction (dx, dy; y down) in words."""
    ang = math.degrees(math.atan2(-d[1], d[0])) % 360
    names = {0: "right", 45: "up-right", 90: "up", 135: "up-left", 180: "left",
             225: "down-left", 270: "down", 315: "down-right"}
    near = min(names, key=lambda a: min(abs(ang - a), 360 - abs(ang - a)))
    exact = "" if abs(ang - near) < 1 or abs(ang - near) > 359 else f" ({ang:.0f} deg)"
    return names[near] + exact


def _motion_text(motion: str, peak_px: float, d: tuple[float, float]) -> str:
    if peak_px == 0:
        return "still field"
    if motion == "cycle":
        return (f"field moving {_compass(d)} and back (raised-cosine cycle), peak "
                f"{peak_px:g} px/frame")
    if motion == "ramp":
        return f"field moving {_compass(d)} (raised-cosine ramp), peak {peak_px:g} px/frame"
    return f"field moving {_compass(d)} at a constant {peak_px:g} px/frame"


def _edge_mm(s: Shape, side_deg: float) -> float:
    """Distance from s's centre to its curve along a screen direction (0 right, 90 up)."""
    th, t = math.radians(side_deg), math.radians(s.angle_deg)
    dx, dz = math.cos(th), -math.sin(th)
    u, v = dx * math.cos(t) - dz * math.sin(t), -dx * math.sin(t) - dz * math.cos(t)
    return float(s.radius_mm(np.array([math.atan2(v, u)]))[0])


def _neighbour(t: Shape, r_mm: float, rc: float, overlap_mm: float, side_deg: float,
               frames: int, drift: tuple[str, float] | None = None) -> tuple[Shape, str]:
    """A dark disc on side side_deg of target t, its edge overlapping t's by overlap_mm
    (0: touching), and its description. drift (kind, mm/frame): 'pass' crosses that side
    tangentially, at that overlap on the middle frame (arrives and leaves); 'approach'
    comes in radially, at that overlap on the last frame; 'leave' starts there and goes."""
    d = _edge_mm(t, side_deg) + r_mm - overlap_mm
    th = math.radians(side_deg)
    rx, rz = math.cos(th), -math.sin(th)
    x, z = t.x_mm + d * rx, t.z_mm + d * rz
    by = "" if overlap_mm == 0 else f" by {overlap_mm:g} mm"
    rel = "touching" if overlap_mm == 0 else "overlapping"
    text = f"dark disc r {r_mm:g} mm (x{rc:g}) {rel} the target's {_side(side_deg)} edge{by}"
    vel = (0.0, 0.0)
    n1 = frames - 1
    if drift is not None:
        kind, v = drift
        if kind == "pass":
            tx, tz = -rz, rx  # along the side (right side: down; lower side: right)
            x, z = x - v * n1 / 2 * tx, z - v * n1 / 2 * tz
            vel = (v * tx, v * tz)
            text = (f"dark disc r {r_mm:g} mm (x{rc:g}) passing the target's "
                    f"{_side(side_deg)} edge at {abs(v):g} mm/frame, {rel} it{by} on the "
                    f"middle frame ({abs(v) * n1 / 2:.1f} mm before and after)")
        elif kind == "approach":
            x, z = x + v * n1 * rx, z + v * n1 * rz
            vel = (-v * rx, -v * rz)
            text = (f"dark disc r {r_mm:g} mm (x{rc:g}) drifting in at {v:g} mm/frame from "
                    f"{v * n1 - overlap_mm:.1f} mm off the target's {_side(side_deg)} edge, "
                    f"{rel} it{by} on the last frame")
        else:  # leave
            vel = (v * rx, v * rz)
            text = (f"dark disc r {r_mm:g} mm (x{rc:g}) {rel} the target's "
                    f"{_side(side_deg)} edge{by} on the first frame, drifting away at {v:g} "
                    f"mm/frame ({v * n1 - overlap_mm:.1f} mm off on the last)")
    return Shape(x, z, r_mm, r_mm, rc=rc, kind="neighbour", drift_mm=vel), text


def _centred(case: Case, centre_px: tuple[float, float]) -> Case:
    """case with target 0 starting where its path is centred on centre_px (screen px from
    the B-mode centre), checked to keep every shape inside the B-mode region."""
    m = motion_px(case)
    start = (centre_px[0] - (m[:, 0].max() + m[:, 0].min()) / 2,
             centre_px[1] - (m[:, 1].max() + m[:, 1].min()) / 2)
    case = replace(case, start_px=start)
    for k in range(case.frames):
        for s in case.shapes_at(k):
            o = s.outline_mm(256) / PX_MM + (np.asarray(start) + m[k])[None, :]
            lo, hi = o.min(axis=0), o.max(axis=0)
            half = np.array([(BW - 1) / 2, (BH - 1) / 2]) - MARGIN_PX
            if (lo < -half).any() or (hi > half).any():
                raise ValueError(f"{case.name}: a {s.kind} leaves the B-mode region at "
                                 f"frame {k}")
    return case


def _target2(spec: float | str, rc: float = RC_INSIDE) -> tuple[Shape, str]:
    if spec == "lobed":
        return (_target(LOBED["a"], lobes=LOBED["lobes"], angle_deg=LOBED["angle_deg"], rc=rc),
                "three-lobed non-convex target like sample01 (mean radius 4.3 mm)")
    return _target(float(spec), rc=rc), f"round target r {spec:g} mm"


# target, [(neighbour r mm, rc, edge overlap mm, side deg, drift)], motion, peak px/frame,
# direction, depth of the path's centre mm, frames, rho
_NEIGHBOURS = (
    (3.5, [(1.5, 0.05, 0.0, 0, None)], "cycle", 4, (0, 1), 20, 32, 1.0),
    (3.5, [(2.0, 0.01, 0.2, 270, None)], "cycle", 5, (0, 1), 18, 32, 1.0),
    (3.5, [(3.0, 0.2, 0.6, 180, None)], "cycle", 6, (1, 0), 22, 32, 1.0),
    (3.5, [(4.5, 0.35, 1.2, 90, None)], "ramp", 4, (0, 1), 22, 28, 1.0),
    (3.0, [(1.5, 0.01, 0.6, 315, None)], "cycle", 3, (1, 0), 16, 32, 1.0),
    (3.0, [(2.0, 0.05, 1.2, 135, None)], "ramp", 5, (0.6, 0.8), 22, 28, 1.0),
    (3.0, [(3.0, 0.35, 0.0, 270, None)], "cycle", 8, (0, 1), 17, 32, 1.0),
    (3.0, [(4.5, 0.2, 0.2, 0, None)], "cycle", 2, (0.7071, 0.7071), 24, 32, 1.0),
    (4.0, [(1.5, 0.2, 1.2, 90, None)], "cycle", 5, (1, 0), 25, 32, 1.0),
    (4.0, [(2.0, 0.35, 0.6, 225, None)], "cycle", 6, (-0.7071, 0.7071), 18, 30, 1.0),
    (4.0, [(3.0, 0.05, 0.2, 45, None)], "ramp", 6, (-1, 0), 24, 28, 1.0),
    (4.0, [(4.5, 0.01, 0.0, 180, None)], "cycle", 4, (0, -1), 21, 32, 1.0),
    (4.5, [(1.5, 0.35, 0.2, 270, None)], "ramp", 3, (0, -1), 19, 28, 1.0),
    (4.5, [(2.0, 0.2, 0.0, 0, None)], "cycle", 7, (0.8, -0.6), 21, 30, 1.0),
    (4.5, [(3.0, 0.01, 1.2, 225, None)], "cycle", 4, (0, 1), 18, 32, 1.0),
    (4.5, [(4.5, 0.05, 0.6, 315, None)], "ramp", 8, (1, 0), 16, 24, 1.0),
    ("lobed", [(1.5, 0.05, 0.6, 315, None)], "cycle", 4, (0, 1), 21, 28, 1.0),
    ("lobed", [(3.0, 0.01, 0.2, 0, None)], "ramp", 5, (1, 0), 22, 28, 1.0),
    ("lobed", [(4.5, 0.2, 0.0, 270, None)], "cycle", 3, (0.6, 0.8), 17, 32, 1.0),
    ("lobed", [(2.0, 0.35, 1.2, 135, None)], "cycle", 6, (0, 1), 24, 30, 1.0),
    # the neighbour moving against the target: it arrives and leaves, or comes in, or goes
    (3.5, [(3.0, 0.05, 0.6, 270, ("pass", 0.15))], "cycle", 3, (0, 1), 18, 32, 1.0),
    (3.5, [(2.0, 0.01, 1.2, 0, ("approach", 0.1))], "ramp", 4, (0, 1), 22, 28, 1.0),
    (4.0, [(4.5, 0.2, 0.2, 90, ("pass", 0.2))], "cycle", 5, (1, 0), 24, 32, 1.0),
    (3.0, [(1.5, 0.35, 0.6, 180, ("leave", 0.08))], "cycle", 6, (0, 1), 20, 30, 1.0),
    (4.5, [(3.0, 0.05, 0.0, 225, ("approach", 0.08))], "cycle", 2, (1, 0), 18, 32, 0.9),
    ("lobed", [(3.0, 0.05, 0.6, 0, ("pass", 0.2))], "cycle", 4, (0, 1), 21, 30, 1.0),
    (3.5, [(4.5, 0.01, 1.2, 315, ("pass", -0.25))], "ramp", 6, (-0.7071, 0.7071), 18, 26, 1.0),
    (4.0, [(1.5, 0.2, 0.6, 90, ("approach", 0.1))], "cycle", 8, (0, 1), 23, 30, 0.9),
    # two neighbours
    (3.5, [(2.0, 0.05, 0.0, 180, None), (3.0, 0.2, 0.6, 0, None)], "cycle", 5, (1, 0), 20,
     32, 1.0),
    (3.0, [(4.5, 0.05, 0.6, 270, None), (1.5, 0.01, 0.2, 90, None)], "ramp", 5, (0, 1), 19,
     28, 1.0),
)

# radius mm, rc, rho, motion, peak px/frame, direction, depth mm, frames
_SMALL = (
    (0.8, 0.05, 1.0, "constant", 0, (0, 1), 10, 24),
    (0.8, 0.15, 0.8, "cycle", 3, (1, 0), 20, 30),
    (1.0, 0.05, 0.8, "constant", 0, (0, 1), 25, 24),
    (1.0, 0.15, 1.0, "cycle", 5, (0, 1), 15, 30),
    (1.2, 0.05, 1.0, "cycle", 4, (0.7071, 0.7071), 30, 30),
    (1.2, 0.15, 0.8, "constant", 0, (0, 1), 12, 24),
    (1.5, 0.05, 0.8, "cycle", 5, (0, 1), 18, 30),
    (1.5, 0.15, 1.0, "constant", 0, (0, 1), 28, 24),
    (0.8, 0.05, 0.8, "cycle", 2, (0, 1), 22, 30),
    (1.0, 0.05, 1.0, "ramp", 3, (1, 0), 30, 28),
    (1.2, 0.15, 1.0, "ramp", 2, (0.6, -0.8), 11, 28),
    (1.5, 0.05, 0.8, "cycle", 4, (-1, 0), 26, 30),
)

# (a mm, b mm, angle deg), rc, rho, motion, peak px/frame, direction, depth mm, frames
_FAINT_FAST = (
    ((3.5, 3.5, 0), 0.3, 1.0, "cycle", 8, (0, 1), 20, 32),
    ((3.0, 3.0, 0), 0.4, 1.0, "cycle", 10, (1, 0), 20, 32),
    ((4.0, 3.0, 30), 0.3, 1.0, "constant", 6, (0.7071, 0.7071), 20, 26),
    ((4.0, 4.0, 0), 0.4, 1.0, "ramp", 7, (0.6, 0.8), 20, 28),
    ((3.5, 3.5, 0), 0.3, 0.9, "cycle", 9, (0, 1), 20, 32),
)


def _rho_text(rho: float) -> str:
    return "frozen speckle" if rho >= 1 else f"speckle correlation {rho:g} frame to frame"


def _set2() -> tuple[Case, ...]:
    out = []
    for tgt, nbs, motion, peak, d, depth, n, rho in _NEIGHBOURS:
        t, ttext = _target2(tgt)
        shapes, texts = [t], []
        for r, rc, ov, side, drift in nbs:
            s, text = _neighbour(t, r, rc, ov, side, n, drift)
            shapes.append(s)
            texts.append(text)
        tag = "lobed" if tgt == "lobed" else f"r{tgt:g}"
        kind = "drift" if any(nb[4] for nb in nbs) else "nb"
        name = f"{kind}_{tag}_" + "_".join(
            f"n{r:g}x{rc:g}{SHORT[side]}{ov:g}" for r, rc, ov, side, _ in nbs)
        desc = (f"{ttext} (x0.05); " + "; ".join(texts) + f"; {_motion_text(motion, peak, d)}"
                f", path centred at {depth:g} mm depth; {_rho_text(rho)}")
        out.append(_centred(Case(name, desc, tuple(shapes), n, motion, float(peak), d,
                                 rho=rho, targets_on_top=True), (0.0, (depth - 20) * 10)))
    for r, rc, rho, motion, peak, d, depth, n in _SMALL:
        move = "still" if peak == 0 else f"{motion}{peak:g}"
        name = f"small_r{r:g}_x{rc:g}_{'frozen' if rho >= 1 else 'rho0.8'}_{move}_z{depth:g}"
        desc = (f"small round target r {r:g} mm (x{rc:g}) at {depth:g} mm depth; "
                f"{_motion_text(motion, peak, d)}; {_rho_text(rho)}")
        out.append(_centred(Case(name, desc, (_target(r, rc=rc),), n, motion, float(peak), d,
                                 rho=rho, targets_on_top=True), (0.0, (depth - 20) * 10)))
    for (a, b, ang), rc, rho, motion, peak, d, depth, n in _FAINT_FAST:
        shape = f"round target r {a:g} mm" if a == b else \
            f"ellipse {a:g} x {b:g} mm tilted {ang:g} deg"
        name = f"faint_x{rc:g}_{'r' if a == b else 'ell'}{a:g}_{motion}{peak:g}" + \
            ("" if rho >= 1 else f"_rho{rho:g}")
        desc = (f"low-contrast {shape} (x{rc:g}); {_motion_text(motion, peak, d)}; "
                f"{_rho_text(rho)}")
        out.append(_centred(Case(name, desc, (_target(a, b, angle_deg=ang, rc=rc),), n, motion,
                                 float(peak), d, rho=rho, targets_on_top=True),
                            (0.0, (depth - 20) * 10)))
    return tuple(out)


CASES2: dict[str, Case] = {c.name: c for c in _set2()}

# ---- set 3 (``--set 3``, /work/pymust_eval3): what sets 1 and 2 leave out ----
# Contrast -6 and -5 dB, motion at 12-16 px a frame in every direction, rotating and pulsing
# shapes, targets near the B-mode region's sides, large and mid-sized targets, a neighbour at
# the leading edge of fast motion, two targets moving fast side by side.

OUT3 = Path("/work/pymust_eval3")
SEED3 = SEED + 2000


def _c3(name: str, desc: str, shapes: tuple[Shape, ...], n: int, motion: str, peak: float,
        d: tuple[float, float], centre_px: tuple[float, float], rho: float = 1.0) -> Case:
    """A case of sets 3-5: described with its motion and speckle, target 0's path centred on
    ``centre_px`` (``_centred``), the targets' reflectivity on top of a neighbour's."""
    desc = f"{desc}; {_motion_text(motion, peak, d)}; {_rho_text(rho)}"
    return _centred(Case(name, desc, shapes, n, motion, float(peak), d, rho=rho,
                         targets_on_top=True), centre_px)


def _set3() -> tuple[Case, ...]:
    t = _target
    lob = dict(a=LOBED["a"], lobes=LOBED["lobes"])
    return (
        _c3("faint_x0.5_r3.5_still", "round target r 3.5 mm (x0.5, -6 dB)",
            (t(3.5, rc=0.5),), 28, "constant", 0, (0, 1), (0, 0)),
        _c3("faint_x0.56_r4_depth4", "round target r 4 mm (x0.56, -5 dB)",
            (t(4.0, rc=0.56),), 32, "cycle", 4, (0, 1), (0, 0)),
        _c3("faint_x0.5_r3_lateral6_rho0.9", "round target r 3 mm (x0.5, -6 dB)",
            (t(3.0, rc=0.5),), 32, "cycle", 6, (-1, 0), (0, 0), 0.9),
        _c3("faint_x0.45_ell4x2.5_oblique5", "ellipse 4 x 2.5 mm tilted 40 deg (x0.45, -7 dB)",
            (t(4.0, 2.5, angle_deg=40, rc=0.45),), 30, "constant", 5, (0.7071, -0.7071),
            (0, 0)),
        _c3("fast_upleft_12", "round target r 3.5 mm", (t(3.5),), 32, "cycle", 12,
            (-0.7071, -0.7071), (0, 0)),
        _c3("fast_downright_14_rho0.9", "round target r 3 mm", (t(3.0),), 32, "cycle", 14,
            (0.7071, 0.7071), (0, 0), 0.9),
        _c3("fast_left_16", "round target r 4 mm", (t(4.0),), 32, "cycle", 16, (-1, 0),
            (0, 0)),
        _c3("fast_up_16", "round target r 3.5 mm", (t(3.5),), 32, "cycle", 16, (0, -1),
            (0, 0)),
        _c3("fast_ell_constant10", "ellipse 4 x 2.5 mm tilted -35 deg",
            (t(4.0, 2.5, angle_deg=-35),), 26, "constant", 10, (0.6, 0.8), (0, 0)),
        _c3("spin_vessel_lateral4", "vessel-like ellipse 5 x 1.8 mm turning 2 deg a frame",
            (t(5.0, 1.8, spin_deg=2.0),), 32, "cycle", 4, (1, 0), (0, 0), 0.95),
        _c3("spin_ell_depth6", "ellipse 4 x 2.5 mm turning 3 deg a frame",
            (t(4.0, 2.5, spin_deg=3.0),), 32, "cycle", 6, (0, 1), (0, 0), 0.95),
        _c3("spin_lobed_still", "three-lobed target like sample01 turning 1.5 deg a frame",
            (t(lob["a"], lobes=lob["lobes"], spin_deg=1.5),), 30, "constant", 0, (0, 1),
            (0, 0), 0.95),
        _c3("pulse_r3.5_depth6_rho0.9", "round target r 3.5 mm whose vertical axis pulses "
            "+-25 %", (t(3.5, pulse=0.25),), 32, "cycle", 6, (0, 1), (0, 0), 0.9),
        _c3("pulse_vessel_oblique5", "vessel-like ellipse 6 x 2 mm tilted 15 deg, its "
            "diameter pulsing +-30 %", (t(6.0, 2.0, angle_deg=15, pulse=0.3),), 32, "cycle",
            5, (0.8, 0.6), (0, 0), 0.9),
        _c3("edge_left_lateral6", "round target r 3 mm near the B-mode region's left side",
            (t(3.0),), 32, "cycle", 6, (1, 0), (-120, 0)),
        _c3("edge_right_depth5", "round target r 3.5 mm near the right side",
            (t(3.5),), 32, "cycle", 5, (0, 1), (145, 20)),
        _c3("edge_bottom_lateral5", "round target r 3 mm deep, near the bottom",
            (t(3.0),), 32, "cycle", 5, (1, 0), (0, 155)),
        _c3("edge_top_depth4", "round target r 3 mm shallow, near the top",
            (t(3.0),), 32, "cycle", 4, (0, 1), (0, -140)),
        _c3("large_r7_depth8", "large round target r 7 mm", (t(7.0),), 32, "cycle", 8,
            (0, 1), (0, 0)),
        _c3("mid_r2_lateral6_rho0.9", "round target r 2 mm", (t(2.0),), 32, "cycle", 6,
            (1, 0), (0, 0), 0.9),
        _c3("mid_r2.5_x0.3_depth5", "round target r 2.5 mm (x0.3)", (t(2.5, rc=0.3),), 32,
            "cycle", 5, (0, 1), (0, 0)),
        _c3("lead_nb_up8", "round target r 3.5 mm; a dark disc r 3 mm (x0.05) touching its "
            "upper edge, the way it moves first", (t(3.5), _neighbour(t(3.5), 3.0, 0.05, 0.0,
                                                                   90, 32)[0]),
            32, "cycle", 8, (0, -1), (0, 30)),
        _c3("lead_nb_left10_overlap", "round target r 3.5 mm; a dark disc r 2.5 mm (x0.1) "
            "overlapping its left edge by 0.5 mm", (t(3.5), _neighbour(t(3.5), 2.5, 0.1, 0.5,
                                                                      180, 32)[0]),
            32, "cycle", 10, (-1, 0), (30, 0)),
        _c3("two_fast_lateral10", "two round targets r 3 and 2.5 mm side by side, edges 1.5 "
            "mm apart (both tracked)", (t(3.0), Shape(7.0, 0.0, 2.5, 2.5)), 32, "cycle", 10,
            (1, 0), (-35, 0)),
    )


CASES3: dict[str, Case] = {c.name: c for c in _set3()}

# ---- set 4 (``--set 4``, /work/pymust_pop): a population of still targets, drawn at random ----
# 80 frozen still targets of radius 1.5-4 mm, round or elongated (b/a 0.65-1), tilted 0-70
# deg, x0.05-x0.45, 12-28 mm deep, 6 frames each: how often a faint or small target's
# contour is valid and wrong, on speckle realisations no rule was tuned on.

OUT4 = Path("/work/pymust_pop")
SEED4 = SEED + 5000
POP_DRAW = 7  # the random draw of the population's parameters
POP_SIZE = 80


def _set4(draw: int = POP_DRAW) -> tuple[Case, ...]:
    import random

    rng = random.Random(draw)
    out = []
    for _ in range(POP_SIZE):
        r = rng.choice([1.5, 2.0, 2.5, 3.0, 3.5, 4.0])
        rc = rng.choice([0.05, 0.15, 0.25, 0.3, 0.35, 0.4, 0.45])
        z = rng.choice([12, 16, 20, 24, 28])
        b = r * rng.choice([1.0, 1.0, 0.8, 0.65])
        ang = rng.choice([0, 20, 45, 70])
        shape = f"round target r {r:g} mm" if b == r else \
            f"ellipse {r:g} x {b:.2g} mm tilted {ang:g} deg"
        out.append(_c3(f"pop_r{r:g}x{b:.2g}_x{rc:g}_z{z}_a{ang}",
                       f"{shape} (x{rc:g}) at {z:g} mm depth",
                       (_target(r, b, angle_deg=ang, rc=rc),), 6, "constant", 0, (0, 1),
                       (0, (z - 20) * 10)))
    return tuple(out)


CASES4: dict[str, Case] = {c.name: c for c in _set4()}

# ---- set 5 (``--set 5``, /work/pymust_nbpop): targets with a neighbour, drawn at random ----
# 60 frozen sequences of 10 frames: a round (r 2.5-5 mm), elliptical (3-5 mm, b/a 0.5-0.8)
# or three-lobed target and a disc (r 1-4.5 mm, x0.01-x0.35) touching or overlapping it by
# up to 1.2 mm on any side, the field moving 2-4 px a frame and back.

OUT5 = Path("/work/pymust_nbpop")
SEED5 = SEED + 7000
NBPOP_DRAW = 11
NBPOP_SIZE = 60


def _set5(draw: int = NBPOP_DRAW) -> tuple[Case, ...]:
    import random

    rng = random.Random(draw)
    out: list[Case] = []
    while len(out) < NBPOP_SIZE:
        kind = rng.choice(["round", "round", "ell", "lobed"])
        if kind == "lobed":
            t = _target(LOBED["a"] * rng.uniform(0.8, 1.1), lobes=LOBED["lobes"],
                        angle_deg=rng.choice([0, 20, 50, 90]))
            tag, text = "lobed", "three-lobed target like sample01"
        elif kind == "ell":
            a = rng.uniform(3, 5)
            t = _target(a, a * rng.uniform(0.5, 0.8), angle_deg=rng.choice([0, 30, 60, 90]))
            tag = f"ell{a:.1f}"
            text = f"ellipse {a:.1f} x {t.b_mm:.1f} mm tilted {t.angle_deg:g} deg"
        else:
            a = rng.uniform(2.5, 5)
            t = _target(a)
            tag, text = f"r{a:.1f}", f"round target r {a:.1f} mm"
        nr, rc = rng.uniform(1.0, 4.5), rng.choice([0.01, 0.05, 0.05, 0.1, 0.2, 0.35])
        ov, side = rng.choice([0.0, 0.2, 0.5, 0.8, 1.2]), rng.choice(list(SIDES))
        nb, nb_text = _neighbour(t, nr, rc, ov, side, 10)
        d, peak = rng.choice([(0, 1), (1, 0), (0.7071, 0.7071), (-0.6, 0.8)]), rng.choice([2, 3, 4])
        centre = (rng.uniform(-60, 60), rng.uniform(-60, 60))
        try:
            out.append(_c3(f"nbpop_{tag}_n{nr:.1f}x{rc:g}s{side}o{ov:g}", f"{text}; {nb_text}",
                           (t, nb), 10, "cycle", peak, d, centre))
        except ValueError:  # a shape leaves the B-mode region: drawn again
            continue
    return tuple(out)


CASES5: dict[str, Case] = {c.name: c for c in _set5()}


def compute_psfs(cache: Path) -> tuple[np.ndarray, np.ndarray]:
    """The compounded IQ point-spread function at each of PSF_DEPTHS_MM (depths x rows x
    cols, 0.05 mm grid; the scatterer at row PSF_UP_MM/0.05, centre column), simulated once
    with pymust and cached."""
    if cache.exists():
        z = np.load(cache)
        return z["depths_mm"], z["psf"]
    import pymust  # the offline tool's one dependency: checked in main()

    p = pymust.getparam("L11-5v")
    p.Nelements = 192
    p.fnumber = 1.2
    opt = pymust.utils.Options()
    opt.ParPool = False
    step_m = PX_MM / FINE * 1e-3
    lat = np.arange(-round(PSF_LAT_MM / 0.05), round(PSF_LAT_MM / 0.05) + 1) * step_m
    ax = np.arange(-round(PSF_UP_MM / 0.05), round(PSF_DOWN_MM / 0.05) + 1) * step_m
    out = []
    for d_mm in PSF_DEPTHS_MM:
        xg, zg = np.meshgrid(lat, ax + d_mm * 1e-3)
        acc = np.zeros(xg.shape, complex)
        for a in ANGLES_DEG:
            tx = pymust.txdelay(p, math.radians(a))
            rf, _ = pymust.simus(np.array([[0.0]]), np.array([[d_mm * 1e-3]]),
                                 np.array([[1.0]]), tx, p, opt)
            iq = pymust.rf2iq(rf, p)
            m = pymust.dasmtx(1j * np.ones_like(iq), xg, zg, tx, p)
            acc += (m @ iq.flatten(order="F")).reshape(xg.shape, order="F")
        out.append(acc)
        print(f"psf at {d_mm:g} mm done", file=sys.stderr, flush=True)
    depths, psf = np.asarray(PSF_DEPTHS_MM), np.stack(out).astype(np.complex64)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(cache, depths_mm=depths, psf=psf)
    return depths, psf


@dataclass
class Field:
    """One simulated field (0.1 mm px) and where target 0 and the window sit in it."""

    gray: np.ndarray  # uint8 log-compressed B-mode of the whole field
    offsets: np.ndarray  # frames x 2 (ox, oy) window offsets, int
    target_px: tuple[float, float]  # target 0's centre, field px
    windows: list[np.ndarray] = field(default_factory=list)  # per-frame windows, if any


def layout(case: Case) -> tuple[np.ndarray, tuple[int, int], tuple[float, float]]:
    """Window offsets per frame, field size (w, h) px and target 0's field position."""
    m = np.round(motion_px(case)).astype(int)
    offsets = m.max(axis=0)[None, :] - m + PAD  # screen motion +m = window moving -m
    fw = BW + int(offsets[:, 0].max()) + PAD
    fh = BH + int(offsets[:, 1].max()) + PAD
    sx = (BW - 1) / 2 + case.start_px[0] + offsets[0, 0]
    sy = (BH - 1) / 2 + case.start_px[1] + offsets[0, 1]
    return offsets, (fw, fh), (float(sx), float(sy))


def scatterers(size: tuple[int, int], rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """The 0.05 mm grid's scatterers: sqrt of Poisson counts per cell (22 / mm^2) and a unit
    Gaussian per cell (their summed reflection coefficient is the product)."""
    n_x, n_z = size[0] * FINE, size[1] * FINE
    lam = DENSITY_PER_MM2 * (PX_MM / FINE) ** 2
    amp = np.sqrt(rng.poisson(lam, (n_z, n_x))).astype(np.float32)
    return amp, rng.standard_normal((n_z, n_x)).astype(np.float32)


def masked(rc: np.ndarray, shapes: tuple[Shape, ...], t_px: tuple[float, float],
           r0: int = 0, c0: int = 0, targets_on_top: bool = False) -> np.ndarray:
    """rc (fine grid, its cell [0, 0] at fine cell [r0, c0] of the field) scaled inside each
    shape, tested with the exact curves at the cell centres. With targets_on_top the targets'
    factors replace the other shapes' where they overlap (the target uniform inside its
    truth), else all factors multiply."""
    x_mm = ((c0 + np.arange(rc.shape[1])) / FINE - t_px[0]) * PX_MM
    z_mm = ((r0 + np.arange(rc.shape[0])) / FINE - t_px[1]) * PX_MM
    xx, zz = np.meshgrid(x_mm, z_mm)
    rc = rc.copy()
    if not targets_on_top:
        for s in shapes:
            rc[s.inside(xx, zz)] *= s.rc
        return rc
    factor = np.ones(rc.shape, np.float32)
    for s in sorted(shapes, key=lambda s: s.kind == "target"):  # targets last
        inside = s.inside(xx, zz)
        factor[inside] = factor[inside] * s.rc if s.kind != "target" else s.rc
    return rc * factor


def _fft_conv(a: np.ndarray, k: np.ndarray, row0: int, col0: int) -> np.ndarray:
    """Complex 'same' convolution of a with kernel k whose origin is k[row0, col0]."""
    sh = (a.shape[0] + k.shape[0], a.shape[1] + k.shape[1])
    f = np.fft.ifft2(np.fft.fft2(a, sh) * np.fft.fft2(k, sh))
    return f[row0:row0 + a.shape[0], col0:col0 + a.shape[1]]


def envelope(rc: np.ndarray, depths_mm: np.ndarray, psf: np.ndarray,
             depth0_mm: float) -> np.ndarray:
    """|IQ| of the field on the 0.1 mm grid: the scatterers convolved with each depth's PSF,
    blended linearly in depth (row r of the fine grid lies at depth0 + r * 0.05 mm)."""
    row0, col0 = round(PSF_UP_MM / 0.05), psf.shape[2] // 2
    z = depth0_mm + np.arange(rc.shape[0]) * PX_MM / FINE
    z = np.clip(z, depths_mm[0], depths_mm[-1])
    iq = np.zeros(rc.shape, np.complex64)
    for i in range(len(depths_mm)):
        w = np.interp(z, depths_mm, np.eye(len(depths_mm))[i])
        if not w.any():
            continue
        iq += (w[:, None] * _fft_conv(rc, psf[i], row0, col0)).astype(np.complex64)
    return np.abs(iq[::FINE, ::FINE])


def log_compress(env: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Depth gain from the background median per row (smoothed over 4 mm), then 45 dB log
    compression with the background median at the samples' grey."""
    med = np.array([np.median(r[b]) if b.any() else np.median(r)
                    for r, b in zip(env, background, strict=True)])
    k = 41
    pad = np.pad(med, k // 2, mode="edge")
    gain = np.convolve(pad, np.ones(k) / k, mode="valid")
    db = 20 * np.log10(env / gain[:, None] + 1e-12)
    top_db = DR_DB * (1 - BG_GRAY / 255)  # the median sits this far under the top
    g = (db - top_db + DR_DB) / DR_DB * 255
    return np.clip(np.round(g), 0, 255).astype(np.uint8)


def background(shape: tuple[int, int], shapes: tuple[Shape, ...], t_px: tuple[float, float],
               r0: int = 0, c0: int = 0) -> np.ndarray:
    """Pixels (0.1 mm) farther than 1 mm from every shape, for the depth gain."""
    xx, zz = np.meshgrid((c0 + np.arange(shape[1]) - t_px[0]) * PX_MM,
                         (r0 + np.arange(shape[0]) - t_px[1]) * PX_MM)
    near = np.zeros(shape, bool)
    for s in shapes:
        near |= replace(s, a_mm=s.a_mm + 1.0, b_mm=s.b_mm + 1.0).inside(xx, zz)
    return ~near


def simulate(case: Case, depths_mm: np.ndarray, psf: np.ndarray, seed: int) -> Field:
    offsets, size, t_px = layout(case)
    amp, g = scatterers(size, np.random.default_rng([seed, 1]))
    if case.per_frame:
        return simulate_frames(case, (amp, g), depths_mm, psf, seed)
    rc = masked(amp * g, case.shapes, t_px, targets_on_top=case.targets_on_top)
    mid_oy = int(offsets[len(offsets) // 2, 1])
    env = envelope(rc, depths_mm, psf, depth0_mm=-mid_oy * PX_MM)
    return Field(log_compress(env, background(env.shape, case.shapes, t_px)), offsets, t_px)


def simulate_frames(case: Case, scat: tuple[np.ndarray, np.ndarray], depths_mm: np.ndarray,
                    psf: np.ndarray, seed: int) -> Field:
    """Each frame on its own: the scatterers' Gaussians refreshed as an AR(1) process of
    correlation rho (out-of-plane motion), the shapes at that frame, the window only (with
    PAD px of field around it for the PSF's reach)."""
    offsets, _, t_px = layout(case)
    amp, g = scat
    rng = np.random.default_rng([seed, 2])
    fresh = math.sqrt(max(1.0 - case.rho ** 2, 0.0))
    windows = []
    for k in range(case.frames):
        if k:
            g = case.rho * g + fresh * rng.standard_normal(g.shape).astype(np.float32)
        ox, oy = (int(v) for v in offsets[k])
        r0, c0 = (oy - PAD) * FINE, (ox - PAD) * FINE
        crop = (amp * g)[r0:r0 + (BH + 2 * PAD) * FINE, c0:c0 + (BW + 2 * PAD) * FINE]
        rc = masked(crop, case.shapes_at(k), t_px, r0, c0, case.targets_on_top)
        env = envelope(rc, depths_mm, psf, depth0_mm=-PAD * PX_MM)
        bg = background(env.shape, case.shapes_at(k), t_px, oy - PAD, ox - PAD)
        windows.append(log_compress(env, bg)[PAD:PAD + BH, PAD:PAD + BW])
    return Field(np.zeros((0, 0), np.uint8), offsets, t_px, windows)


def polygon_record(s: Shape, shift_px: tuple[float, float], ident: int) -> dict:
    """The truth of one shape on screen: 512 vertices equally spaced in arc length, CCW on
    screen, rounded to 0.001 px; area, centroid, moments and ellipse from the rounded list."""
    o = s.outline_mm() / PX_MM + np.asarray(shift_px)[None, :]
    seg = np.hypot(*np.diff(np.vstack([o, o[:1]]), axis=0).T)
    s_cum = np.concatenate([[0], np.cumsum(seg)])
    t = np.linspace(0, s_cum[-1], N_POLY, endpoint=False)
    closed = np.vstack([o, o[:1]])
    poly = np.stack([np.interp(t, s_cum, closed[:, 0]), np.interp(t, s_cum, closed[:, 1])], 1)
    x, y = poly[:, 0], poly[:, 1]
    if np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0:  # y down: CCW on screen is < 0
        poly = poly[::-1]
    poly = np.round(poly, 3)
    x, y = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cr = x * y1 - x1 * y
    a2 = cr.sum() / 2  # signed, negative
    cx = np.sum((x + x1) * cr) / (6 * a2)
    cy = np.sum((y + y1) * cr) / (6 * a2)
    m20 = np.sum((x * x + x * x1 + x1 * x1) * cr) / (12 * a2) - cx * cx
    m02 = np.sum((y * y + y * y1 + y1 * y1) * cr) / (12 * a2) - cy * cy
    m11 = np.sum((x * y1 + 2 * x * y + 2 * x1 * y1 + x1 * y) * cr) / (24 * a2) - cx * cy
    root = math.sqrt((m20 - m02) ** 2 + 4 * m11 ** 2)
    ea, eb = math.sqrt(2 * (m20 + m02 + root)), math.sqrt(max(2 * (m20 + m02 - root), 0.0))
    ang = 0.0 if s.a_mm == s.b_mm and not s.lobes else -0.5 * math.degrees(
        math.atan2(2 * m11, m20 - m02))
    ang = ang - 180 if ang > 90 else ang + 180 if ang <= -90 else ang
    area = abs(a2)
    return {
        "kind": s.kind, "id": ident, "cx": round(cx, 3), "cy": round(cy, 3),
        "a": round(ea, 3), "b": round(eb, 3), "angle_deg": round(ang, 2),
        "angle_cv2_deg": round(-ang, 2), "area_px2": round(area, 2),
        "area_mm2": round(area * PX_MM ** 2, 3), "a_mm": round(ea * PX_MM, 4),
        "b_mm": round(eb * PX_MM, 4),
        "centre_mm_from_bmode_left": round((cx - X0 + 0.5) * PX_MM, 4),
        "centre_depth_mm_from_bmode_top": round((cy - Y0 + 0.5) * PX_MM, 4),
        "ellipse_area_px2": round(math.pi * ea * eb, 2), "mu20": round(m20, 4),
        "mu02": round(m02, 4), "mu11": round(m11, 4), "polygon_orientation": "ccw_on_screen",
        "n_polygon_points": N_POLY, "polygon": poly.tolist(),
    }


def frame_truth(case: Case, fld: Field, k: int) -> dict:
    ox, oy = (int(v) for v in fld.offsets[k])
    shift = (fld.target_px[0] - ox + X0, fld.target_px[1] - oy + Y0)
    targets, others = [], []
    for s in case.shapes_at(k):
        if s.kind == "target":
            targets.append(polygon_record(s, shift, len(targets)))
        else:
            others.append(polygon_record(s, shift, len(others)))
    rec = {"frame": k, "file": f"frame_{k:04d}.png", "target": targets[0]}
    if len(targets) > 1:
        rec["targets"] = targets
    if others:
        rec["structures"] = others  # neighbours / bright structures (not targets)
    rec["window_offset_px"] = [ox, oy]
    return rec


def overlays() -> tuple[np.ndarray, np.ndarray]:
    """The shipped sample's scanner overlays (text, logo, depth scale) outside the B-mode
    region, as (grey, mask); none when the sample is not on this machine."""
    img = cv2.imread(str(SAMPLE_FRAME), cv2.IMREAD_GRAYSCALE)
    if img is None:
        return np.zeros((H, W), np.uint8), np.zeros((H, W), bool)
    mask = img > 20
    mask[Y0 - 1:Y0 + BH + 1, X0 - 1:X0 + BW + 1] = False
    return img, mask


def render(fld: Field, k: int, over: tuple[np.ndarray, np.ndarray], seed: int) -> np.ndarray:
    """Frame k: the window of the field on the canvas, grabber blur, pedestal, noise."""
    ox, oy = (int(v) for v in fld.offsets[k])
    canvas = np.zeros((H, W), np.float32)
    canvas[Y0:Y0 + BH, X0:X0 + BW] = (fld.windows[k] if fld.windows
                                      else fld.gray[oy:oy + BH, ox:ox + BW])
    canvas = cv2.GaussianBlur(canvas, (0, 0), sigmaX=0.7, sigmaY=0.3)
    noise = np.random.default_rng([seed, 101, k]).normal(0.0, 1.5, canvas.shape)
    out = canvas + 2.0 + noise
    out[over[1]] = over[0][over[1]]
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def write_case(case: Case, index: int, out: Path, depths_mm: np.ndarray, psf: np.ndarray,
               seed: int = SEED) -> Path:
    t0 = time.perf_counter()
    fld = simulate(case, depths_mm, psf, seed + index)
    sim_s = time.perf_counter() - t0
    name = f"{index:02d}_{case.name}"
    (out / name).mkdir(parents=True, exist_ok=True)
    avi = out / f"{name}.avi"
    w = cv2.VideoWriter(str(avi), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"FFV1"), 25.0,
                        (W, H), False)
    over = overlays()
    frames = [render(fld, k, over, seed + index) for k in range(case.frames)]
    for img in frames:
        w.write(img)
    w.release()
    cap = cv2.VideoCapture(str(avi))
    for img in frames:  # lossless, or no sequence at all
        ok, back = cap.read()
        if not ok or not np.array_equal(back[:, :, 0], img):
            raise RuntimeError(f"{avi}: FFV1 round trip is not bit-exact")
    cap.release()
    cv2.imwrite(str(out / name / "frame_0000.png"), frames[0])
    truth = {
        "sequence": name, "description": case.description, "n_frames": case.frames,
        "fps": 25, "image_size": {"width": W, "height": H},
        "pixel_spacing_mm": {"x": PX_MM, "y": PX_MM},
        "bmode_bbox": {"x0": X0, "y0": Y0, "x1": X0 + BW - 1, "y1": Y0 + BH - 1,
                       "width": BW, "height": BH, "width_mm": BW * PX_MM,
                       "height_mm": BH * PX_MM},
        "conventions": _conventions(),
        "video": {"file": avi.name, "codec": "FFV1"},
        "simulation": {
            "kind": "frozen", "image_formation": "pymust PSF convolution (see README)",
            "seconds_simulation_total": round(sim_s, 1),
            "plane_wave_angles_deg": list(ANGLES_DEG), "f_number": 1.2,
            "scatterer_density_per_mm2": DENSITY_PER_MM2,
            "rc_factor_inside": [s.rc for s in case.shapes if s.kind == "target"][0],
            "dynamic_range_db": DR_DB, "psf_depths_mm": list(PSF_DEPTHS_MM),
            "motion": case.motion, "peak_px_per_frame": case.peak_px,
            "direction": list(case.direction), "seed": seed + index,
        },
        "frames": [frame_truth(case, fld, k) for k in range(case.frames)],
    }
    (out / name / "truth.json").write_text(json.dumps(truth))
    return avi


def _conventions() -> dict:
    src = SAMPLE_FRAME.parent / "truth.json"
    if src.exists():
        return json.loads(src.read_text())["conventions"]
    return {"polygon": "512 [x, y] canvas px, equally spaced in arc length, CCW on screen"}


def trim(src: Path, name: str, first: int, count: int, dest: Path) -> Path:
    """Frames first..first+count-1 of sequence ``name`` in src, bit for bit, with their truth
    records (renumbered from 0), into dest (for tests/data; needs no pymust). The truth keeps
    the targets only and no frame_0000.png is written: tests/data's size budget."""
    cap = cv2.VideoCapture(str(src / f"{name}.avi"))
    kept = []
    for i in range(first + count):
        ok, img = cap.read()
        if not ok:
            raise RuntimeError(f"{src / name}.avi: no frame {i}")
        if i >= first:
            kept.append(np.ascontiguousarray(img[:, :, 0]))
    cap.release()
    (dest / name).mkdir(parents=True, exist_ok=True)
    avi = dest / f"{name}.avi"
    w = cv2.VideoWriter(str(avi), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"FFV1"), 25.0,
                        (W, H), False)
    for img in kept:
        w.write(img)
    w.release()
    truth = json.loads((src / name / "truth.json").read_text())
    recs = truth["frames"][first:first + count]
    truth["frames"] = [{**{f: v for f, v in r.items() if f != "structures"}, "frame": k,
                        "file": f"frame_{k:04d}.png"} for k, r in enumerate(recs)]
    truth["trimmed"] = (f"frames {first}..{first + count - 1} of {truth['n_frames']}; the "
                        "structures' polygons left out")
    truth["n_frames"] = count
    (dest / name / "truth.json").write_text(json.dumps(truth, separators=(",", ":")))
    return avi  # no frame_0000.png: the video's first frame, 200 kB of the tests' budget


def check_model(depths_mm: np.ndarray, psf: np.ndarray, z_mm: float, seed: int = 5) -> str:
    """Full pymust SIMUS against this PSF-convolution model on a 4 x 4 mm patch of
    scatterers at depth z_mm (on the 0.05 mm grid): the envelopes' correlation. Minutes."""
    import pymust

    rng = np.random.default_rng(seed)
    n = int(rng.poisson(DENSITY_PER_MM2 * 16))
    ci, cj = rng.integers(-40, 41, n), rng.integers(-40, 41, n)  # fine cells from the centre
    amp = rng.standard_normal(n)
    p = pymust.getparam("L11-5v")
    p.Nelements, p.fnumber = 192, 1.2
    opt = pymust.utils.Options()
    opt.ParPool = False
    xg, zg = np.meshgrid(np.arange(-30, 31) * 1e-4, np.arange(-30, 41) * 1e-4 + z_mm * 1e-3)
    x_m, z_m = cj * 5e-5, ci * 5e-5 + z_mm * 1e-3
    t0, acc = time.perf_counter(), np.zeros(xg.shape, complex)
    for a in ANGLES_DEG:
        tx = pymust.txdelay(p, math.radians(a))
        rf, _ = pymust.simus(x_m[None, :], z_m[None, :], amp[None, :], tx, p, opt)
        iq = pymust.rf2iq(rf, p)
        m = pymust.dasmtx(1j * np.ones_like(iq), xg, zg, tx, p)
        acc += (m @ iq.flatten(order="F")).reshape(xg.shape, order="F")
    sim_s = time.perf_counter() - t0
    rc = np.zeros((2 * xg.shape[0], 2 * xg.shape[1]), np.float32)  # fine, from (-3, -3) mm
    np.add.at(rc, (ci + 60, cj + 60), amp)
    full = np.abs(acc)[15:55, 15:46]  # inside the patch
    model = envelope(rc, depths_mm, psf, depth0_mm=z_mm - 3.0)[15:55, 15:46]
    r = np.corrcoef(full.ravel(), model.ravel())[0, 1]
    rl = np.corrcoef(np.log(full.ravel()), np.log(model.ravel()))[0, 1]
    return (f"depth {z_mm:g} mm, {n} scatterers: SIMUS {sim_s:.0f} s; envelope correlation "
            f"{r:.3f}, log-envelope {rl:.3f}")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", help=f"cases of the set (default all); set 1: "
                    f"{', '.join(CASES)}; set 2: {', '.join(CASES2)}")
    ap.add_argument("--set", type=int, choices=(1, 2, 3, 4, 5), default=1, dest="which",
                    help="1: CASES (default out /work/pymust_eval); 2: CASES2, neighbours, "
                         "small and faint fast targets (default out /work/pymust_eval2); 3: "
                         "CASES3, -6/-5 dB, 12-16 px a frame, turning and pulsing shapes, "
                         "targets near the sides (default out /work/pymust_eval3); 4: CASES4, "
                         "80 still faint or small targets drawn at random (/work/pymust_pop); "
                         "5: CASES5, 60 targets with a neighbour drawn at random "
                         "(/work/pymust_nbpop)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--draw", type=int, default=None,
                    help=f"sets 4 and 5: another random draw of the population (default "
                         f"{POP_DRAW} and {NBPOP_DRAW}), with speckle of its own; give --out")
    ap.add_argument("--trim", nargs=3, metavar=("NAME", "FIRST", "COUNT"),
                    help="copy frames of sequence NAME in --out into tests/data/pymust_eval")
    ap.add_argument("--check", type=float, metavar="DEPTH_MM",
                    help="compare full SIMUS with the PSF-convolution model at that depth")
    args = ap.parse_args(argv)
    cases, seed, default_out = {1: (CASES, SEED, OUT), 2: (CASES2, SEED2, OUT2),
                                3: (CASES3, SEED3, OUT3), 4: (CASES4, SEED4, OUT4),
                                5: (CASES5, SEED5, OUT5)}[args.which]
    if args.draw is not None:
        if args.which not in (4, 5) or args.out is None:
            print("pymust_gen: --draw is for --set 4 or 5, with --out", file=sys.stderr)
            return 2
        make, first = (_set4, POP_DRAW) if args.which == 4 else (_set5, NBPOP_DRAW)
        cases = {c.name: c for c in make(args.draw)}
        seed += 1000 * (args.draw - first)
    if args.out is None:
        args.out = default_out
    if args.trim:
        name, first, count = args.trim[0], int(args.trim[1]), int(args.trim[2])
        dest = Path(__file__).resolve().parents[1] / "tests" / "data" / "pymust_eval"
        try:
            print(f"wrote {trim(args.out, name, first, count, dest)}")
        except (RuntimeError, OSError) as err:  # a missing sequence or frame: one line
            print(f"pymust_gen: --trim {name} {first} {count}: {err}", file=sys.stderr)
            return 2
        return 0
    try:
        import pymust  # noqa: F401
    except ImportError:
        print("pymust_gen: pymust is not installed here (an offline tool: run it with "
              "/work/pmenv/bin/python, see its docstring)", file=sys.stderr)
        return 2
    unknown = [c for c in args.cases if c not in cases]
    if unknown:
        print(f"pymust_gen: unknown case {unknown[0]!r} in set {args.which}; known: "
              f"{', '.join(cases)}", file=sys.stderr)
        return 2
    cache = args.out / ".psf_cache.npz"
    if not cache.exists() and (OUT / ".psf_cache.npz").exists():
        cache = OUT / ".psf_cache.npz"  # the same PSFs: set 1's cache
    depths, psf = compute_psfs(cache)
    if args.check is not None:
        print(check_model(depths, psf, args.check))
        return 0
    order = list(cases)
    for name in args.cases or order:
        avi = write_case(cases[name], order.index(name) + 1, args.out, depths, psf, seed)
        print(f"wrote {avi}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
