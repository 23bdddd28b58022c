"""Configuration: pydantic models (the one home of every default), TOML loading, derived parameters.

The core sections (snake, preprocess, potential, calibration, roi, target, tracking, loop,
logging) are defined here; ``[source]`` and the output sections are assembled from the driver
registry (``settings_model``): each driver's config model lives with the driver, under
``[source.<kind>]`` for a source, at the top level for an output. ``Settings`` is that
assembled class (``from daemon.config import Settings`` works as before).

Unknown keys are errors, so a typo is never silently ignored; every error names the key path,
the offending value and the rule it breaks. ``config/default.toml`` mirrors these defaults and a
test keeps the two in agreement.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    create_model,
    field_validator,
    model_validator,
)

from daemon import registry
from daemon.errors import ConfigError, DriverError
from daemon.tracker.dynamics import DesignError, SnakeDesign

REPO_DEFAULT_PATH = Path(__file__).resolve().parent.parent / "config" / "default.toml"
#: where an installed daemon's configuration lives, and the variable that names another one
SYSTEM_CONFIG_PATH = Path("/etc/sonotrack/sonotrack.toml")
CONFIG_ENV = "SONOTRACK_CONFIG"

PositiveFloat = Annotated[float, Field(gt=0)]


class Section(BaseModel):
    """Base of every configuration table (drivers' tables too)."""

    # strict: TOML values have types, so "5020" is not a port and true is not 1 harmonic;
    # no NaN or infinity (a NaN time step or an infinite stale limit would be silent nonsense)
    model_config = ConfigDict(
        extra="forbid", validate_assignment=True, frozen=True, strict=True, allow_inf_nan=False
    )


_Section = Section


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


#: the largest profile id (65535 reads "no profile" in the registers)
MAX_PROFILE_ID = 0xFFFE


class CalibrationProfile(_Section):
    """Pixel spacing of one scanner depth setting."""

    id: int | None = Field(
        None, ge=0, le=MAX_PROFILE_ID,
        description="stable profile number (the registers' profile_index and cmd_profile)")
    sx_mm_per_px: PositiveFloat = 0.1
    sy_mm_per_px: PositiveFloat = 0.1
    depth_mm: float | None = Field(None, gt=0)
    sx_sigma: float | None = Field(None, ge=0)
    sy_sigma: float | None = Field(None, ge=0)


class CalibrationConfig(_Section):
    active: str = "default"
    profiles: dict[str, CalibrationProfile] = Field(
        default_factory=lambda: {"default": CalibrationProfile(id=0)}
    )

    @model_validator(mode="after")
    def _active_exists(self) -> CalibrationConfig:
        if self.active not in self.profiles:
            raise ValueError(
                f"calibration.active = {self.active!r}: no such profile "
                f"(have {sorted(self.profiles)})"
            )
        return self

    @model_validator(mode="after")
    def _ids_unique(self) -> CalibrationConfig:
        seen: dict[int, str] = {}
        for name, p in sorted(self.profiles.items()):
            if p.id is None:
                continue
            if p.id in seen:
                raise ValueError(
                    f"calibration.profiles.{name}.id = {p.id}: already the id of profile "
                    f"{seen[p.id]!r} (profile ids must be unique)")
            seen[p.id] = name
        return self

    def active_profile(self) -> CalibrationProfile:
        return self.profiles[self.active]

    def profile_numbers(self) -> dict[str, int]:
        """Profile name -> its number in the registers: its ``id``. Only when no profile
        has an id, the index in the sorted names (map version 1's numbering, which adding a
        profile changes); a profile without an id beside others with one has no number."""
        if any(p.id is not None for p in self.profiles.values()):
            return {n: p.id for n, p in sorted(self.profiles.items()) if p.id is not None}
        return {n: i for i, n in enumerate(sorted(self.profiles))}


def _vertex_pairs(value: Any) -> Any:
    """TOML gives each [x, y] vertex as an array; strict validation wants a pair."""
    if isinstance(value, list):
        return [tuple(v) if isinstance(v, list) else v for v in value]
    return value


class RoiConfig(_Section):
    """The scanner's image area: found automatically in the frame, or a given polygon."""

    mode: Literal["auto", "polygon"] = "auto"
    polygon: list[tuple[float, float]] | None = None
    margin_px: int = Field(4, ge=0, le=64, description="erosion of the found area")

    _vertices_as_pairs = field_validator("polygon", mode="before")(_vertex_pairs)

    @model_validator(mode="after")
    def _polygon_needed(self) -> RoiConfig:
        if self.mode == "polygon" and (self.polygon is None or len(self.polygon) < 3):
            raise ValueError("roi.polygon: mode 'polygon' needs at least 3 [x, y] vertices")
        return self


class TargetConfig(_Section):
    polarity: Literal["dark", "bright"] = "dark"


class InitialTarget(_Section):
    """``[[tracking.initial_targets]]``: a target to acquire on the first frame, given by one
    of a seed point inside it, an ellipse or a polygon (frame px); its ``name`` is logged
    with the target id it gets (the ids follow the list's order)."""

    name: str = ""
    seed: tuple[float, float] | None = None
    ellipse: tuple[float, float, float, float, float] | None = Field(
        None, description="centre x, y, semi-axes a, b (px), angle (deg, CCW on screen)")
    polygon: list[tuple[float, float]] | None = None

    @field_validator("seed", "ellipse", mode="before")
    @classmethod
    def _array_as_tuple(cls, value: Any) -> Any:
        """TOML gives an array; strict validation wants a tuple."""
        return tuple(value) if isinstance(value, list) else value

    _vertices_as_pairs = field_validator("polygon", mode="before")(_vertex_pairs)

    @model_validator(mode="after")
    def _one_shape(self) -> InitialTarget:
        given = [k for k in ("seed", "ellipse", "polygon") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of seed, ellipse or polygon"
                             + (f" (have {', '.join(given)})" if given else ""))
        if self.ellipse is not None and not (self.ellipse[2] > 0 and self.ellipse[3] > 0):
            raise ValueError("ellipse: the semi-axes a and b must be above 0 px")
        if self.polygon is not None and len(self.polygon) < 3:
            raise ValueError("polygon: at least 3 points")
        for x, y in ([self.seed] if self.seed else []) + list(self.polygon or []) + (
                [self.ellipse[:2]] if self.ellipse else []):
            if x < 0 or y < 0:
                raise ValueError(f"({x:g}, {y:g}): frame coordinates are 0 or more")
        return self


class TrackingConfig(_Section):
    """Frame-to-frame tracking and loss detection."""

    window_margin_px: int = Field(12, ge=4, le=256, description="window beyond the contour")
    loss_area_factor: float = Field(1.6, gt=1, description="largest area ratio in one frame")
    max_unconverged_frames: int = Field(8, ge=1)
    min_area_px: float = Field(40.0, gt=0)
    reacquire: bool = True
    otsu_levels: int = Field(3, ge=2, le=8, description="classes of the multi-level Otsu")
    morph_radius_px: int = Field(3, ge=0, le=32)
    max_targets: int = Field(4, ge=1, description="targets tracked at most (at most the "
                             "register map's target blocks)")
    min_quality: float = Field(
        0.5, ge=0, le=1, description="a converged contour is valid only at this quality (0..1)"
    )
    auto_targets: int = Field(
        1, ge=1, le=8, description="automatic acquisition finds up to this many targets")
    initial_targets: list[InitialTarget] = Field(
        default_factory=list, description="targets acquired on the first frame")

    @model_validator(mode="after")
    def _targets_fit(self) -> TrackingConfig:
        if self.auto_targets > self.max_targets:
            raise ValueError(f"auto_targets = {self.auto_targets}: more than max_targets = "
                             f"{self.max_targets}")
        if len(self.initial_targets) > self.max_targets:
            raise ValueError(f"initial_targets: {len(self.initial_targets)} targets, more than "
                             f"max_targets = {self.max_targets}")
        return self

    @field_validator("max_targets")
    @classmethod
    def _max_targets_in_the_map(cls, value: int) -> int:
        from daemon.registers.table import MAX_TARGETS  # the map's target blocks

        if value > MAX_TARGETS:
            raise ValueError(
                f"tracking.max_targets = {value}: the register map has {MAX_TARGETS} target "
                f"blocks (targets {MAX_TARGETS}..{value - 1} would never be published); at "
                f"most {MAX_TARGETS}")
        return value


# --------------------------------------------------------------------------- daemon sections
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


class ServoConfig(_Section):
    """``[servo]``: the visual-servoing law V = -lambda L+ e (``daemon.servo``; docs/servo.md).

    Off by default: a robot never moves on a vector from a configuration that did not ask."""

    enabled: bool = False
    interaction: Literal["current", "mean"] = Field(
        "current", description="L at the current features, or (L + L*) / 2 (thesis 3.6)")
    targets: list[int] = Field([0], min_length=1, description="targets servoed on, stacked")
    features: list[Literal["cx_mm", "cy_mm", "theta_mm_deg"]] = Field(
        ["cx_mm", "cy_mm", "theta_mm_deg"], min_length=1,
        description="features used (those with a desired value s*)")
    axes: list[Literal["vx", "vy", "wz"]] = Field(
        ["vx", "vy", "wz"], min_length=1, description="probe axes the robot may move")
    gain_vx_per_s: float = Field(1.0, gt=0, le=50, description="lambda of vx")
    gain_vy_per_s: float = Field(1.0, gt=0, le=50, description="lambda of vy")
    gain_wz_per_s: float = Field(1.0, gt=0, le=50, description="lambda of wz")
    gain: Literal["constant", "adaptive"] = Field(
        "constant", description="the gains as they are, or adaptive: from each gain_*_per_s "
        "far from s* up to gain_at_zero_per_s at s* (ViSP's vpAdaptiveGain)")
    gain_at_zero_per_s: float = Field(
        3.0, gt=0, le=50, description="adaptive: lambda at e = 0 (l0)")
    gain_slope_per_s_mm: float = Field(
        1.0, gt=0, description="adaptive: -d lambda / d|e| at e = 0 (l0'), 1/s per mm or deg")
    deadband_mm: float = Field(0.05, ge=0, description="|e| below this: 0 (cx, cy)")
    deadband_deg: float = Field(0.1, ge=0, description="|e| below this: 0 (theta)")
    max_v_mm_s: float = Field(10.0, gt=0, description="saturation of vx and vy")
    max_wz_deg_s: float = Field(10.0, gt=0, description="saturation of wz")
    max_acc_mm_s2: float = Field(50.0, gt=0, description="limit on the change of vx, vy")
    max_alpha_deg_s2: float = Field(100.0, gt=0, description="limit on the change of wz")
    timeout_s: float = Field(0.12, gt=0, description="a command older than this is zero")
    origin_x_mm: float = Field(
        19.2, description="probe frame origin (the rotation axis), x in the image's mm")
    origin_y_mm: float = Field(0.0, description="probe frame origin, depth in the image's mm")
    flip_x: bool = Field(False, description="probe x points to the image's left")

    @model_validator(mode="after")
    def _no_repeats(self) -> ServoConfig:
        for key in ("targets", "features", "axes"):
            values = getattr(self, key)
            if len(set(values)) != len(values):
                raise ValueError(f"servo.{key} = {values}: an entry is repeated")
        far = max(self.gain_vx_per_s, self.gain_vy_per_s, self.gain_wz_per_s)
        if self.gain == "adaptive" and self.gain_at_zero_per_s < far:
            raise ValueError(f"servo.gain_at_zero_per_s = {self.gain_at_zero_per_s:g}: below "
                             f"a gain far from s* ({far:g}); the adaptive gain only rises")
        return self


class LoggingConfig(_Section):
    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"


# --------------------------------------------------------------------------- assembled
#: ``source.kind`` when the file names none (the built-in simulator: runs without hardware)
DEFAULT_SOURCE_KIND = "phantom"


class SourceConfigBase(_Section):
    """``[source]``: ``kind`` and one ``[source.<kind>]`` table per registered source driver
    (the fields are added by ``settings_model`` from the registry)."""

    kind: str = DEFAULT_SOURCE_KIND
    allow_simulated: bool = Field(
        False, description="let the installed service (SONOTRACK_INSTALLED=1) run on a "
        "simulated source such as the phantom")

    @model_validator(mode="after")
    def _selected_source_checks(self) -> SourceConfigBase:
        driver = registry.source_drivers().get(self.kind)
        if driver is not None and driver.check is not None:
            driver.check(getattr(self, self.kind))
        return self

    def selected(self) -> Any:
        """The config model of the selected kind (``[source.<kind>]``)."""
        return getattr(self, self.kind)


class SettingsBase(_Section):
    """The whole configuration of one daemon: the core sections here, ``source`` and one
    section per output driver added from the registry (see ``settings_model``)."""

    snake: SnakeConfig = SnakeConfig()
    preprocess: PreprocessConfig = PreprocessConfig()
    potential: PotentialConfig = PotentialConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    roi: RoiConfig = RoiConfig()
    target: TargetConfig = TargetConfig()
    tracking: TrackingConfig = TrackingConfig()
    loop: LoopConfig = LoopConfig()
    logging: LoggingConfig = LoggingConfig()
    servo: ServoConfig = ServoConfig()

    def design(self) -> SnakeDesign:
        """Derived physical parameters and matrices (raises DesignError)."""
        from daemon.tracking import snake_design  # the one config -> tracker translation

        return snake_design(self.snake)


#: assembled models per set of drivers (the same set gives the same classes back, so settings
#: made before a test registered and unregistered a driver still compare equal)
_models: dict[tuple[registry.Driver, ...], tuple[type[SettingsBase], type[SourceConfigBase]]] = {}


def settings_model() -> type[SettingsBase]:
    """The ``Settings`` class of the drivers registered now (assembled once per set)."""
    return _assembled()[0]


def source_model() -> type[SourceConfigBase]:
    """The ``[source]`` model of the drivers registered now."""
    return _assembled()[1]


def _assembled() -> tuple[type[SettingsBase], type[SourceConfigBase]]:
    key = tuple(registry.drivers())
    got = _models.get(key)
    if got is not None:
        return got
    sources = registry.source_drivers()
    kinds = tuple(sources) or (DEFAULT_SOURCE_KIND,)
    default_kind = DEFAULT_SOURCE_KIND if DEFAULT_SOURCE_KIND in kinds else kinds[0]
    source_fields: dict[str, Any] = {"kind": (Literal[kinds], default_kind)}  # type: ignore[valid-type]
    for kind, d in sources.items():
        if kind == "kind":
            raise DriverError("a source driver cannot be named 'kind' (source.kind selects one)")
        source_fields[kind] = (d.config_model, d.config_model())
    source_cls = create_model("SourceConfig", __base__=SourceConfigBase, **source_fields)
    fields: dict[str, Any] = {"source": (source_cls, source_cls())}
    for d in registry.output_drivers():
        if d.section in SettingsBase.model_fields or d.section == "source":
            raise DriverError(f"output driver section {d.section!r} clashes with a core section")
        fields[d.section] = (d.config_model, d.config_model())
    settings_cls = create_model("Settings", __base__=SettingsBase, **fields)
    _models[key] = (settings_cls, source_cls)
    return settings_cls, source_cls


def __getattr__(name: str) -> Any:
    """``Settings`` and ``SourceConfig``: the models assembled from the registry."""
    if name == "Settings":
        return settings_model()
    if name == "SourceConfig":
        return source_model()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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


def settings_from_dict(data: dict[str, Any], origin: str = "<config>") -> SettingsBase:
    """Validate a parsed TOML document, including the stability of the snake design."""
    try:
        settings = settings_model().model_validate(data)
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


def find_config(
    explicit: str | Path | None, env: dict[str, str] | None = None
) -> tuple[Path | None, str]:
    """The configuration file to use and where that choice came from: ``--config``, else
    ``$SONOTRACK_CONFIG``, else ``/etc/sonotrack/sonotrack.toml`` when it exists, else None
    (the built-in defaults). A file named by the first two must exist (load_settings says so)."""
    env = os.environ if env is None else env
    if explicit:
        return Path(explicit), "--config"
    if env.get(CONFIG_ENV):
        return Path(env[CONFIG_ENV]), f"${CONFIG_ENV}"
    if SYSTEM_CONFIG_PATH.is_file():
        return SYSTEM_CONFIG_PATH, "system configuration"
    return None, "built-in default"


def load_settings(path: str | Path | None = None) -> SettingsBase:
    """Load and validate a TOML file; with no path, the built-in defaults.

    Refused with one line (a ConfigError), like any invalid file: a file that is not a regular
    file, is not UTF-8, changed or vanished while being read, or holds no setting at all (empty or
    comments only: taken as all-defaults, it would move every port and path)."""
    if path is None:
        return settings_from_dict({}, "<built-in default>")
    p = Path(path)
    raw = read_config_bytes(p)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"{p}: not UTF-8 text (byte 0x{raw[err.start]:02x} at offset {err.start}); "
            "save the file as UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from None
    if not data:
        raise ConfigError(
            f"{p}: empty configuration (no settings, only comments or blank lines); refused, "
            "not taken as all-defaults")
    return settings_from_dict(data, str(p))


def read_config_bytes(p: Path) -> bytes:
    """The bytes of the configuration file, refused if it is not a regular file or if it
    changed (vanished, replaced, rewritten) while it was read: half a file is never applied."""
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as err:
        raise ConfigError(f"{p}: cannot read configuration: {err.strerror or err}") from None
    try:
        before = os.fstat(fd)
        if not stat.S_ISREG(before.st_mode):
            raise ConfigError(f"{p}: not a regular file; cannot read configuration from it")
        chunks = []
        while chunk := os.read(fd, 1 << 16):
            chunks.append(chunk)
        raw = b"".join(chunks)
        after_fd = os.fstat(fd)
    except OSError as err:
        raise ConfigError(f"{p}: cannot read configuration: {err.strerror or err}") from None
    finally:
        os.close(fd)
    try:
        after_path: os.stat_result | None = os.stat(p)
    except FileNotFoundError:
        after_path = None
    except OSError as err:
        raise ConfigError(f"{p}: cannot read configuration: {err.strerror or err}") from None
    why = changed_while_read(before, after_fd, after_path, len(raw))
    if why:
        raise ConfigError(f"{p}: {why} while being read; not applied (try again)")
    return raw


def changed_while_read(before: os.stat_result, after_fd: os.stat_result,
                       after_path: os.stat_result | None, n_read: int) -> str:
    """Why a read of one file cannot be trusted ("" when it can): the path gone or pointing to
    another file, or the file's size or modification time moved during the read."""
    if after_path is None:
        return "vanished"
    if (after_path.st_dev, after_path.st_ino) != (before.st_dev, before.st_ino):
        return "replaced"
    if n_read != before.st_size or after_fd.st_size != before.st_size \
            or after_fd.st_mtime_ns != before.st_mtime_ns:
        return "changed"
    return ""


def _without_secrets(model: BaseModel) -> dict[str, Any]:
    """The model as JSON data with each secret (a field declared ``repr=False``, such as
    ``http.token``) replaced by whether it is set: a published checksum must not be a hash an
    attacker could test guesses of the secret against."""
    out = model.model_dump(mode="json")
    for name, info in type(model).model_fields.items():
        value = getattr(model, name)
        if not info.repr:
            out[name] = bool(value)
        elif isinstance(value, BaseModel):
            out[name] = _without_secrets(value)
    return out


def settings_checksum(settings: SettingsBase) -> int:
    """A 32-bit checksum of the effective configuration (published to PLCs), secrets left
    out (whether one is set counts). Keys sorted: the order in which the drivers' sections
    were assembled does not change it."""
    blob = json.dumps(_without_secrets(settings), sort_keys=True,
                      separators=(",", ":")).encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:4], "big")
