"""The Modbus register map as data: one table of fields, from which everything else is derived.

The codec (``codec.encode_read_block``, ``codec.decode_field``), the write semantics
(``writes.decide_write``), ``sonotrackd registers`` (text and ``--json``) and
``docs/registers.md`` all read ``FIELDS``; nothing else lists an address. Addresses are
zero-based protocol addresses. The per-target feature fields follow ``features.FEATURES``.

Layout (MAP_VERSION 1):

- input registers 0..333 (FC04), mirrored read-only in holding registers 0..333 (FC03):
  identity 0..15, status 16..39 (``data_age_ms`` at 37 is computed at each read), target n
  (0..3) at 40 + 40 n .. 79 + 40 n (float32); the integer block for controllers without
  floats: integer status 200..209, the command handshake 210..213, the integer servo command
  214..217, integer target n at 220 + 26 n .. 245 + 26 n (int16 / int32, fixed scale by unit:
  ``INT_SCALES``), one read (200..323, 124 registers) for all of it; the servo command in
  floats 324..333 (``daemon.servo``: its velocity, its VALID bit, zero past its expiry);
- holding registers 1000..1013: the command word, its arguments and its id (FC06/FC16);
- holding registers 1100 + 10 n .. 1108 + 10 n: the desired features s* of target n.

32-bit values (uint32, int32 and float32) take two registers in the configured word order:
ABCD (the high word first, big-endian, the default) or CDAB (the low word first).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum, StrEnum
from typing import Any

from daemon.commands import FAILURE_HELP
from daemon.features import (
    ANGLE_MIN_AXIS_RATIO,
    FEATURES,
    SERVO_FIELDS,
    ErrorCode,
    FeatureVector,
    StatusFlags,
    TargetFeatures,
    TargetStatus,
    angle_defined,
    finite32,
    target_publishable,
)
from daemon.features import BY_NAME as FEATURE_BY_NAME

MAP_VERSION = 1
PRODUCT = "sonotrack"
MAX_TARGETS = 4  #: target blocks in the map (targets with a higher id are not published)

IDENTITY_BASE = 0
STATUS_BASE = 16
TARGET_BASE = 40
TARGET_STRIDE = 40
INT_STATUS_BASE = 200  #: the integer block: status (16-bit copies and scaled values)
HANDSHAKE_BASE = 210  #: the command handshake (the command's id, state and reason)
INT_TARGET_BASE = 220  #: integer target n at INT_TARGET_BASE + INT_TARGET_STRIDE n
INT_TARGET_STRIDE = 26
INT_SERVO_BASE = 214  #: the integer servo command (flags, vx, vy, wz), after the handshake
#: one past the integer block (200..323: one read)
INT_BLOCK_END = INT_TARGET_BASE + MAX_TARGETS * INT_TARGET_STRIDE
SERVO_BASE = INT_BLOCK_END  #: the servo command in floats (324..333), after the integer block
SERVO_COUNT = 10
READ_BLOCK_COUNT = SERVO_BASE + SERVO_COUNT  # 334 registers
COMMAND_BASE = 1000
DESIRED_BASE = 1100
DESIRED_STRIDE = 10

#: the largest FC03/FC04 read (Modbus application protocol: 125 registers)
MAX_READ_COUNT = 125
#: the register function codes served (the bit ones are ``bits.BIT_FUNCTION_CODES``); every
#: other function code gets exception 01 (illegal function)
SUPPORTED_FUNCTION_CODES: tuple[int, ...] = (3, 4, 6, 16)

FLOAT_CHECK_VALUE = 1234.5  #: a known float32 a PLC reads to verify its word order
ANY_TARGET = 0xFFFF  #: cmd_target value: the next free slot (acquire) or all targets (release)
NO_PROFILE = 0xFFFF  #: profile_index when the active profile is not in the identity's list
AGE_SATURATED_MS = 0xFFFF  #: data_age_ms at or beyond 65.535 s, and before any data

#: seed / ellipse coordinates accepted in commands (no image is larger than this)
MAX_IMAGE_PX = 8192.0


class Table(StrEnum):
    INPUT = "input"  # FC04; mirrored in holding registers at the same address (FC03)
    HOLDING = "holding"  # FC03 read, FC06/FC16 write


class RegType(StrEnum):
    UINT16 = "uint16"
    UINT32 = "uint32"
    INT16 = "int16"  # two's complement
    INT32 = "int32"  # two's complement, two registers in the word order
    FLOAT32 = "float32"
    STRING = "string"  # two ASCII characters per register, first in the high byte; NUL padded


#: the range of each integer type
INT_RANGES: dict[RegType, tuple[int, int]] = {
    RegType.INT16: (-0x8000, 0x7FFF),
    RegType.INT32: (-0x80000000, 0x7FFFFFFF),
}


@dataclass(frozen=True, slots=True)
class IntScale:
    """How a feature of one unit goes into the integer block: ``value = raw * scale``."""

    type: RegType
    scale: float
    unit: str  #: the unit of one count, as documented ("0.01 mm")


#: the integer block's encoding of every feature unit (``features.FEATURES`` carry the unit);
#: a feature with a unit missing here fails at import, so none is left out
INT_SCALES: dict[str, IntScale] = {
    "px": IntScale(RegType.INT16, 0.1, "0.1 px"),  # +-3276.7 px
    "px2": IntScale(RegType.INT32, 1.0, "px2"),
    "deg": IntScale(RegType.INT16, 0.01, "0.01 deg"),  # +-327.67 deg
    "": IntScale(RegType.INT16, 0.0001, "1/10000"),  # eccentricity 0..1
    "mm": IntScale(RegType.INT16, 0.01, "0.01 mm"),  # +-327.67 mm
    "mm2": IntScale(RegType.INT32, 0.01, "0.01 mm2"),  # +-21 474 836.47 mm2
    "mm/s": IntScale(RegType.INT16, 0.01, "0.01 mm/s"),  # +-327.67 mm/s (the servo's vx, vy)
    "deg/s": IntScale(RegType.INT16, 0.01, "0.01 deg/s"),  # +-327.67 deg/s (the servo's wz)
}
#: scale of the integer status block's times (proc_ms, latency_ms): 0.1 ms, saturating
INT_MS_SCALE = 0.1


class Command(IntEnum):
    """Codes written into ``cmd_code``; the arguments are read from the command registers."""

    NONE = 0
    ACQUIRE_SEED = 1
    ACQUIRE_ELLIPSE = 2
    RELEASE = 3
    PAUSE = 4
    RESUME = 5
    SELECT_PROFILE = 6
    START_RECORDING = 7
    STOP_RECORDING = 8
    SERVO_ENABLE = 9
    SERVO_DISABLE = 10


COMMAND_HELP: dict[Command, str] = {
    Command.NONE: "nothing (accepted, no effect)",
    Command.ACQUIRE_SEED: "acquire a target at the seed point (cmd_x_px, cmd_y_px) into cmd_target",
    Command.ACQUIRE_ELLIPSE: "acquire a target from the ellipse (cmd_x_px, cmd_y_px, cmd_a_px, "
    "cmd_b_px, cmd_theta_deg) into cmd_target",
    Command.RELEASE: "release target cmd_target (65535: all targets)",
    Command.PAUSE: "pause tracking (the loop keeps publishing, features not valid)",
    Command.RESUME: "resume tracking",
    Command.SELECT_PROFILE: "select calibration (depth) profile number cmd_profile",
    Command.START_RECORDING: "start recording frames",
    Command.STOP_RECORDING: "stop recording frames",
    Command.SERVO_ENABLE: "enable the servo law (SERVO_ACTIVE; docs/servo.md)",
    Command.SERVO_DISABLE: "disable the servo law (its command goes to 0, not valid)",
}

#: target_state codes
TARGET_STATE_CODES: dict[str, int] = {
    TargetStatus.IDLE: 0,
    TargetStatus.TRACKING: 1,
    TargetStatus.LOST: 2,
    TargetStatus.ACQUIRING: 3,
}

#: bits of t<n>_flags (and int_t<n>_flags)
TARGET_FLAG_VALID = 1 << 0
TARGET_FLAG_DESIRED_SET = 1 << 1
TARGET_FLAG_ANGLE_UNDEFINED = 1 << 2
#: int_t<n>_flags only: a value does not fit its integer (the integer values are then 0 and
#: VALID clear; the float block is not affected)
TARGET_FLAG_OVERRANGE = 1 << 3

TARGET_FLAG_HELP: dict[int, str] = {
    0: "VALID: the values of this target are valid (else all 0)",
    1: "DESIRED_SET: desired features s* are set for this target",
    2: "ANGLE_UNDEFINED: the target is nearly round (semi-major / semi-minor below "
    f"{ANGLE_MIN_AXIS_RATIO:g}, in px or mm): theta_deg and theta_mm_deg (and their errors) "
    "are not meaningful; only with VALID",
}
INT_TARGET_FLAG_HELP: dict[int, str] = {
    **TARGET_FLAG_HELP,
    3: "OVERRANGE: a value of this target does not fit its integer (this block's values are "
    "then 0 and VALID clear; the float block still has them)",
}


class CommandState(IntEnum):
    """``cmd_state``: where the last command written to ``cmd_code`` is."""

    IDLE = 0
    EXECUTING = 1
    DONE = 2
    FAILED = 3


COMMAND_STATE_HELP: dict[CommandState, str] = {
    CommandState.IDLE: "no command since the start",
    CommandState.EXECUTING: "accepted, being carried out",
    CommandState.DONE: "carried out",
    CommandState.FAILED: "failed; cmd_reason says why",
}
#: bits of servo_flags (and int_servo_flags)
SERVO_FLAG_VALID = 1 << 0
SERVO_FLAG_ACTIVE = 1 << 1
SERVO_FLAG_LIMITED = 1 << 2
#: int_servo_flags only: a velocity does not fit its int16 (the integer values are then 0 and
#: VALID clear; the float block still has them)
SERVO_FLAG_OVERRANGE = 1 << 3
SERVO_FLAG_HELP: dict[int, str] = {
    0: "VALID: the velocity is valid (else 0): the servo is enabled, its features valid and "
    "not expired, an s* is set; past the command's expiry it is 0 and VALID clear",
    1: "ACTIVE: the servo law is enabled (as SERVO_ACTIVE in status_flags)",
    2: "LIMITED: the saturation or the acceleration limit cut the velocity",
}
INT_SERVO_FLAG_HELP: dict[int, str] = {
    **SERVO_FLAG_HELP,
    3: "OVERRANGE: a velocity does not fit its integer (this block's values are then 0 and "
    "VALID clear; the float block still has them)",
}
#: the servo velocity: (name, unit, meaning), in the registers' order
SERVO_AXES: tuple[tuple[str, str, str], ...] = (
    ("vx_mm_s", "mm/s", "commanded probe velocity along x_P (docs/servo.md)"),
    ("vy_mm_s", "mm/s", "commanded probe velocity along y_P (the beam, into the tissue)"),
    ("wz_deg_s", "deg/s", "commanded probe turn rate about z_P (positive: clockwise on screen)"),
)

#: ``cmd_reason`` codes (``daemon.commands.Failure``)
COMMAND_REASON_HELP: dict[int, str] = {int(k): f"{k.name}: {v}" for k, v in FAILURE_HELP.items()}

_STATUS_BIT_HELP: dict[StatusFlags, str] = {
    StatusFlags.RUNNING: "the real-time loop is running and publishing",
    StatusFlags.SOURCE_OK: "frames are arriving from the source",
    StatusFlags.TARGET_ACQUIRED: "at least one target is acquired",
    StatusFlags.FEATURES_VALID: "the feature values of this frame are valid",
    StatusFlags.TRACKING_LOST: "a target was lost",
    StatusFlags.DATA_STALE: "no fresh frame behind the values (or the publisher stopped)",
    StatusFlags.DEADLINE_MISSED: "a frame deadline was missed in the last second",
    StatusFlags.CALIBRATION_LOADED: "a pixel-spacing calibration is loaded (mm values meaningful)",
    StatusFlags.ERROR: "an error is active; see error_code",
    StatusFlags.PAUSED: "tracking is paused by command",
    StatusFlags.SIMULATED: "the frames come from the built-in simulator (phantom), not a scanner",
    StatusFlags.LOG_FAILED: "the feature log cannot write, or lost lines in the last 5 s "
    "(lines are counted; tracking goes on)",
    StatusFlags.SERVO_ACTIVE: "the servo law is enabled (by [servo] enabled or a command): "
    "servo_flags says whether its command is valid",
}

_ERROR_CODE_HELP: dict[int, str] = {
    ErrorCode.NONE: "no error",
    ErrorCode.SOURCE_LOST: "the frame source is lost",
    ErrorCode.CONFIG_RELOAD_FAILED: "a configuration reload failed (old one kept)",
    ErrorCode.DEADLINE: "frame deadlines are being missed: a quarter or more of the last "
    "second's frames, and 2 or more (or all), were late (a lone late frame only sets "
    "DEADLINE_MISSED); the values stay valid",
    ErrorCode.OUTPUT_FAILED: "an output failed",
    ErrorCode.BAD_FRAME: "a frame had the wrong type or shape",
    ErrorCode.LOG_FAILED: "the feature log cannot write (lines are counted as lost)",
}

#: accepted range of each desired feature s*
DESIRED_RANGES: dict[str, tuple[float, float]] = {
    "area_mm2": (0.0, 1.0e6),
    "cx_mm": (-1.0e4, 1.0e4),
    "cy_mm": (-1.0e4, 1.0e4),
    "theta_mm_deg": (-180.0, 180.0),
}


@dataclass(slots=True)
class Context:
    """What one write of the read block is made of (per-target values prepared once)."""

    fv: FeatureVector | None
    identity: dict[str, Any]
    word_order: str
    commands_accepted: int = 0
    last_command: int = 0
    now_s: float = 0.0  #: time.monotonic() of the write (data_age_ms)
    #: the command handshake's registers (cmd_echo_id, cmd_echo_code, cmd_state, cmd_reason)
    handshake: tuple[int, int, int, int] = (0, 0, 0, 0)
    slots: list[TargetFeatures | None] = field(init=False)
    ok: list[bool] = field(init=False)
    vals: list[tuple[float, ...]] = field(init=False)
    errs: list[tuple[float, ...]] = field(init=False)
    int_ok: list[bool] = field(init=False)  #: the integer block's VALID per slot
    overrange: list[bool] = field(init=False)
    ints: list[tuple[int, ...]] = field(init=False)  #: features then errors, scaled
    servo: tuple[float, float, float] = field(init=False)  #: the live velocity (0: not valid)
    servo_bits: int = field(init=False)  #: servo_flags
    int_servo: tuple[int, int, int] = field(init=False)  #: the velocity in counts
    int_servo_bits: int = field(init=False)  #: int_servo_flags

    def __post_init__(self) -> None:
        self.servo, self.servo_bits = servo_values(self.fv, self.now_s)
        self.int_servo, self.int_servo_bits = _servo_ints(self.servo, self.servo_bits)
        self.slots = _slot_targets(self.fv)
        self.ok = [target_publishable(self.fv, t) for t in self.slots]
        zeros_v = (0.0,) * len(FEATURES)
        zeros_e = (0.0,) * len(SERVO_FIELDS)
        self.vals, self.errs = [], []
        for n, t in enumerate(self.slots):
            if not self.ok[n] or t is None or self.fv is None:
                self.vals.append(zeros_v)
                self.errs.append(zeros_e)
                continue
            self.vals.append(t.values())
            e = t.errors(self.fv.desired.get(n))
            self.errs.append(tuple(x if finite32(x) else 0.0 for x in e))
        zeros_i = (0,) * len(INT_TARGET_SCALES)
        self.ints, self.int_ok, self.overrange = [], [], []
        for n in range(MAX_TARGETS):
            scaled = _scaled_target(self.vals[n], self.errs[n]) if self.ok[n] else None
            self.overrange.append(self.ok[n] and scaled is None)
            self.int_ok.append(scaled is not None)
            self.ints.append(zeros_i if scaled is None else scaled)


Getter = Callable[[Context], Any]


@dataclass(frozen=True, slots=True)
class Field:
    """One entry of the register map."""

    name: str
    table: Table
    address: int
    type: RegType
    unit: str
    description: str
    group: str
    chars: int = 0  # STRING only: capacity in characters (2 per register)
    get: Getter | None = None  # read block: the value, from a Context
    writable: bool = False
    minimum: float | None = None  # writable: inclusive range
    maximum: float | None = None
    initial: float = 0  # writable: the value at start
    also: tuple[int, ...] = ()  # writable: accepted besides [minimum, maximum]
    values: dict[int, str] = field(default_factory=dict)  # enumerations: code -> meaning
    bits: dict[int, str] = field(default_factory=dict)  # bit fields: bit number -> meaning
    target: int | None = None  # per-target fields: the slot
    scale: float | None = None  # scaled integers: value = register value * scale

    @property
    def count(self) -> int:
        if self.type == RegType.STRING:
            return (self.chars + 1) // 2
        return 2 if self.type in (RegType.UINT32, RegType.INT32, RegType.FLOAT32) else 1

    @property
    def end(self) -> int:
        """One past the last register."""
        return self.address + self.count

    @property
    def mirrored(self) -> bool:
        return self.table == Table.INPUT

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "name": self.name,
            "table": str(self.table),
            "address": self.address,
            "count": self.count,
            "type": str(self.type),
            "unit": self.unit,
            "description": self.description,
            "access": "read-write" if self.writable else "read",
            "group": self.group,
        }
        if self.mirrored:
            d["mirrored_in"] = "holding"
        if self.writable:
            d["minimum"] = self.minimum
            d["maximum"] = self.maximum
            d["initial"] = self.initial
            if self.also:
                d["also"] = list(self.also)
        if self.values:
            d["values"] = {str(k): v for k, v in self.values.items()}
        if self.bits:
            d["bits"] = {str(k): v for k, v in self.bits.items()}
        if self.target is not None:
            d["target"] = self.target
        if self.scale is not None:
            d["scale"] = self.scale
        return d


# --------------------------------------------------------------------------- value getters
def _u16(x: Any) -> int:
    return int(x) & 0xFFFF


def _u32(x: Any) -> int:
    return int(x) & 0xFFFFFFFF


def _version_part(identity: dict[str, Any], i: int) -> int:
    parts = str(identity.get("version", "")).split(".")
    try:
        return int(parts[i]) & 0xFFFF
    except (IndexError, ValueError):
        return 0


def _slot_targets(fv: FeatureVector | None) -> list[TargetFeatures | None]:
    """Targets by slot (slot = target_id); ids outside the map are not published."""
    out: list[TargetFeatures | None] = [None] * MAX_TARGETS
    if fv is None:
        return out
    for t in fv.targets:
        if 0 <= t.target_id < MAX_TARGETS:
            out[t.target_id] = t
    return out


def scale_to_int(x: float, s: IntScale) -> int | None:
    """``x`` in counts of ``s.scale`` (rounded), or None when it does not fit ``s.type``."""
    if not math.isfinite(x):
        return None
    lo, hi = INT_RANGES[s.type]
    raw = round(x / s.scale)
    return raw if lo <= raw <= hi else None


def _int_target_scales() -> tuple[IntScale, ...]:
    missing = sorted({f.unit for f in FEATURES} - set(INT_SCALES))
    if missing:
        raise RuntimeError(f"registers: no integer scale for the feature units {missing}")
    return (*(INT_SCALES[f.unit] for f in FEATURES),
            *(INT_SCALES[FEATURE_BY_NAME[s].unit] for s in SERVO_FIELDS))


#: the scale of each integer target value: the features, then the errors of SERVO_FIELDS
INT_TARGET_SCALES: tuple[IntScale, ...] = _int_target_scales()
_INT_LIMITS = tuple((s.scale, *INT_RANGES[s.type]) for s in INT_TARGET_SCALES)


def _scaled_target(vals: tuple[float, ...], errs: tuple[float, ...]) -> tuple[int, ...] | None:
    """A publishable target's values and errors (finite: ``Context`` made sure) in counts;
    None when one does not fit (``scale_to_int``, inlined: once per target and frame)."""
    out = []
    for x, (scale, lo, hi) in zip((*vals, *errs), _INT_LIMITS, strict=True):
        raw = round(x / scale)
        if not lo <= raw <= hi:
            return None
        out.append(raw)
    return tuple(out)


def servo_values(fv: FeatureVector | None, now_s: float
                 ) -> tuple[tuple[float, float, float], int]:
    """The servo velocity as published at ``now_s`` and its servo_flags: zero and VALID
    clear unless the vector is valid and its command valid and not expired
    (``ServoCommand.live``; ``now_s`` 0: no clock, as for vectors built in tests)."""
    cmd = fv.servo if fv is not None else None
    if cmd is None:
        return (0.0, 0.0, 0.0), 0
    live = cmd.live(now_s) if now_s > 0.0 else cmd
    bits = SERVO_FLAG_ACTIVE if cmd.active else 0
    v = live.velocity
    if not (fv is not None and fv.valid and live.valid and all(finite32(x) for x in v)):
        return (0.0, 0.0, 0.0), bits
    bits |= SERVO_FLAG_VALID | (SERVO_FLAG_LIMITED if live.limited else 0)
    return v, bits


def _servo_ints(v: tuple[float, float, float], bits: int) -> tuple[tuple[int, int, int], int]:
    if not bits & SERVO_FLAG_VALID:
        return (0, 0, 0), bits
    scales = [INT_SCALES[unit] for _, unit, _ in SERVO_AXES]
    raw = tuple(round(x / sc.scale) for x, sc in zip(v, scales, strict=True))
    lo, hi = INT_RANGES[RegType.INT16]
    if not all(lo <= r <= hi for r in raw):
        return (0, 0, 0), (bits & ~SERVO_FLAG_VALID) | SERVO_FLAG_OVERRANGE
    return (raw[0], raw[1], raw[2]), bits


def _target_flags(ctx: Context, n: int, integer: bool = False) -> int:
    valid = ctx.int_ok[n] if integer else ctx.ok[n]
    flags = TARGET_FLAG_VALID if valid else 0
    if ctx.fv is not None and ctx.fv.desired.get(n):
        flags |= TARGET_FLAG_DESIRED_SET
    t = ctx.slots[n]
    if valid and t is not None and not angle_defined(t):
        flags |= TARGET_FLAG_ANGLE_UNDEFINED
    if integer and ctx.overrange[n]:
        flags |= TARGET_FLAG_OVERRANGE
    return flags


def _ms_tenths_u16(x_ms: float) -> int:
    """A time in ms as 0.1 ms counts in a uint16, saturating at 65535 (6553.5 ms)."""
    if not math.isfinite(x_ms) or x_ms <= 0.0:
        return 0
    return min(round(x_ms / INT_MS_SCALE), 0xFFFF)


def _target_state(ctx: Context, n: int) -> int:
    t = ctx.slots[n]
    return 0 if t is None else TARGET_STATE_CODES.get(t.status, 0)


def _target_iterations(ctx: Context, n: int) -> int:
    t = ctx.slots[n]
    return _u16(t.iterations) if ctx.ok[n] and t is not None else 0


def _target_quality(ctx: Context, n: int) -> int:
    t = ctx.slots[n]
    if not ctx.ok[n] or t is None or not math.isfinite(t.quality):
        return 0
    return _u16(round(1000.0 * min(max(t.quality, 0.0), 1.0)))


def profile_numbers(identity: dict[str, Any]) -> dict[str, int]:
    """Profile name -> its number in the registers (``profile_index``, ``cmd_profile``): the
    identity's ``profile_ids`` (the profiles' configured ``id``s), or for an identity without
    them the index in its sorted ``profiles``."""
    ids = identity.get("profile_ids")
    if ids is not None:
        return {str(k): int(v) for k, v in dict(ids).items()}
    return {str(name): i for i, name in enumerate(identity.get("profiles", ()))}


def profile_table(identity: dict[str, Any]) -> dict[int, str]:
    """Profile number -> name (what ``cmd_profile`` selects)."""
    return {num: name for name, num in profile_numbers(identity).items()}


def _profile_index(ctx: Context) -> int:
    if ctx.fv is None:
        return NO_PROFILE
    return profile_numbers(ctx.identity).get(ctx.fv.profile, NO_PROFILE)


def _fv(attr: str, conv: Callable[[Any], Any]) -> Getter:
    def get(ctx: Context) -> Any:
        return conv(getattr(ctx.fv, attr)) if ctx.fv is not None else conv(0)

    return get


def _ms_u32(x: float) -> int:
    return _u32(int(x * 1000.0)) if math.isfinite(x) else 0


def _ms_u16_saturated(x_s: float, rounding: Callable[[float], int] = int) -> int:
    """Seconds as whole ms in a uint16, 0..AGE_SATURATED_MS (saturating, never wrapping)."""
    if not math.isfinite(x_s) or x_s * 1000.0 >= AGE_SATURATED_MS:
        return AGE_SATURATED_MS
    return max(rounding(x_s * 1000.0), 0)


def data_age_ms(fv: FeatureVector | None, now_s: float) -> int:
    """``data_age_ms`` at ``now_s`` (time.monotonic()): whole ms since the capture of the
    values served, saturating at AGE_SATURATED_MS, which also means "no data yet". The server
    computes it at every read that covers it."""
    return AGE_SATURATED_MS if fv is None else _ms_u16_saturated(now_s - fv.t_capture_s)


def _expiry_ms(ctx: Context) -> int:
    fv = ctx.fv
    return 0 if fv is None else _ms_u16_saturated(fv.t_expiry_s - fv.t_capture_s, round)


# --------------------------------------------------------------------------- the table
def _add_integer_block(add: Callable[..., None], earlier: dict[str, Field]) -> None:
    """Integer status 200.., the handshake 210.., integer targets 220.. (see the module);
    ``earlier``: the fields made so far (the status fields copied here)."""
    I, U16 = Table.INPUT, RegType.UINT16
    a, g = INT_STATUS_BASE, "integer status"
    for i, name in enumerate(("status_flags", "error_code", "heartbeat", "targets_valid")):
        add(f"int_{name}", I, a + i, U16, "", f"{name}, as at {earlier[name].address}", g,
            get=earlier[name].get, values=earlier[name].values, bits=earlier[name].bits)
    add("int_frame_seq", I, a + 4, U16, "", "frame_seq, low 16 bits (wraps at 65535)", g,
        get=_fv("seq", _u16))
    add("int_profile_index", I, a + 5, U16, "", "profile_index, as at "
        f"{earlier['profile_index'].address}", g, get=_profile_index)
    add("int_proc_ms", I, a + 6, U16, "0.1 ms",
        "processing time of the frame, saturating at 65535", g,
        get=_fv("proc_ms", _ms_tenths_u16))
    add("int_latency_ms", I, a + 7, U16, "0.1 ms",
        "capture-to-publication latency, saturating at 65535", g,
        get=_fv("latency_ms", _ms_tenths_u16))

    a, g = HANDSHAKE_BASE, "command handshake"
    add("cmd_echo_id", I, a, U16, "",
        "cmd_id of the last command written to cmd_code (its state follows)", g,
        get=lambda c: c.handshake[0])
    add("cmd_echo_code", I, a + 1, U16, "", "cmd_code of that command", g,
        values={int(k): k.name for k in Command}, get=lambda c: c.handshake[1])
    add("cmd_state", I, a + 2, U16, "", "state of that command", g,
        values={int(k): f"{k.name}: {v}" for k, v in COMMAND_STATE_HELP.items()},
        get=lambda c: c.handshake[2])
    add("cmd_reason", I, a + 3, U16, "", "why it failed (FAILED), else 0", g,
        values=dict(COMMAND_REASON_HELP), get=lambda c: c.handshake[3])

    a, g = INT_SERVO_BASE, "integer servo"
    add("int_servo_flags", I, a, U16, "", "servo bits of this block", g,
        bits=dict(INT_SERVO_FLAG_HELP), get=lambda c: c.int_servo_bits)
    for i, (name, unit, desc) in enumerate(SERVO_AXES):
        sc = INT_SCALES[unit]
        add(f"int_servo_{name}", I, a + 1 + i, sc.type, sc.unit, desc, g, scale=sc.scale,
            get=lambda c, i=i: c.int_servo[i])

    for n in range(MAX_TARGETS):
        _add_integer_target(add, n)


def _add_servo_block(add: Callable[..., None]) -> None:
    """The servo command in floats, SERVO_BASE.. (docs/servo.md)."""
    I, a, g = Table.INPUT, SERVO_BASE, "servo"
    add("servo_frame_seq", I, a, RegType.UINT32, "",
        "frame_seq of the frame this command belongs to (for reads of this block alone)", g,
        get=_fv("seq", _u32))
    add("servo_flags", I, a + 2, RegType.UINT16, "", "servo bits", g,
        bits=dict(SERVO_FLAG_HELP), get=lambda c: c.servo_bits)
    for i, (name, unit, desc) in enumerate(SERVO_AXES):
        add(f"servo_{name}", I, a + 4 + 2 * i, RegType.FLOAT32, unit, desc, g,
            get=lambda c, i=i: c.servo[i])


def _add_integer_target(add: Callable[..., None], n: int) -> None:
    I, U16 = Table.INPUT, RegType.UINT16
    a, g = INT_TARGET_BASE + n * INT_TARGET_STRIDE, f"integer target {n}"
    add(f"int_t{n}_frame_seq", I, a, U16, "",
        "frame_seq, low 16 bits, of the frame these values belong to", g, target=n,
        get=_fv("seq", _u16))
    add(f"int_t{n}_flags", I, a + 1, U16, "", "target bits of this block", g, target=n,
        bits=dict(INT_TARGET_FLAG_HELP), get=lambda c, n=n: _target_flags(c, n, True))
    add(f"int_t{n}_state", I, a + 2, U16, "", "target state, as t<n>_state", g, target=n,
        values={v: str(k) for k, v in TARGET_STATE_CODES.items()},
        get=lambda c, n=n: _target_state(c, n))
    add(f"int_t{n}_quality", I, a + 3, U16, "1/1000", "quality, as t<n>_quality", g,
        target=n, get=lambda c, n=n: _target_quality(c, n))
    names = (*(f.name for f in FEATURES), *(f"e_{s}" for s in SERVO_FIELDS))
    descs = (*(f.description for f in FEATURES),
             *(f"error e = s - s* of {s} (0 when no s* is set)" for s in SERVO_FIELDS))
    off = a + 4
    for i, (name, desc, sc) in enumerate(zip(names, descs, INT_TARGET_SCALES, strict=True)):
        add(f"int_t{n}_{name}", I, off, sc.type, sc.unit, desc, g, target=n, scale=sc.scale,
            get=lambda c, n=n, i=i: c.ints[n][i])
        off += 2 if sc.type == RegType.INT32 else 1
    if off > a + INT_TARGET_STRIDE:
        raise RuntimeError(f"registers: integer target block needs {off - a} registers, "
                           f"has {INT_TARGET_STRIDE}")


def _build_fields() -> tuple[Field, ...]:
    fs: list[Field] = []
    I, H = Table.INPUT, Table.HOLDING
    U16, U32, F32, STR = RegType.UINT16, RegType.UINT32, RegType.FLOAT32, RegType.STRING

    def add(name: str, table: Table, address: int, type_: RegType, unit: str, desc: str,
            group: str, **kw: Any) -> None:
        fs.append(Field(name, table, address, type_, unit, desc, group, **kw))

    # identity
    a = IDENTITY_BASE
    add("product", I, a, STR, "", f"product name, ASCII ({PRODUCT!r})", "identity", chars=12,
        get=lambda c: str(c.identity.get("product", PRODUCT)))
    add("version_major", I, a + 6, U16, "", "software version, major", "identity",
        get=lambda c: _version_part(c.identity, 0))
    add("version_minor", I, a + 7, U16, "", "software version, minor", "identity",
        get=lambda c: _version_part(c.identity, 1))
    add("version_patch", I, a + 8, U16, "", "software version, patch", "identity",
        get=lambda c: _version_part(c.identity, 2))
    add("map_version", I, a + 9, U16, "", "version of this register map", "identity",
        get=lambda c: _u16(c.identity.get("map_version", MAP_VERSION)))
    add("config_checksum", I, a + 10, U32, "",
        "checksum of the effective configuration (changes with any setting; a secret "
        "counts as set or not)",
        "identity", get=lambda c: _u32(c.identity.get("config_checksum", 0)))
    add("max_targets", I, a + 12, U16, "", "target blocks in this map", "identity",
        get=lambda c: MAX_TARGETS)
    add("word_order", I, a + 13, U16, "", "word order of 32-bit values", "identity",
        values={0: "ABCD (high word first)", 1: "CDAB (low word first)"},
        get=lambda c: 1 if c.word_order == "CDAB" else 0)
    add("float_check", I, a + 14, F32, "",
        f"always {FLOAT_CHECK_VALUE}: read it to check the word order", "identity",
        get=lambda c: FLOAT_CHECK_VALUE)

    # status
    a = STATUS_BASE
    add("status_flags", I, a, U16, "", "status bits", "status",
        bits={f.bit_length() - 1: f"{f.name}: {_STATUS_BIT_HELP[f]}" for f in StatusFlags},
        get=lambda c: _u16(c.fv.flags) if c.fv is not None else 0)
    add("error_code", I, a + 1, U16, "", "error code beside the ERROR bit", "status",
        values={k: v for k, v in _ERROR_CODE_HELP.items()},
        get=_fv("error_code", _u16))
    add("heartbeat", I, a + 2, U16, "",
        "increments on every published loop tick (frame or not), wraps at 65535", "status",
        get=_fv("heartbeat", _u16))
    add("targets_valid", I, a + 3, U16, "", "number of targets with valid values", "status",
        get=lambda c: sum(c.ok))
    add("frame_seq", I, a + 4, U32, "", "frame sequence number of the source, wraps", "status",
        get=_fv("seq", _u32))
    add("capture_time_ms", I, a + 6, U32, "ms",
        "capture time of the frame (monotonic clock, wraps)", "status",
        get=_fv("t_capture_s", _ms_u32))
    add("wall_time_s", I, a + 8, U32, "s", "wall-clock time of publication (Unix time)",
        "status", get=_fv("wall_time_s", lambda x: _u32(x) if math.isfinite(x) else 0))
    add("proc_ms", I, a + 10, F32, "ms", "processing time of the frame", "status",
        get=_fv("proc_ms", float))
    add("latency_ms", I, a + 12, F32, "ms", "capture-to-publication latency", "status",
        get=_fv("latency_ms", float))
    add("dropped_frames", I, a + 14, U32, "", "frames dropped since start", "status",
        get=_fv("dropped_frames", _u32))
    add("deadline_misses", I, a + 16, U32, "", "frame deadlines missed since start", "status",
        get=_fv("deadline_misses", _u32))
    add("profile_index", I, a + 18, U16, "",
        "number of the active calibration profile: its id (calibration.profiles.<name>.id); "
        f"{NO_PROFILE}: a profile without an id", "status", get=_profile_index)
    add("commands_accepted", I, a + 19, U16, "",
        "commands accepted over Modbus since start, wraps", "status",
        get=lambda c: _u16(c.commands_accepted))
    add("last_command", I, a + 20, U16, "", "code of the last accepted command", "status",
        values={int(k): k.name for k in Command}, get=lambda c: _u16(c.last_command))
    add("data_age_ms", I, a + 21, U16, "ms",
        "age of the values served at the moment of this read (now minus capture time, "
        f"computed by the server at the read), saturating at {AGE_SATURATED_MS} "
        "(also before any data)", "status", get=lambda c: data_age_ms(c.fv, c.now_s))
    add("expiry_ms", I, a + 22, U16, "ms",
        "age at which these values expire (loop.stale_periods frame periods): past it "
        f"FEATURES_VALID and every VALID bit are clear and the values 0; {AGE_SATURATED_MS}: "
        "no expiry", "status", get=_expiry_ms)

    # targets
    for n in range(MAX_TARGETS):
        a = TARGET_BASE + n * TARGET_STRIDE
        g = f"target {n}"
        add(f"t{n}_frame_seq", I, a, U32, "",
            "frame_seq of the frame these values belong to (for reads of this block alone)",
            g, target=n, get=_fv("seq", _u32))
        add(f"t{n}_flags", I, a + 2, U16, "", "target bits", g, target=n,
            bits=dict(TARGET_FLAG_HELP), get=lambda c, n=n: _target_flags(c, n))
        add(f"t{n}_state", I, a + 3, U16, "", "target state", g, target=n,
            values={v: str(k) for k, v in TARGET_STATE_CODES.items()},
            get=lambda c, n=n: _target_state(c, n))
        add(f"t{n}_iterations", I, a + 4, U16, "", "contour iterations in this frame", g,
            target=n, get=lambda c, n=n: _target_iterations(c, n))
        add(f"t{n}_quality", I, a + 5, U16, "1/1000",
            "quality of this frame's contour, 0..1000 (edge support, creep, prediction, area "
            "rate, contrast; VALID needs tracking.min_quality); 0 when not valid", g,
            target=n, get=lambda c, n=n: _target_quality(c, n))
        for i, feat in enumerate(FEATURES):
            add(f"t{n}_{feat.name}", I, a + 6 + 2 * i, F32, feat.unit, feat.description, g,
                target=n, get=lambda c, n=n, i=i: c.vals[n][i])
        base_e = a + 6 + 2 * len(FEATURES)
        for i, fname in enumerate(SERVO_FIELDS):
            add(f"t{n}_e_{fname}", I, base_e + 2 * i, F32, FEATURE_BY_NAME[fname].unit,
                f"error e = s - s* of {fname} (0 when no s* is set)", g, target=n,
                get=lambda c, n=n, i=i: c.errs[n][i])

    _add_integer_block(add, {f.name: f for f in fs})
    _add_servo_block(add)

    # command block (writable)
    a = COMMAND_BASE
    add("cmd_code", H, a, U16, "",
        "command; writing it (alone or with its arguments in one write) executes it", "command",
        writable=True, minimum=0, maximum=max(Command),
        values={int(k): f"{k.name}: {COMMAND_HELP[k]}" for k in Command})
    add("cmd_target", H, a + 1, U16, "",
        f"target slot 0..{MAX_TARGETS - 1}; {ANY_TARGET}: next free slot / all", "command",
        writable=True, minimum=0, maximum=MAX_TARGETS - 1, also=(ANY_TARGET,),
        initial=ANY_TARGET)
    add("cmd_x_px", H, a + 2, F32, "px", "seed x / ellipse centre x", "command",
        writable=True, minimum=0.0, maximum=MAX_IMAGE_PX)
    add("cmd_y_px", H, a + 4, F32, "px", "seed y / ellipse centre y", "command",
        writable=True, minimum=0.0, maximum=MAX_IMAGE_PX)
    add("cmd_a_px", H, a + 6, F32, "px", "ellipse semi-axis a", "command",
        writable=True, minimum=0.0, maximum=MAX_IMAGE_PX)
    add("cmd_b_px", H, a + 8, F32, "px", "ellipse semi-axis b", "command",
        writable=True, minimum=0.0, maximum=MAX_IMAGE_PX)
    add("cmd_theta_deg", H, a + 10, F32, "deg", "ellipse orientation", "command",
        writable=True, minimum=-180.0, maximum=180.0)
    add("cmd_profile", H, a + 12, U16, "",
        "calibration profile number (its id, as profile_index reads it)", "command",
        writable=True, minimum=0, maximum=0xFFFE)
    add("cmd_id", H, a + 13, U16, "",
        "the command's id, chosen by the PLC (a new one for each command); cmd_echo_id "
        "echoes it", "command", writable=True, minimum=0, maximum=0xFFFF)

    # desired features s* (writable)
    for n in range(MAX_TARGETS):
        a = DESIRED_BASE + n * DESIRED_STRIDE
        g = f"desired {n}"
        for i, fname in enumerate(SERVO_FIELDS):
            lo, hi = DESIRED_RANGES[fname]
            add(f"t{n}_desired_{fname}", H, a + 2 * i, F32, FEATURE_BY_NAME[fname].unit,
                f"desired {fname} s*", g, target=n, writable=True, minimum=lo, maximum=hi)
        add(f"t{n}_desired_mask", H, a + 2 * len(SERVO_FIELDS), U16, "",
            "which s* are set; every accepted write to this block sends the set s* "
            "of this target to the tracker", g, target=n, writable=True, minimum=0,
            maximum=(1 << len(SERVO_FIELDS)) - 1,
            bits={i: f for i, f in enumerate(SERVO_FIELDS)})
    return tuple(fs)


FIELDS: tuple[Field, ...] = _build_fields()
BY_NAME: dict[str, Field] = {f.name: f for f in FIELDS}
READ_FIELDS: tuple[Field, ...] = tuple(f for f in FIELDS if f.table == Table.INPUT)
WRITE_FIELDS: tuple[Field, ...] = tuple(f for f in FIELDS if f.writable)


def holding_ranges() -> list[tuple[int, int]]:
    """Contiguous [start, end) runs of writable holding registers."""
    runs: list[tuple[int, int]] = []
    for f in sorted(WRITE_FIELDS, key=lambda f: f.address):
        if runs and runs[-1][1] == f.address:
            runs[-1] = (runs[-1][0], f.end)
        else:
            runs.append((f.address, f.end))
    return runs


def fields_overlapping(table: Table, start: int, count: int) -> list[Field]:
    return [f for f in FIELDS if f.table == table and f.address < start + count and f.end > start]


def identity_from_settings(settings: Any, version: str | None = None) -> dict[str, Any]:
    """The identity dict ``ModbusOutput`` publishes, from a ``daemon.config.Settings``."""
    from daemon import __version__
    from daemon.config import settings_checksum

    return {
        "product": PRODUCT,
        "version": version or __version__,
        "config_checksum": settings_checksum(settings),
        "map_version": MAP_VERSION,
        "profiles": sorted(settings.calibration.profiles),
        "profile_ids": settings.calibration.profile_numbers(),
    }
