"""Configuration: pydantic models (the one home of every default), TOML loading, derived parameters.

Unknown keys are errors, so a typo is never silently ignored; every error names the key path,
the offending value and the rule it breaks. ``config/default.toml`` mirrors these defaults and a
test keeps the two in agreement.
"""

from __future__ import annotations

import hashlib
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from daemon.errors import ConfigError
from daemon.tracker.dynamics import DesignError, SnakeDesign, design_snake

REPO_DEFAULT_PATH = Path(__file__).resolve().parent.parent / "config" / "default.toml"

PositiveFloat = Annotated[float, Field(gt=0)]


class _Section(BaseModel):
    # strict: TOML values have types, so "5020" is not a port and true is not 1 harmonic;
    # no NaN or infinity (a NaN time step or an infinite stale limit would be silent nonsense)
    model_config = ConfigDict(
        extra="forbid", validate_assignment=True, frozen=True, strict=True, allow_inf_nan=False
    )


# --------------------------------------------------------------------------- tracker sections
class SnakeConfig(_Section):
    """Design of the Fourier snake (thesis sections 2.3-2.4): ratios, not raw gains."""

    harmonics: int = Field(6, ge=1, le=32, description="harmonics h of the contour")
    points: int = Field(256, ge=16, le=4096, description="contour points Np (h < Np/2)")
    max_iterations: int = Field(200, ge=1, le=10000)
    tolerance_px: float = Field(
        0.1, gt=0, description="mean point displacement over the convergence window"
    )
    convergence_window: int = Field(4, ge=1, le=100, description="iterations compared")
    alpha: PositiveFloat = 0.0027
    beta: PositiveFloat = 0.4020
    sensitivity: PositiveFloat = 0.03
    rho: float = Field(0.0, ge=0, description="balloon ratio |k3| / (k1 + k2)")
    balloon: Literal["expand", "contract"] = "expand"
    p: float = Field(0.90, lt=1, description="lowest discrete pole, in (0, 1)")
    dt: float | None = Field(None, description="time step override; default from p")
    force_norm: PositiveFloat = 56.0886
    base_harmonics: int = Field(6, ge=1, le=32)
    base_points: int = Field(256, ge=16, le=4096)

    @model_validator(mode="after")
    def _points_vs_harmonics(self) -> SnakeConfig:
        if not self.harmonics < self.points / 2:
            raise ValueError(
                f"snake.harmonics = {self.harmonics}: must be below snake.points / 2 "
                f"= {self.points / 2:g}"
            )
        return self


class PreprocessConfig(_Section):
    """Speckle filter then Gaussian smoothing, on the window around each contour."""

    speckle_filter: Literal["median", "mean", "none"] = "median"
    speckle_radius_px: int = Field(2, ge=0, le=32)
    gaussian_sigma_px: float = Field(1.5, ge=0, le=32)


class PotentialConfig(_Section):
    """Weights of E = Wroi (1 - ROI) + Wline I + Wedge Eedge + Wterm Eterm (+ region term)."""

    w_roi: float = Field(1.0, ge=0)
    w_line: float = Field(0.0, ge=0)
    w_edge: float = Field(0.3, ge=0)
    w_term: float = Field(0.0, ge=0)
    w_region: float = Field(1.0, ge=0, description="inside/outside mean-intensity balance")
    region_level: float = Field(
        0.6, gt=0, lt=1, description="boundary level between inside (0) and outside (1)"
    )
    local_levels: bool = Field(
        True,
        description="outside level measured along each normal (depth gain, neighbours), "
        "inside level following its depth trend",
    )


class CalibrationProfile(_Section):
    """Pixel spacing of one scanner depth setting."""

    sx_mm_per_px: PositiveFloat = 0.1
    sy_mm_per_px: PositiveFloat = 0.1
    depth_mm: float | None = Field(None, gt=0)
    sx_sigma: float | None = Field(None, ge=0)
    sy_sigma: float | None = Field(None, ge=0)


class CalibrationConfig(_Section):
    active: str = "default"
    profiles: dict[str, CalibrationProfile] = Field(
        default_factory=lambda: {"default": CalibrationProfile()}
    )

    @model_validator(mode="after")
    def _active_exists(self) -> CalibrationConfig:
        if self.active not in self.profiles:
            raise ValueError(
                f"calibration.active = {self.active!r}: no such profile "
                f"(have {sorted(self.profiles)})"
            )
        return self

    def active_profile(self) -> CalibrationProfile:
        return self.profiles[self.active]


class RoiConfig(_Section):
    """The scanner's image area: found automatically in the frame, or a given polygon."""

    mode: Literal["auto", "polygon"] = "auto"
    polygon: list[tuple[float, float]] | None = None
    margin_px: int = Field(4, ge=0, le=64, description="erosion of the found area")

    @field_validator("polygon", mode="before")
    @classmethod
    def _vertices_as_pairs(cls, value: Any) -> Any:
        """TOML gives each [x, y] vertex as an array; strict validation wants a pair."""
        if isinstance(value, list):
            return [tuple(v) if isinstance(v, list) else v for v in value]
        return value

    @model_validator(mode="after")
    def _polygon_needed(self) -> RoiConfig:
        if self.mode == "polygon" and (self.polygon is None or len(self.polygon) < 3):
            raise ValueError("roi.polygon: mode 'polygon' needs at least 3 [x, y] vertices")
        return self


class TargetConfig(_Section):
    polarity: Literal["dark", "bright"] = "dark"


class TrackingConfig(_Section):
    """Frame-to-frame tracking and loss detection."""

    window_margin_px: int = Field(12, ge=4, le=256, description="window beyond the contour")
    loss_area_factor: float = Field(1.6, gt=1, description="largest area ratio in one frame")
    max_unconverged_frames: int = Field(8, ge=1)
    min_area_px: float = Field(40.0, gt=0)
    reacquire: bool = True
    otsu_levels: int = Field(3, ge=2, le=8, description="classes of the multi-level Otsu")
    morph_radius_px: int = Field(3, ge=0, le=32)
    max_targets: int = Field(4, ge=1, le=8)
    min_quality: float = Field(
        0.5, ge=0, le=1, description="a converged contour is valid only at this quality (0..1)"
    )


# --------------------------------------------------------------------------- daemon sections
class PhantomSourceConfig(_Section):
    sequence: str = "lateral"
    seed: int = 1
    loop: bool = True
    realtime: bool = True


class VideoSourceConfig(_Section):
    path: str = ""
    realtime: bool = True
    loop: bool = False


class V4l2SourceConfig(_Section):
    device: str = Field("/dev/video0", min_length=1)
    usb_id: str | None = Field(None, pattern=r"^[0-9a-fA-F]{4}:[0-9a-fA-F]{4}$")
    fourcc: str = Field("YUYV", min_length=4, max_length=4)
    width: int = Field(640, ge=16)
    height: int = Field(480, ge=16)
    fps: float = Field(25.0, gt=0)
    read_timeout_s: float = Field(0.5, gt=0)
    reopen_backoff_min_s: float = Field(0.5, gt=0)
    reopen_backoff_max_s: float = Field(8.0, gt=0)
    usb_reset_after: int = Field(0, ge=0, description="failed reopens before a USB reset; 0 off")


class SourceConfig(_Section):
    kind: Literal["phantom", "video", "v4l2"] = "phantom"
    phantom: PhantomSourceConfig = PhantomSourceConfig()
    video: VideoSourceConfig = VideoSourceConfig()
    v4l2: V4l2SourceConfig = V4l2SourceConfig()

    @model_validator(mode="after")
    def _video_path(self) -> SourceConfig:
        if self.kind == "video" and not self.video.path:
            raise ValueError("source.video.path: kind 'video' needs a file or folder path")
        return self


class LoopConfig(_Section):
    fps: float = Field(25.0, gt=0, le=240)
    budget_ms: float = Field(25.0, gt=0, description="tracker time budget per frame")
    stale_periods: int = Field(3, ge=1, description="frame periods without a frame -> stale")
    auto_acquire: bool = True

    @model_validator(mode="after")
    def _budget_inside_period(self) -> LoopConfig:
        period_ms = 1000.0 / self.fps
        if not self.budget_ms < period_ms:
            raise ValueError(
                f"loop.budget_ms = {self.budget_ms:g}: must be below the frame period "
                f"1000 / loop.fps = {period_ms:g} ms"
            )
        return self


class FeatureLogConfig(_Section):
    enabled: bool = True
    directory: str = "out/features"
    max_bytes: int = Field(20_000_000, ge=4096)
    backups: int = Field(10, ge=0)
    flush: Literal["every_frame", "every_second"] = "every_second"
    contours: bool = Field(False, description="also log contour points (about 10 kB a frame)")


class LoggingConfig(_Section):
    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"


class ModbusTcpConfig(_Section):
    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = Field(5020, ge=0, le=65535, description="0: any free port")


class ModbusRtuConfig(_Section):
    enabled: bool = False
    port: str = Field("/dev/ttyUSB0", min_length=1)
    baudrate: int = Field(19200, gt=0)
    parity: Literal["N", "E", "O"] = "E"
    stopbits: Literal[1, 2] = 1


class ModbusConfig(_Section):
    unit_id: int = Field(1, ge=0, le=247)
    word_order: Literal["ABCD", "CDAB"] = "ABCD"
    read_only: bool = False
    allow: list[str] = Field(default_factory=list, description="client addresses; empty: any")
    stale_after_s: float = Field(
        0.5, gt=0, description="no feature vector for this long: published as stale"
    )
    server_cpus: list[int] = Field(
        default_factory=list,
        description="CPUs for the server process (keep it off the loop's core); empty: inherit",
    )
    tcp: ModbusTcpConfig = ModbusTcpConfig()
    rtu: ModbusRtuConfig = ModbusRtuConfig()

    @model_validator(mode="after")
    def _allow_parses(self) -> ModbusConfig:
        import ipaddress

        for i, entry in enumerate(self.allow):
            try:
                ipaddress.ip_network(entry.strip(), strict=False)
            except ValueError:
                raise ValueError(
                    f"modbus.allow[{i}] = {entry!r}: not an IP address or network"
                ) from None
        return self


class SerialStreamConfig(_Section):
    enabled: bool = False
    port: str = Field("/dev/ttyUSB1", min_length=1)
    baudrate: int = Field(115200, gt=0)
    format: Literal["binary", "ascii"] = "binary"
    queue_size: int = Field(8, ge=1, le=1024, description="telegrams waiting; more are dropped")
    write_timeout_s: float = Field(0.5, gt=0)
    reopen_interval_s: float = Field(1.0, gt=0, description="retry period while the port is gone")


class HttpConfig(_Section):
    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = Field(8080, ge=0, le=65535)
    allow_writes: bool = True
    stream_fps: float = Field(10.0, gt=0, le=25)


class RecordConfig(_Section):
    directory: str = ""
    max_queue_frames: int = Field(50, ge=1)


# --------------------------------------------------------------------------- root
class Settings(_Section):
    """The whole configuration of one daemon."""

    snake: SnakeConfig = SnakeConfig()
    preprocess: PreprocessConfig = PreprocessConfig()
    potential: PotentialConfig = PotentialConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    roi: RoiConfig = RoiConfig()
    target: TargetConfig = TargetConfig()
    tracking: TrackingConfig = TrackingConfig()
    source: SourceConfig = SourceConfig()
    loop: LoopConfig = LoopConfig()
    feature_log: FeatureLogConfig = FeatureLogConfig()
    logging: LoggingConfig = LoggingConfig()
    modbus: ModbusConfig = ModbusConfig()
    serial: SerialStreamConfig = SerialStreamConfig()
    http: HttpConfig = HttpConfig()
    record: RecordConfig = RecordConfig()

    def design(self) -> SnakeDesign:
        """Derived physical parameters and matrices (raises DesignError)."""
        return snake_design(self.snake)


def snake_design(s: SnakeConfig) -> SnakeDesign:
    return design_snake(
        harmonics=s.harmonics,
        points=s.points,
        alpha=s.alpha,
        beta=s.beta,
        sensitivity=s.sensitivity,
        rho=s.rho,
        balloon_sign=-1.0 if s.balloon == "expand" else 1.0,
        p=s.p,
        force_norm=s.force_norm,
        base_harmonics=s.base_harmonics,
        base_points=s.base_points,
        dt=s.dt,
    )


def _key_path(loc: tuple[int | str, ...]) -> str:
    """``("roi", "polygon", 1)`` -> ``roi.polygon[1]`` (the way a TOML reader names it)."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def _shown(value: Any) -> str:
    """A value as the file spells it: arrays in brackets, true/false in lower case."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_shown(v) for v in value) + "]"
    if isinstance(value, dict):
        return "a table"
    return repr(value)


def _format_errors(err: ValidationError, origin: str) -> str:
    lines = []
    for e in err.errors():
        loc = tuple(e["loc"])
        path = _key_path(loc)
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            lines.append(f"{origin}: {path}: unknown key (value {_shown(e['input'])})")
        elif e["type"] in ("model_type", "model_attributes_type", "dict_type"):
            lines.append(
                f"{origin}: {path} = {_shown(e['input'])}: must be a table "
                f"([{path}] with keys), not a single value"
            )
        elif e["type"] == "missing" and loc and isinstance(loc[-1], int):
            # a short array: pydantic names the missing item and gives the whole array
            lines.append(
                f"{origin}: {_key_path(loc[:-1])} = {_shown(e['input'])}: "
                f"needs {loc[-1] + 1} or more items"
            )
        elif msg.startswith(str(loc[0]) if loc else path):
            lines.append(f"{origin}: {msg}")
        else:
            lines.append(f"{origin}: {path} = {_shown(e['input'])}: {msg}")
    return "; ".join(lines)


def settings_from_dict(data: dict[str, Any], origin: str = "<config>") -> Settings:
    """Validate a parsed TOML document, including the stability of the snake design."""
    try:
        settings = Settings.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(err, origin)) from None
    try:
        settings.design()
    except DesignError as err:
        raise ConfigError(f"{origin}: {err}") from None
    except (ValueError, ArithmeticError) as err:  # numerics of a design far out of range
        raise ConfigError(
            f"{origin}: [snake]: no usable snake design from these values ({err})"
        ) from None
    return settings


def load_settings(path: str | Path | None = None) -> Settings:
    """Load and validate a TOML file; with no path, the built-in defaults."""
    if path is None:
        return settings_from_dict({}, "<built-in default>")
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise ConfigError(f"{p}: cannot read configuration: {err.strerror or err}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from None
    return settings_from_dict(data, str(p))


def settings_checksum(settings: Settings) -> int:
    """A 32-bit checksum of the effective configuration (published to PLCs)."""
    blob = settings.model_dump_json().encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:4], "big")
