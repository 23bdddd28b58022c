"""The FeatureVector: what every consumer (Modbus, serial, log, page) receives, once per frame.

Fail safe by construction: ``TargetFeatures.valid`` and ``StatusFlags.FEATURES_VALID`` are only
set when a fresh frame and a converged contour stand behind the numbers; consumers publish zeros
and a cleared valid bit otherwise (``target_publishable`` is that rule, for every output).

The feature fields of ``TargetFeatures`` are the one list of features (name, unit, meaning,
label, where the tracker's value comes from): ``FEATURES`` and ``FEATURE_FIELDS`` are read from
them, and the register map, the telegrams, the feature log, the status page and the tracking
pipeline derive from those, never from a copy.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict, dataclass, field
from enum import IntFlag, StrEnum
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from daemon.servo import ServoCommand


class TargetStatus(StrEnum):
    TRACKING = "tracking"
    LOST = "lost"
    ACQUIRING = "acquiring"
    IDLE = "idle"


class StatusFlags(IntFlag):
    """Status bits published to PLCs (bit numbers are part of the register-map contract)."""

    RUNNING = 1 << 0
    SOURCE_OK = 1 << 1
    TARGET_ACQUIRED = 1 << 2
    FEATURES_VALID = 1 << 3
    TRACKING_LOST = 1 << 4
    DATA_STALE = 1 << 5
    DEADLINE_MISSED = 1 << 6  # in the last second
    CALIBRATION_LOADED = 1 << 7
    ERROR = 1 << 8
    PAUSED = 1 << 9
    #: the frames come from a simulator (the phantom), not from a scanner
    SIMULATED = 1 << 10
    #: the feature log lost a line in the last few seconds, or cannot write now
    LOG_FAILED = 1 << 11
    #: the servo law is enabled (``[servo] enabled``, or a command): the vector carries a
    #: command (``FeatureVector.servo``), valid or not
    SERVO_ACTIVE = 1 << 12


class ErrorCode:
    """Error codes published beside the ERROR bit."""

    NONE = 0
    SOURCE_LOST = 1
    CONFIG_RELOAD_FAILED = 2
    DEADLINE = 3
    OUTPUT_FAILED = 4
    BAD_FRAME = 5
    LOG_FAILED = 6


@dataclass(frozen=True, slots=True)
class Feature:
    """What every consumer knows of one per-target feature, besides its name.

    ``unit`` and ``description`` go into the register map and its documentation; ``label`` is
    a short name for people (the status page's rows). ``frame`` and ``shape`` say where the
    tracker's value comes from: attribute ``shape`` of the contour's shape in image pixels
    (``"px"``) or in the active calibration (``"mm"``). ``servo`` marks the features a
    controller can servo on: desired values s* and errors e = s - s* exist for those.
    """

    name: str
    unit: str
    description: str
    label: str
    frame: Literal["px", "mm"]
    shape: str
    servo: bool = False


def _feature(unit: str, description: str, *, label: str, frame: Literal["px", "mm"],
             shape: str, servo: bool = False) -> Any:
    """A feature field of ``TargetFeatures`` (0.0 until tracked), described once."""
    about = Feature("", unit, description, label, frame, shape, servo)
    return field(default=0.0, metadata={"feature": about})


@dataclass(frozen=True, slots=True)
class TargetFeatures:
    """One target in one frame. Values are meaningful only when ``valid``.

    The feature fields below are the one list of features: ``FEATURES``, ``FEATURE_FIELDS``
    and ``SERVO_FIELDS`` are read from them, in this order (the order of the registers and
    the telegrams), and every consumer derives from those.
    """

    target_id: int
    status: TargetStatus
    valid: bool
    area_px: float = _feature("px2", "area in the image", label="area", frame="px", shape="area")
    cx_px: float = _feature(
        "px", "centre x in the image (x right, origin at the top-left pixel centre)",
        label="x", frame="px", shape="cx")
    cy_px: float = _feature(
        "px", "centre y in the image (y down)", label="y", frame="px", shape="cy")
    theta_deg: float = _feature(
        "deg", "orientation of the major axis in the image, (-90, 90], from the image +x "
        "axis, positive counter-clockwise as seen on screen; 0 for a circle; undefined "
        "(ANGLE_UNDEFINED) when semi-major / semi-minor is below 1.1", label="angle",
        frame="px", shape="theta_deg")
    semi_major_px: float = _feature(
        "px", "semi-major axis in the image", label="semi-major", frame="px",
        shape="semi_major")
    semi_minor_px: float = _feature(
        "px", "semi-minor axis in the image", label="semi-minor", frame="px",
        shape="semi_minor")
    eccentricity: float = _feature(
        "", "eccentricity of the equivalent ellipse, [0, 1)", label="eccentricity",
        frame="px", shape="eccentricity")
    area_mm2: float = _feature(
        "mm2", "area (active calibration)", label="area", frame="mm", shape="area",
        servo=True)
    cx_mm: float = _feature(
        "mm", "centre x (active calibration)", label="x (lateral)", frame="mm", shape="cx",
        servo=True)
    cy_mm: float = _feature(
        "mm", "centre y (active calibration)", label="y (depth)", frame="mm", shape="cy",
        servo=True)
    theta_mm_deg: float = _feature(
        "deg", "orientation of the major axis in mm space, (-90, 90], as theta_deg; "
        "undefined (ANGLE_UNDEFINED) when semi-major / semi-minor in mm is below 1.1",
        label="angle", frame="mm", shape="theta_deg", servo=True)
    semi_major_mm: float = _feature(
        "mm", "semi-major axis (active calibration)", label="semi-major", frame="mm",
        shape="semi_major")
    semi_minor_mm: float = _feature(
        "mm", "semi-minor axis (active calibration)", label="semi-minor", frame="mm",
        shape="semi_minor")
    iterations: int = 0
    #: how far to trust this frame's contour, 0..1 (edge support, creep, prediction, area
    #: rate, contrast); valid needs it at ``tracking.min_quality`` or above
    quality: float = 0.0
    stop: str = ""
    reason: str = ""
    contour_px: tuple[tuple[float, float], ...] | None = None

    def values(self) -> tuple[float, ...]:
        """Feature values in FEATURE_FIELDS order; zeros when not valid (fail safe)."""
        if not self.valid:
            return (0.0,) * len(FEATURE_FIELDS)
        return tuple(float(getattr(self, f)) for f in FEATURE_FIELDS)

    def errors(self, desired: dict[str, float] | None) -> tuple[float, ...]:
        """e = s - s* for SERVO_FIELDS (0 where not valid or no s* set)."""
        if not self.valid or not desired:
            return (0.0,) * len(SERVO_FIELDS)
        out = []
        for f in SERVO_FIELDS:
            s_star = desired.get(f)
            e = float(getattr(self, f)) - s_star if s_star is not None else 0.0
            if f.startswith("theta") and s_star is not None:
                e = (e + 90.0) % 180.0 - 90.0  # an axis angle: wrap to [-90, 90)
            out.append(e)
        return tuple(out)


#: the per-target features, in the order consumers (registers, telegrams) lay them out
FEATURES: tuple[Feature, ...] = tuple(
    dataclasses.replace(f.metadata["feature"], name=f.name)
    for f in dataclasses.fields(TargetFeatures)
    if "feature" in f.metadata
)
FEATURE_FIELDS: tuple[str, ...] = tuple(f.name for f in FEATURES)
#: features a controller can servo on; desired values s* and errors e = s - s* exist for these
SERVO_FIELDS: tuple[str, ...] = tuple(f.name for f in FEATURES if f.servo)
BY_NAME: dict[str, Feature] = {f.name: f for f in FEATURES}


#: below this ratio of semi-major to semi-minor axis the orientation is undefined (a round
#: target's angle swings from frame to frame); targets then carry ANGLE_UNDEFINED
ANGLE_MIN_AXIS_RATIO = 1.1


def angle_defined(t: TargetFeatures) -> bool:
    """Whether ``theta_deg`` and ``theta_mm_deg`` mean something: the axis ratio is at least
    ANGLE_MIN_AXIS_RATIO in pixels and in mm (False for a target without values)."""
    return all(a > 0.0 and a >= ANGLE_MIN_AXIS_RATIO * b for a, b in (
        (t.semi_major_px, t.semi_minor_px), (t.semi_major_mm, t.semi_minor_mm)))


def finite32(x: float) -> bool:
    """Whether ``x`` is a finite float32 (what registers and telegrams can carry)."""
    return math.isfinite(x) and abs(x) <= 3.4e38


def target_publishable(fv: FeatureVector | None, t: TargetFeatures | None) -> bool:
    """A target's values go out only when the frame and the target are valid and every value
    is finite in float32 (the fail-safe rule of every output: registers, telegrams)."""
    if fv is None or t is None or not fv.valid or not t.valid:
        return False
    return all(finite32(v) for v in t.values())


@dataclass(frozen=True, slots=True)
class FeatureVector:
    """Everything published for one processed frame (or one heartbeat without a frame)."""

    seq: int  # frame sequence number of the source (32-bit wrap left to the encoder)
    heartbeat: int  # increments on every loop tick that publishes, frames or not
    t_capture_s: float  # time.monotonic() at capture
    t_publish_s: float  # time.monotonic() when handed to outputs
    wall_time_s: float  # time.time() at publish, for logs
    flags: StatusFlags
    #: time.monotonic() from which these values are no longer valid: capture time +
    #: ``loop.stale_periods`` periods (set by the loop). Every output enforces it on its own
    #: clock (the monotonic clock is one clock for every process of the machine); infinity:
    #: no expiry given (vectors built outside the loop, in tests)
    t_expiry_s: float = math.inf
    error_code: int = ErrorCode.NONE
    proc_ms: float = 0.0
    latency_ms: float = 0.0
    dropped_frames: int = 0
    deadline_misses: int = 0
    #: lines the feature log could not write since the daemon started (disk full, read-only)
    feature_log_lost_lines: int = 0
    profile: str = ""
    targets: tuple[TargetFeatures, ...] = ()
    desired: dict[int, dict[str, float]] = field(default_factory=dict)
    #: the servo law's command for this vector (``daemon.servo``); None: servo disabled.
    #: An output sends ``servo.live(now)``: zero and not valid past its own expiry
    servo: ServoCommand | None = None

    @property
    def valid(self) -> bool:
        return bool(self.flags & StatusFlags.FEATURES_VALID)

    def expired(self, now_s: float) -> bool:
        """Whether the values are past their expiry at ``now_s`` (time.monotonic())."""
        return now_s >= self.t_expiry_s

    def as_expired(self) -> FeatureVector:
        """This vector as an output publishes it past its expiry: FEATURES_VALID and
        SOURCE_OK cleared (nobody vouches for the source any more), DATA_STALE set, every
        target not valid (its values then go out as zeros). RUNNING and the rest stay as the
        loop said them."""
        flags = (self.flags & ~(StatusFlags.FEATURES_VALID | StatusFlags.SOURCE_OK)) | (
            StatusFlags.DATA_STALE)
        targets = tuple(dataclasses.replace(t, valid=False, reason="expired") if t.valid else t
                        for t in self.targets)
        servo = self.servo.live(math.inf) if self.servo is not None else None  # zero, not valid
        return dataclasses.replace(self, flags=StatusFlags(flags), targets=targets, servo=servo)

    @property
    def vouches(self) -> bool:
        """Whether an output must take something back at the expiry (``as_expired`` would
        change what this vector says): it says valid, or source OK, or not yet stale."""
        return bool(self.flags & (StatusFlags.FEATURES_VALID | StatusFlags.SOURCE_OK)) or not (
            self.flags & StatusFlags.DATA_STALE)

    def live(self, now_s: float) -> FeatureVector:
        """This vector as valid at ``now_s``: itself before its expiry, ``as_expired`` after;
        its servo command zero past the command's own expiry (it may come first)."""
        if self.vouches and self.expired(now_s):
            return self.as_expired()
        if self.servo is not None and self.servo.valid and self.servo.expired(now_s):
            return dataclasses.replace(self, servo=self.servo.live(now_s))
        return self

    def takeback_s(self) -> float:
        """When an output must next rewrite what this vector says (time.monotonic()): its
        expiry if it vouches, or its servo command's if that is valid and sooner; infinity:
        never."""
        t = self.t_expiry_s if self.vouches else math.inf
        if self.servo is not None and self.servo.valid:
            t = min(t, self.servo.t_expiry_s)
        return t

    def to_json_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (finite floats only; flags as int and names)."""
        d = asdict(self)
        d["flags"] = int(self.flags)
        if not math.isfinite(d["t_expiry_s"]):
            d["t_expiry_s"] = None
        d["flag_names"] = [f.name for f in StatusFlags if f in self.flags]
        for t in d["targets"]:
            t["status"] = str(t["status"])
            for k, v in list(t.items()):
                if isinstance(v, float) and not math.isfinite(v):
                    t[k] = None
        d["desired"] = {str(k): v for k, v in self.desired.items()}
        if d["servo"] is not None and not math.isfinite(d["servo"]["t_expiry_s"]):
            d["servo"]["t_expiry_s"] = None
        return d
