"""A closed-loop servo simulator: a probe moved by the law's velocity over a rigid speckle scene.

The scene is world-fixed tissue (fully developed speckle, log-compressed as the phantom's, at
0.1 mm a pixel) with one dark elliptic target. A probe pose (P in mm, phi in deg: the world
position of the probe frame's origin and its rotation, positive from x towards y, clockwise
on screen) selects what the scanner shows: each frame is the scene seen through the image
area of a 640x480 grabber canvas (``render``). The real tracker (``daemon.tracking``) tracks
the frames, ``daemon.servo.ServoLaw`` turns its features into a velocity, and the simulated
robot executes that velocity after ``lag_frames`` frames with Gaussian velocity noise
(``step_pose``): the loop the product closes on a real robot, with every sign in it.

The rendering is done here, not by the phantom driver (the core never imports a driver, and
the phantom plays scripted sequences, not poses); it uses the same imaging constants. The
scene is rigid: the speckle turns and moves with the tissue (its PSF too; no out-of-plane
decorrelation). ``simulate`` returns every frame's record, ``summarise`` the convergence
figures, ``plot_png`` draws them; ``configure``/``run`` are ``sonotrackd servo-sim``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from daemon.config import ServoConfig
from daemon.features import FeatureVector, StatusFlags
from daemon.frames import Frame
from daemon.servo import ServoCommand, ServoLaw, wrap_axis_deg

CANVAS_W_PX, CANVAS_H_PX = 640, 480
AREA_X0_PX, AREA_Y0_PX, AREA_W_PX, AREA_H_PX = 112, 48, 384, 400
MM_PER_PX = 0.1
WORLD_PX = 1400  # the scene: 140 mm square, world (0, 0) mm at its centre
PSF_SIGMA_PX = (2.2, 0.9)
DYNAMIC_RANGE_DB = 45.0
MEDIAN_GRAY = 112.0
TARGET_AMPLITUDE = 0.15
NOISE_SIGMA_GRAY = 1.5
#: the target, world-fixed: centre (mm), semi-axes (mm), major-axis angle (deg, CCW on screen)
TARGET_MM = (19.2, 22.0)
TARGET_AXES_MM = (4.6, 3.0)
TARGET_ANGLE_DEG = 15.0


@dataclass(frozen=True)
class Pose:
    """The probe in the world: origin of the probe frame (mm) and its rotation (deg)."""

    x_mm: float
    y_mm: float
    phi_deg: float


@dataclass
class SimConfig:
    """One simulated run (the law's own settings are a ``ServoConfig``)."""

    dx_mm: float = 10.0
    dy_mm: float = -8.0
    dtheta_deg: float = 20.0
    frames: int = 100
    fps: float = 25.0
    lag_frames: int = 2
    noise_mm_s: float = 0.1
    noise_deg_s: float = 0.1
    seed: int = 1
    #: from this frame on the target is gone from the scene (None: never)
    lose_at: int | None = None
    #: the robot's x axis opposite to what the law believes (a sign error, for tests)
    robot_flip_x: bool | None = None


@dataclass
class Record:
    """One frame of a run: what the tracker measured, the truth, the command, the pose."""

    frame: int
    t_s: float
    valid: bool
    error: tuple[float, float, float]  # measured e (cx mm, cy mm, theta deg); nan if invalid
    truth_error: tuple[float, float, float]
    centre_px: tuple[float, float]  # the target's true centre on the canvas
    command: ServoCommand
    pose: Pose


@dataclass
class SimResult:
    records: list[Record] = field(default_factory=list)
    desired: dict[str, float] = field(default_factory=dict)
    first_image: np.ndarray | None = None


# --------------------------------------------------------------------------- geometry
def rot(phi_deg: float) -> np.ndarray:
    """Rotation of the (x right, y down) plane by phi, positive from x towards y."""
    c, s = math.cos(math.radians(phi_deg)), math.sin(math.radians(phi_deg))
    return np.array([[c, -s], [s, c]])


def image_features(pose: Pose, cfg: ServoConfig) -> tuple[float, float, float]:
    """The target's true (cx_mm, cy_mm, theta_deg) in the image frame seen from ``pose``.

    image mm = origin + R(phi)^-1 (world - P); the image's angle is the world's + phi (a
    probe turned clockwise shows the tissue turned counter-clockwise)."""
    o = np.array([cfg.origin_x_mm, cfg.origin_y_mm])
    p = rot(pose.phi_deg).T @ (np.array(TARGET_MM) - np.array([pose.x_mm, pose.y_mm]))
    return float(p[0] + o[0]), float(p[1] + o[1]), wrap_axis_deg(TARGET_ANGLE_DEG + pose.phi_deg)


def pose_for(cx_mm: float, cy_mm: float, theta_deg: float, cfg: ServoConfig) -> Pose:
    """The pose from which the target shows at these image features."""
    phi = theta_deg - TARGET_ANGLE_DEG
    o = np.array([cfg.origin_x_mm, cfg.origin_y_mm])
    P = np.array(TARGET_MM) - rot(phi) @ (np.array([cx_mm, cy_mm]) - o)
    return Pose(float(P[0]), float(P[1]), phi)


def step_pose(pose: Pose, v: tuple[float, float, float], dt_s: float, flip_x: bool) -> Pose:
    """The pose after moving at v = (vx, vy mm/s, wz deg/s) in the probe frame for dt.

    The probe frame's axes in the world are R(phi) F, F = diag(-1 if flip_x, 1): its x
    opposite to the image's with ``flip_x`` (then z_P points out of the screen and a positive
    wz turns the probe counter-clockwise on screen)."""
    f = -1.0 if flip_x else 1.0
    axes = rot(pose.phi_deg) @ np.diag([f, 1.0])
    d = axes @ np.array([v[0], v[1]]) * dt_s
    return Pose(pose.x_mm + float(d[0]), pose.y_mm + float(d[1]), pose.phi_deg + f * v[2] * dt_s)


# --------------------------------------------------------------------------- the scene
@lru_cache(maxsize=2)
def scene(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(log-compressed gray scene with the target, the same without it), float32."""
    rng = np.random.default_rng([seed, 13])
    scat = rng.standard_normal((WORLD_PX, WORLD_PX, 2), dtype=np.float32) * np.float32(
        math.sqrt(0.5))
    c = WORLD_PX / 2.0
    xs = ((np.arange(WORLD_PX, dtype=np.float32) - c) * MM_PER_PX)[None, :]
    ys = ((np.arange(WORLD_PX, dtype=np.float32) - c) * MM_PER_PX)[:, None]
    t = math.radians(TARGET_ANGLE_DEG)
    dx, dy = xs - TARGET_MM[0], ys - TARGET_MM[1]
    u = dx * math.cos(t) - dy * math.sin(t)  # along the major axis, (cos, -sin) on screen
    w = dx * math.sin(t) + dy * math.cos(t)
    q = np.sqrt((u / TARGET_AXES_MM[0]) ** 2 + (w / TARGET_AXES_MM[1]) ** 2)
    edge_mm = (q - 1.0) * min(TARGET_AXES_MM)
    cover = np.clip(0.5 - edge_mm / MM_PER_PX, 0.0, 1.0).astype(np.float32)
    amp = np.float32(1.0) - np.float32(1.0 - TARGET_AMPLITUDE) * cover
    out = []
    for a in (amp, None):
        field_ = scat * a[..., None] if a is not None else scat
        kx = cv2.getGaussianKernel(15, PSF_SIGMA_PX[0], cv2.CV_32F)
        ky = cv2.getGaussianKernel(7, PSF_SIGMA_PX[1], cv2.CV_32F)
        filt = cv2.sepFilter2D(field_, cv2.CV_32F, kx, ky, borderType=cv2.BORDER_REFLECT)
        env = cv2.magnitude(filt[..., 0], filt[..., 1])
        if not out:
            med = float(np.median(env))
        logs = np.log10(np.maximum(env, 1e-12) / med)
        out.append((MEDIAN_GRAY + logs * (20.0 * 255.0 / DYNAMIC_RANGE_DB)).astype(np.float32))
    return out[0], out[1]


def render(pose: Pose, cfg: ServoConfig, seed: int, index: int, target: bool = True
           ) -> np.ndarray:
    """The grabber canvas (uint8, 640x480) of the scene seen from ``pose``: black border,
    a line of white text above the image area, the area showing the scene."""
    tex = scene(seed)[0 if target else 1]
    R = rot(pose.phi_deg)
    o = np.array([cfg.origin_x_mm, cfg.origin_y_mm])
    # area pixel (i, j) -> image mm (0.1 i, 0.1 j) -> world P + R (x - o) -> scene pixel
    t = (np.array([pose.x_mm, pose.y_mm]) - R @ o) / MM_PER_PX + WORLD_PX / 2.0
    M = np.hstack([R, t[:, None]]).astype(np.float64)
    area = cv2.warpAffine(tex, M, (AREA_W_PX, AREA_H_PX),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)
    area = cv2.GaussianBlur(area, (5, 3), sigmaX=0.7, sigmaY=0.3)
    rng = np.random.default_rng([seed, 17, index])
    area += rng.standard_normal(area.shape, dtype=np.float32) * np.float32(NOISE_SIGMA_GRAY)
    canvas = np.zeros((CANVAS_H_PX, CANVAS_W_PX), np.uint8)
    cv2.putText(canvas, "SONOTRACK SERVO-SIM", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 255, 1)
    canvas[AREA_Y0_PX:AREA_Y0_PX + AREA_H_PX, AREA_X0_PX:AREA_X0_PX + AREA_W_PX] = np.clip(
        area + 0.5, 1.0, 255.0).astype(np.uint8)
    return canvas


def to_canvas_px(x_mm: float, y_mm: float) -> tuple[float, float]:
    return x_mm / MM_PER_PX + AREA_X0_PX, y_mm / MM_PER_PX + AREA_Y0_PX


# --------------------------------------------------------------------------- the loop
def desired_features(cfg: ServoConfig) -> dict[str, float]:
    """s*: where the target shows from the probe's home pose (origin on the target's
    vertical, no rotation): the target's world position and angle."""
    return {"cx_mm": TARGET_MM[0], "cy_mm": TARGET_MM[1], "theta_mm_deg": TARGET_ANGLE_DEG}


def _vector(seq: int, t_s: float, period_s: float, targets: tuple, desired: dict
            ) -> FeatureVector:
    valid = any(t.valid for t in targets)
    flags = StatusFlags.RUNNING | StatusFlags.SOURCE_OK | StatusFlags.SIMULATED
    if valid:
        flags |= StatusFlags.FEATURES_VALID | StatusFlags.TARGET_ACQUIRED
    return FeatureVector(seq=seq, heartbeat=seq, t_capture_s=t_s, t_publish_s=t_s,
                         wall_time_s=t_s, flags=flags, t_expiry_s=t_s + 3 * period_s,
                         targets=targets, desired={0: dict(desired)})


def simulate(settings: Any, servo: ServoConfig, sim: SimConfig) -> SimResult:
    """One closed-loop run; the tracker is the daemon's (``settings``' tracking sections)."""
    from daemon.tracking import TrackingPipeline

    period_s = 1.0 / sim.fps
    law = ServoLaw(servo, period_s)
    law.set_enabled(True)
    desired = desired_features(servo)
    pose = pose_for(desired["cx_mm"] + sim.dx_mm, desired["cy_mm"] + sim.dy_mm,
                    desired["theta_mm_deg"] + sim.dtheta_deg, servo)
    robot_flip = servo.flip_x if sim.robot_flip_x is None else sim.robot_flip_x
    rng = np.random.default_rng([sim.seed, 23])
    pipeline = TrackingPipeline(settings)
    pending: deque[tuple[float, float, float]] = deque([(0.0, 0.0, 0.0)] * sim.lag_frames)
    result = SimResult(desired=desired)
    for k in range(sim.frames):
        t_s = k * period_s
        present = sim.lose_at is None or k < sim.lose_at
        image = render(pose, servo, sim.seed, k, target=present)
        if k == 0:
            result.first_image = image
            cx, cy = to_canvas_px(*image_features(pose, servo)[:2])
            pipeline.tracker.acquire_seed(image, (cx, cy), 0)
        targets = pipeline.process(Frame(image, k, t_s), None, with_contour=False)
        fv = _vector(k, t_s, period_s, targets, desired)
        cmd = law.step(fv).live(t_s)  # the robot takes it at once: fresh, or zero
        result.records.append(_record(k, t_s, fv, cmd, pose, servo, desired))
        pending.append(cmd.velocity)
        v = pending.popleft()  # what the robot's controller executes now (its lag)
        if any(v):
            v = (v[0] + rng.normal(0, sim.noise_mm_s), v[1] + rng.normal(0, sim.noise_mm_s),
                 v[2] + rng.normal(0, sim.noise_deg_s))
        pose = step_pose(pose, v, period_s, robot_flip)
    return result


def _record(k: int, t_s: float, fv: FeatureVector, cmd: ServoCommand, pose: Pose,
            servo: ServoConfig, desired: dict[str, float]) -> Record:
    truth = image_features(pose, servo)
    names = ("cx_mm", "cy_mm", "theta_mm_deg")
    t_err = (truth[0] - desired[names[0]], truth[1] - desired[names[1]],
             wrap_axis_deg(truth[2] - desired[names[2]]))
    tgt = next((t for t in fv.targets if t.target_id == 0), None)
    if tgt is not None and tgt.valid:
        e = tgt.errors(desired)
        err = tuple(float(e[fv_i]) for fv_i in _servo_index(names))
    else:
        err = (math.nan,) * 3
    return Record(k, t_s, bool(tgt is not None and tgt.valid), err, t_err,  # type: ignore[arg-type]
                  to_canvas_px(truth[0], truth[1]), cmd, pose)


def _servo_index(names: tuple[str, ...]) -> list[int]:
    from daemon.features import SERVO_FIELDS

    return [SERVO_FIELDS.index(n) for n in names]


# --------------------------------------------------------------------------- the figures
#: convergence: |e| below these (cx, cy mm; theta deg) from some frame to the end
TOLERANCE = (0.2, 0.2, 0.5)
#: overshoot is judged on features that started at least this far off (mm, mm, deg)
OVERSHOOT_FROM = (1.0, 1.0, 2.0)
NAMES = ("cx_mm", "cy_mm", "theta_mm_deg")


@dataclass(frozen=True)
class Summary:
    converged_frame: int | None  # first frame from which every |e| stays inside TOLERANCE
    converged_s: float | None
    initial_error: tuple[float, float, float]
    final_error: tuple[float, float, float]  # mean |e| over the last 10 frames (measured)
    final_truth_error: tuple[float, float, float]  # the same from the scene's geometry
    overshoot: tuple[float, float, float]  # beyond zero, as a fraction of |e0| (0: none)
    invalid_frames: int


def summarise(result: SimResult, fps: float = 25.0) -> Summary:
    recs = result.records
    inside = [r.valid and all(abs(e) < tol for e, tol in zip(r.error, TOLERANCE, strict=True))
              for r in recs]
    converged = None
    for k in range(len(recs) - 1, -1, -1):
        if not inside[k]:
            break
        converged = k
    e0 = next((r.error for r in recs if r.valid), (math.nan,) * 3)
    tail = [r for r in recs[-10:] if r.valid]
    final = tuple(float(np.mean([abs(r.error[i]) for r in tail])) if tail else math.nan
                  for i in range(3))
    final_truth = tuple(float(np.mean([abs(r.truth_error[i]) for r in recs[-10:]]))
                        for i in range(3))
    over = []
    for i in range(3):
        if not abs(e0[i]) >= OVERSHOOT_FROM[i]:
            over.append(0.0)
            continue
        beyond = max((-math.copysign(1.0, e0[i]) * r.error[i] for r in recs if r.valid),
                     default=0.0)
        over.append(max(beyond, 0.0) / abs(e0[i]))
    return Summary(converged, None if converged is None else converged / fps,
                   tuple(e0), final, final_truth, tuple(over),  # type: ignore[arg-type]
                   sum(1 for r in recs if not r.valid))


_COLOURS = ((255, 120, 0), (0, 170, 0), (0, 0, 230))  # BGR: cx blue, cy green, theta red


def plot_png(result: SimResult, path: str, title: str = "") -> None:
    """Two panels: e per feature against time (mm, deg; the tolerance band dashed), and the
    path of the target's true centre over the first frame's image area. Raises OSError."""
    left = _plot_errors(result, 720, 520, title)
    right = _plot_path(result, 520)
    img = np.hstack([left, right])
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"{path}: cannot encode the PNG")
    with open(path, "wb") as f:
        f.write(buf.tobytes())


def _plot_errors(result: SimResult, w: int, h: int, title: str) -> np.ndarray:
    img = np.full((h, w, 3), 255, np.uint8)
    x0, y0, x1, y1 = 70, 40, w - 20, h - 50
    recs = result.records
    vals = [abs(e) for r in recs if r.valid for e in r.error]
    top = max(max(vals, default=1.0), 1.0) * 1.05
    n = max(len(recs) - 1, 1)
    t_end = recs[-1].t_s if recs else 1.0

    def px(t: float, v: float) -> tuple[int, int]:
        return (int(x0 + (x1 - x0) * t / max(t_end, 1e-9)),
                int((y0 + y1) / 2 - (y1 - y0) / 2 * v / top))

    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    cv2.line(img, px(0, 0), px(t_end, 0), (120, 120, 120), 1)
    for tol in (TOLERANCE[0], -TOLERANCE[0]):
        for k in range(0, n, 2):
            a, b = px(k * t_end / n, tol), px((k + 1) * t_end / n, tol)
            cv2.line(img, a, b, (160, 160, 160), 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for frac in (-1.0, -0.5, 0.5, 1.0):
        _, yy = px(0, frac * top)
        cv2.putText(img, f"{frac * top:.1f}", (8, yy + 4), font, 0.4, (0, 0, 0), 1)
    for s in range(0, int(t_end) + 1):
        xx, _ = px(float(s), 0)
        cv2.putText(img, f"{s} s", (xx - 10, y1 + 18), font, 0.4, (0, 0, 0), 1)
    for i, name in enumerate(NAMES):
        pts = [px(r.t_s, r.error[i]) for r in recs if r.valid]
        if len(pts) > 1:
            cv2.polylines(img, [np.array(pts, np.int32)], False, _COLOURS[i], 2, cv2.LINE_AA)
        unit = "deg" if i == 2 else "mm"
        cv2.putText(img, f"e {name} ({unit})", (x0 + 10 + 200 * i, y1 + 40), font, 0.45,
                    _COLOURS[i], 1, cv2.LINE_AA)
    lost = [r for r in recs if not r.valid]
    for r in lost:
        xx, _ = px(r.t_s, 0)
        cv2.line(img, (xx, y0), (xx, y0 + 8), (0, 0, 0), 1)
    cv2.putText(img, title or "error e = s - s* against time (tick: frame not valid)",
                (x0, 25), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def _plot_path(result: SimResult, h: int) -> np.ndarray:
    """The first frame's image area with the target's path (canvas pixels) drawn on it."""
    base = result.first_image
    area = (base[AREA_Y0_PX:AREA_Y0_PX + AREA_H_PX, AREA_X0_PX:AREA_X0_PX + AREA_W_PX]
            if base is not None else np.zeros((AREA_H_PX, AREA_W_PX), np.uint8))
    img = cv2.cvtColor(area, cv2.COLOR_GRAY2BGR)
    pts = [(r.centre_px[0] - AREA_X0_PX, r.centre_px[1] - AREA_Y0_PX) for r in result.records]
    if len(pts) > 1:
        cv2.polylines(img, [np.round(np.array(pts)).astype(np.int32)], False, (0, 220, 255), 2,
                      cv2.LINE_AA)
    if pts:
        cv2.circle(img, tuple(int(round(v)) for v in pts[0]), 6, (0, 0, 255), 2)
        cv2.circle(img, tuple(int(round(v)) for v in pts[-1]), 4, (255, 80, 0), -1)
    d = result.desired
    if d:
        cx, cy = int(round(d["cx_mm"] / MM_PER_PX)), int(round(d["cy_mm"] / MM_PER_PX))
        cv2.drawMarker(img, (cx, cy), (0, 200, 0), cv2.MARKER_CROSS, 18, 2)
    out = np.full((h, AREA_W_PX + 40, 3), 255, np.uint8)
    out[40:40 + AREA_H_PX, 20:20 + AREA_W_PX] = img
    cv2.putText(out, "target centre: start (red), path, end (blue), s* (green)", (20, 25),
                cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return out


# --------------------------------------------------------------------------- sonotrackd servo-sim
def configure(p: Any) -> None:
    from daemon.argtypes import count

    p.add_argument("--config", metavar="FILE", help="configuration ([servo], tracking)")
    p.add_argument("--dx-mm", type=float, default=10.0, help="start offset of cx (mm)")
    p.add_argument("--dy-mm", type=float, default=-8.0, help="start offset of cy (mm)")
    p.add_argument("--dtheta-deg", type=float, default=20.0, help="start offset of theta")
    p.add_argument("--frames", type=count, default=100, metavar="N")
    p.add_argument("--lag-frames", type=int, choices=range(0, 4), default=2,
                   help="the robot's lag (frames)")
    p.add_argument("--noise-mm-s", type=float, default=0.1, help="velocity noise (sigma)")
    p.add_argument("--noise-deg-s", type=float, default=0.1, help="angular velocity noise")
    p.add_argument("--lambda", dest="gain", type=float, metavar="PER_S",
                   help="lambda of every axis (default: [servo] gains)")
    p.add_argument("--gain", dest="gain_law", choices=("constant", "adaptive"),
                   help="the gain law (default: [servo] gain); adaptive: --lambda far from "
                   "s*, [servo] gain_at_zero_per_s at s*")
    p.add_argument("--lose-at", type=count, metavar="FRAME", help="the target vanishes here")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--png", metavar="FILE", help="draw the convergence here")


def run(args: Any) -> int:
    from daemon.config import load_settings
    from daemon.errors import UsageError

    settings = load_settings(args.config)
    servo = settings.servo
    if args.gain is not None:
        if not (math.isfinite(args.gain) and 0 < args.gain <= 50):
            raise UsageError(f"--lambda {args.gain}: must be in (0, 50] per second")
        servo = servo.model_copy(update={"gain_vx_per_s": args.gain,
                                         "gain_vy_per_s": args.gain,
                                         "gain_wz_per_s": args.gain})
    if args.gain_law is not None:
        servo = servo.model_copy(update={"gain": args.gain_law})
    far = max(servo.gain_vx_per_s, servo.gain_vy_per_s, servo.gain_wz_per_s)
    if servo.gain == "adaptive" and servo.gain_at_zero_per_s < far:
        raise UsageError(f"--lambda {far:g}: above [servo] gain_at_zero_per_s = "
                         f"{servo.gain_at_zero_per_s:g} (the adaptive gain only rises)")
    for name in ("dx_mm", "dy_mm", "dtheta_deg", "noise_mm_s", "noise_deg_s"):
        v = getattr(args, name)
        if not math.isfinite(v) or (name.startswith("noise") and v < 0):
            raise UsageError(f"--{name.replace('_', '-')} {v}: must be a finite number"
                             + (" >= 0" if name.startswith("noise") else ""))
    sim = SimConfig(dx_mm=args.dx_mm, dy_mm=args.dy_mm, dtheta_deg=args.dtheta_deg,
                    frames=args.frames, fps=settings.loop.fps, lag_frames=args.lag_frames,
                    noise_mm_s=args.noise_mm_s, noise_deg_s=args.noise_deg_s, seed=args.seed,
                    lose_at=args.lose_at)
    result = simulate(settings, servo, sim)
    s = summarise(result, sim.fps)
    _print(result, s, sim)
    if args.png:
        try:
            plot_png(result, args.png, f"servo-sim: start ({sim.dx_mm:g} mm, {sim.dy_mm:g} mm, "
                     f"{sim.dtheta_deg:g} deg), lag {sim.lag_frames} frames, {servo.gain} gain")
        except OSError as err:
            raise UsageError(f"--png {args.png}: cannot write: {err.strerror or err}") from None
        print(f"plot: {args.png}")
    return 0


def _print(result: SimResult, s: Summary, sim: SimConfig) -> None:
    print("frame  t_s   e_cx_mm  e_cy_mm  e_theta_deg  vx_mm_s  vy_mm_s  wz_deg_s  valid")
    for r in result.records:
        if r.frame % 10 and r.frame != len(result.records) - 1 and r.valid:
            continue
        v = r.command.velocity
        print(f"{r.frame:5d} {r.t_s:5.2f} {r.error[0]:8.3f} {r.error[1]:8.3f} "
              f"{r.error[2]:12.3f} {v[0]:8.3f} {v[1]:8.3f} {v[2]:9.3f}  "
              f"{'yes' if r.command.valid else 'no: ' + r.command.reason}")
    conv = (f"frame {s.converged_frame} ({s.converged_s:.2f} s)" if s.converged_frame is not None
            else f"not within {len(result.records)} frames")
    print(f"converged (|e| < {TOLERANCE[0]} mm, {TOLERANCE[2]} deg): {conv}")
    print("final |e| (last 10 frames, measured): "
          f"{s.final_error[0]:.3f} mm, {s.final_error[1]:.3f} mm, {s.final_error[2]:.3f} deg")
    print("overshoot (fraction of e0): " + ", ".join(f"{o:.3f}" for o in s.overshoot))
