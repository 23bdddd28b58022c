"""The visual-servoing law: the in-plane probe velocity that brings the features to s*.

Pure (no I/O, no clock of its own): ``ServoLaw.step(fv)`` turns one FeatureVector into one
``ServoCommand``, V = -Lambda L+ e (thesis eq. 3.5; with ``interaction = "mean"``,
L = (L + L*)/2, eq. 3.6; Lambda constant, or with ``gain = "adaptive"`` rising from the
configured gains far from s* to ``gain_at_zero_per_s`` at s*: ``adaptive_gain``), then a
deadband on e, a saturation and an acceleration limit on V. The state it keeps is the
previous command (for the acceleration limit) and nothing else.

Frames (docs/servo.md says it with figures):

- the features come in the image frame in mm (``cx_mm`` lateral from the image area's left
  edge, ``cy_mm`` depth from its top, ``theta_mm_deg`` counter-clockwise on screen);
- the probe frame P: origin at (``servo.origin_x_mm``, ``servo.origin_y_mm``) of the image
  frame (the robot's tool centre point, about which wz turns: the middle of the transducer
  face by default), x_P along the image's x (its opposite with ``servo.flip_x``), y_P along the
  beam (depth, away from the transducer), z_P = x_P x y_P (right-handed; with y down on screen
  z_P points into the screen, so a positive wz turns x_P towards y_P: clockwise on screen);
- V = (vx in mm/s, vy in mm/s, wz in deg/s) is the probe's velocity in P. The object is fixed,
  so a point p = (x, y) of P moves as p' = -v - w x p:
  x' = -vx + k y wz, y' = -vy - k x wz (k = pi/180 for wz in deg/s), theta' = +wz.
  Those are the rows of L for (cx, cy, theta); the README's theta row [0, 0, -1] is the
  thesis's angle (clockwise on screen with y down); sonotrack's theta is counter-clockwise, so
  its row is [0, 0, +1] (``tests/test_servo_frames.py`` checks every sign on the simulator's
  geometry). The area's row is zero in plane: it is never servoed on.

Fail safe: the command is zero and not valid whenever the servo is disabled, the vector is
not valid or has expired, a servoed target is not valid or has no s*, a value is not finite;
a valid command is only valid until ``t_expiry_s`` (its features' expiry, or its capture time
plus ``servo.timeout_s`` if sooner): ``ServoCommand.live(now)`` is what an output sends.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from daemon.config import ServoConfig
from daemon.features import FeatureVector, TargetFeatures

#: deg -> rad: the lever arm of wz (deg/s) on a point at distance y (mm)
K_RAD_PER_DEG = math.pi / 180.0
AXES: tuple[str, ...] = ("vx", "vy", "wz")
#: the features the law can use, in the rows' order
SERVOABLE: tuple[str, ...] = ("cx_mm", "cy_mm", "theta_mm_deg")


@dataclass(frozen=True, slots=True)
class ServoCommand:
    """One commanded probe velocity in the probe frame; zeros unless ``valid``."""

    valid: bool = False
    vx_mm_s: float = 0.0
    vy_mm_s: float = 0.0
    wz_deg_s: float = 0.0
    #: capture time (time.monotonic()) of the features behind it
    t_s: float = 0.0
    #: from this time.monotonic() on the command is zero (features' expiry or t_s + timeout)
    t_expiry_s: float = math.inf
    #: the servo is enabled (the loop sets SERVO_ACTIVE in the vector's flags beside it)
    active: bool = False
    #: the features used, "target:feature", in the rows' order
    used: tuple[str, ...] = ()
    #: the error e = s - s* of the used features, after the deadband (probe frame signs)
    error: tuple[float, ...] = ()
    #: the velocity before saturation and acceleration limit was larger
    limited: bool = False
    reason: str = ""

    @property
    def velocity(self) -> tuple[float, float, float]:
        """(vx mm/s, vy mm/s, wz deg/s); zeros when not valid."""
        if not self.valid:
            return (0.0, 0.0, 0.0)
        return (self.vx_mm_s, self.vy_mm_s, self.wz_deg_s)

    def expired(self, now_s: float) -> bool:
        return now_s >= self.t_expiry_s

    def live(self, now_s: float) -> ServoCommand:
        """This command as valid at ``now_s``: itself before its expiry, zero after."""
        if self.valid and self.expired(now_s):
            return zero(self.reason or "expired", self, "expired")
        return self


def zero(reason: str, like: ServoCommand | None = None, why: str = "") -> ServoCommand:
    """A zero, not valid command (``like``: keep its time, expiry and active flag)."""
    if like is None:
        return ServoCommand(reason=reason)
    return dataclasses.replace(like, valid=False, vx_mm_s=0.0, vy_mm_s=0.0, wz_deg_s=0.0,
                               error=(), limited=False, reason=why or reason)


def interaction_rows(feature: str, x_p_mm: float, y_p_mm: float) -> tuple[float, float, float]:
    """The row of L for one feature at the probe-frame point (x, y) mm (wz in deg/s)."""
    if feature == "cx_mm":
        return (-1.0, 0.0, K_RAD_PER_DEG * y_p_mm)
    if feature == "cy_mm":
        return (0.0, -1.0, -K_RAD_PER_DEG * x_p_mm)
    if feature == "theta_mm_deg":
        return (0.0, 0.0, 1.0)
    raise ValueError(f"feature {feature!r} has no in-plane interaction row")


def adaptive_gain(norm: float, at_zero_per_s: float, far_per_s: float,
                  slope_per_s: float) -> float:
    """lambda(|e|) = (l0 - linf) exp(-l0' |e| / (l0 - linf)) + linf (ViSP's vpAdaptiveGain):
    ``far_per_s`` (linf) far from s*, rising to ``at_zero_per_s`` (l0) at e = 0 with slope
    -``slope_per_s`` there. With l0 <= linf it is linf: a constant gain."""
    a = at_zero_per_s - far_per_s
    if a <= 0.0:
        return far_per_s
    return a * math.exp(-slope_per_s * abs(norm) / a) + far_per_s


def wrap_axis_deg(angle_deg: float) -> float:
    """An axis angle difference wrapped to [-90, 90) (as features.errors does)."""
    return (angle_deg + 90.0) % 180.0 - 90.0


class ServoLaw:
    """V = -Lambda L+ e with deadband, saturation and acceleration limit; one per loop."""

    def __init__(self, cfg: ServoConfig, period_s: float = 0.04) -> None:
        self.cfg = cfg
        self.period_s = period_s
        self.enabled = cfg.enabled  # a command (Modbus, page) may switch it at run time
        self._prev: ServoCommand | None = None
        self._prev_key: tuple[float, str] | None = None  # the capture and s* behind _prev

    def reconfigure(self, cfg: ServoConfig, period_s: float | None = None) -> None:
        """New settings from the next step; the velocity ramps from zero again."""
        self.cfg = cfg
        self.enabled = cfg.enabled
        if period_s is not None:
            self.period_s = period_s
        self._prev = None

    def set_enabled(self, on: bool) -> None:
        self.enabled = bool(on)
        if not on:
            self._prev = None

    # ------------------------------------------------------------------ the law
    def step(self, fv: FeatureVector) -> ServoCommand:
        """The command for this vector (a heartbeat repeating a capture repeats its command)."""
        prev = self._prev
        key = (fv.t_capture_s, repr(sorted(fv.desired.items())))
        if prev is not None and fv.valid and key == self._prev_key:
            return prev.live(fv.t_publish_s)
        cmd = self._command(fv)
        self._prev = cmd if cmd.valid else None
        self._prev_key = key
        return cmd

    def _command(self, fv: FeatureVector) -> ServoCommand:
        cfg = self.cfg
        expiry = min(fv.t_expiry_s, fv.t_capture_s + cfg.timeout_s)
        base = ServoCommand(t_s=fv.t_capture_s, t_expiry_s=expiry, active=self.enabled)
        if not self.enabled:
            return zero("", base, "servo disabled")
        if not fv.valid:
            return zero("", base, "features not valid")
        if fv.expired(fv.t_publish_s) or fv.t_publish_s >= expiry:
            return zero("", base, "features expired")
        rows = self._rows(fv)
        if isinstance(rows, str):
            return zero("", base, rows)
        used, L, e = rows
        v = self._velocity(L, e)
        if not all(math.isfinite(x) for x in v):
            return zero("", base, "no finite velocity")
        limited_v, limited = self._limit(v, fv.t_capture_s)
        return dataclasses.replace(
            base, valid=True, vx_mm_s=limited_v[0], vy_mm_s=limited_v[1],
            wz_deg_s=limited_v[2], used=used, error=tuple(float(x) for x in e),
            limited=limited)

    def _rows(self, fv: FeatureVector) -> tuple[tuple[str, ...], np.ndarray, np.ndarray] | str:
        """(used, L, e) over every servoed target's features with an s*, in the probe frame;
        or why there are none to use."""
        cfg = self.cfg
        by_id: dict[int, TargetFeatures] = {t.target_id: t for t in fv.targets}
        used: list[str] = []
        L_rows: list[tuple[float, ...]] = []
        errs: list[float] = []
        for tid in cfg.targets:
            t = by_id.get(tid)
            if t is None or not t.valid:
                return f"target {tid} not valid"
            desired = fv.desired.get(tid) or {}
            feats = [f for f in SERVOABLE if f in cfg.features and desired.get(f) is not None]
            if not feats:
                return f"target {tid}: no desired value s* for {', '.join(cfg.features)}"
            s = {f: float(getattr(t, f)) for f in SERVOABLE}
            s_star = {f: float(desired.get(f, s[f])) for f in SERVOABLE}
            if not all(math.isfinite(v) for v in (*s.values(), *s_star.values())):
                return f"target {tid}: a feature or s* is not finite"
            p, p_star = self.to_probe(s), self.to_probe(s_star)
            for f in feats:
                e = p[f] - p_star[f]
                if f == "theta_mm_deg":
                    e = wrap_axis_deg(e)
                band = cfg.deadband_deg if f == "theta_mm_deg" else cfg.deadband_mm
                errs.append(0.0 if abs(e) < band else e)
                row = np.array(interaction_rows(f, p["cx_mm"], p["cy_mm"]))
                if cfg.interaction == "mean":
                    row = 0.5 * (row + np.array(
                        interaction_rows(f, p_star["cx_mm"], p_star["cy_mm"])))
                L_rows.append(tuple(row))
                used.append(f"{tid}:{f}")
        return tuple(used), np.array(L_rows, dtype=float), np.array(errs, dtype=float)

    def to_probe(self, s: dict[str, float]) -> dict[str, float]:
        """Image-frame features (mm, deg) as the probe frame sees them (origin, flip)."""
        sign = -1.0 if self.cfg.flip_x else 1.0
        return {"cx_mm": sign * (s["cx_mm"] - self.cfg.origin_x_mm),
                "cy_mm": s["cy_mm"] - self.cfg.origin_y_mm,
                "theta_mm_deg": sign * s["theta_mm_deg"]}

    def _velocity(self, L: np.ndarray, e: np.ndarray) -> tuple[float, float, float]:
        """-Lambda L+ e over the allowed axes (the others stay zero)."""
        cols = [i for i, a in enumerate(AXES) if a in self.cfg.axes]
        v = np.zeros(3)
        if np.any(e):
            v[cols] = -np.linalg.pinv(L[:, cols], rcond=1e-9) @ e
        out = self.gains(e) * v
        return (float(out[0]), float(out[1]), float(out[2]))

    def gains(self, e: np.ndarray) -> np.ndarray:
        """Lambda per axis (vx, vy, wz): the configured gains, or with ``gain = "adaptive"``
        each one lambda(|e|) from it (far from s*) to ``gain_at_zero_per_s`` (at s*); |e| is
        the largest error after the deadband (mm or deg, ViSP's infinity norm)."""
        cfg = self.cfg
        far = (cfg.gain_vx_per_s, cfg.gain_vy_per_s, cfg.gain_wz_per_s)
        if cfg.gain != "adaptive":
            return np.array(far)
        norm = float(np.max(np.abs(e))) if e.size else 0.0
        return np.array([adaptive_gain(norm, cfg.gain_at_zero_per_s, g,
                                       cfg.gain_slope_per_s_mm) for g in far])

    def _limit(self, v: tuple[float, float, float], t_s: float
               ) -> tuple[tuple[float, float, float], bool]:
        """Saturation, then the acceleration limit; both scale the whole vector (or its
        change), so the direction of motion is kept."""
        cfg = self.cfg
        vmax = np.array([cfg.max_v_mm_s, cfg.max_v_mm_s, cfg.max_wz_deg_s])
        vel = np.array(v)
        ratio = float(np.max(np.abs(vel) / vmax))
        limited = ratio > 1.0
        if limited:
            vel = vel / ratio
        prev = self._prev
        p = np.array(prev.velocity) if prev is not None else np.zeros(3)
        dt = t_s - prev.t_s if prev is not None else self.period_s
        dt = min(max(dt, 1e-6), 2.0 * self.period_s)  # a gap does not allow a jump
        amax = np.array([cfg.max_acc_mm_s2, cfg.max_acc_mm_s2, cfg.max_alpha_deg_s2]) * dt
        dv = vel - p
        r = float(np.max(np.abs(dv) / amax))
        if r > 1.0:
            vel = p + dv / r
            limited = True
        return (float(vel[0]), float(vel[1]), float(vel[2])), limited
