"""The FeatureVector: what every consumer (Modbus, serial, log, page) receives, once per frame.

Fail safe by construction: ``TargetFeatures.valid`` and ``StatusFlags.FEATURES_VALID`` are only
set when a fresh frame and a converged contour stand behind the numbers; consumers publish zeros
and a cleared valid bit otherwise.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from enum import IntFlag, StrEnum
from typing import Any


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


class ErrorCode:
    """Error codes published beside the ERROR bit."""

    NONE = 0
    SOURCE_LOST = 1
    CONFIG_RELOAD_FAILED = 2
    DEADLINE = 3
    OUTPUT_FAILED = 4
    BAD_FRAME = 5


#: the per-target feature fields, in the order consumers (registers, telegrams) lay them out
FEATURE_FIELDS: tuple[str, ...] = (
    "area_px",
    "cx_px",
    "cy_px",
    "theta_deg",
    "semi_major_px",
    "semi_minor_px",
    "eccentricity",
    "area_mm2",
    "cx_mm",
    "cy_mm",
    "theta_mm_deg",
    "semi_major_mm",
    "semi_minor_mm",
)

#: features a controller can servo on; desired values s* and errors e = s - s* exist for these
SERVO_FIELDS: tuple[str, ...] = ("area_mm2", "cx_mm", "cy_mm", "theta_mm_deg")


@dataclass(frozen=True, slots=True)
class TargetFeatures:
    """One target in one frame. Values are meaningful only when ``valid``."""

    target_id: int
    status: TargetStatus
    valid: bool
    area_px: float = 0.0
    cx_px: float = 0.0
    cy_px: float = 0.0
    theta_deg: float = 0.0
    semi_major_px: float = 0.0
    semi_minor_px: float = 0.0
    eccentricity: float = 0.0
    area_mm2: float = 0.0
    cx_mm: float = 0.0
    cy_mm: float = 0.0
    theta_mm_deg: float = 0.0
    semi_major_mm: float = 0.0
    semi_minor_mm: float = 0.0
    iterations: int = 0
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


@dataclass(frozen=True, slots=True)
class FeatureVector:
    """Everything published for one processed frame (or one heartbeat without a frame)."""

    seq: int  # frame sequence number of the source (32-bit wrap left to the encoder)
    heartbeat: int  # increments on every loop tick that publishes, frames or not
    t_capture_s: float  # time.monotonic() at capture
    t_publish_s: float  # time.monotonic() when handed to outputs
    wall_time_s: float  # time.time() at publish, for logs
    flags: StatusFlags
    error_code: int = ErrorCode.NONE
    proc_ms: float = 0.0
    latency_ms: float = 0.0
    dropped_frames: int = 0
    deadline_misses: int = 0
    profile: str = ""
    targets: tuple[TargetFeatures, ...] = ()
    desired: dict[int, dict[str, float]] = field(default_factory=dict)

    @property
    def valid(self) -> bool:
        return bool(self.flags & StatusFlags.FEATURES_VALID)

    def to_json_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (finite floats only; flags as int and names)."""
        d = asdict(self)
        d["flags"] = int(self.flags)
        d["flag_names"] = [f.name for f in StatusFlags if f in self.flags]
        for t in d["targets"]:
            t["status"] = str(t["status"])
            for k, v in list(t.items()):
                if isinstance(v, float) and not math.isfinite(v):
                    t[k] = None
        d["desired"] = {str(k): v for k, v in self.desired.items()}
        return d
