"""Write a calibration profile into a sonotrack TOML file, safely.

* Comments and layout stay: the file is edited as a tomlkit document, only the profile's keys
  change (a profile that does not exist yet gets its own ``[calibration.profiles.NAME]``).
* The result must validate (``daemon.config.load_settings``) before it replaces anything; if it
  does not, nothing is written.
* Atomic: the new text goes to a temporary file in the same folder, is fsynced, and renamed over
  the old one (readers see the old file or the new one, never half of either); then the folder
  is fsynced so the rename survives a power cut.
* The previous file is kept as ``NAME.YYYYmmdd-HHMMSS.bak`` beside it (never overwritten).
"""

from __future__ import annotations

import contextlib
import os
import re
import stat
import tempfile
import time
import tomllib
from collections.abc import MutableMapping
from dataclasses import dataclass
from pathlib import Path

import tomlkit
from tomlkit.exceptions import TOMLKitError

from daemon.config import MAX_PROFILE_ID, CalibrationConfig, load_settings
from daemon.errors import CalibrationError, ConfigError

PROFILE_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
#: keys this module may write into a profile
PROFILE_KEYS = ("sx_mm_per_px", "sy_mm_per_px", "depth_mm", "sx_sigma", "sy_sigma")


@dataclass(frozen=True)
class WriteResult:
    path: Path
    backup: Path
    created_profile: bool
    keys: tuple[str, ...]
    activated: bool = False  # calibration.active now names the profile
    #: the stable id a new profile was given (None: an existing profile, or no profile has ids)
    new_id: int | None = None


def next_profile_id(cal: CalibrationConfig) -> int | None:
    """The id for a profile being created: one above the largest in use (an id a PLC may still
    hold for a removed profile is not handed out again), else the smallest free one. None when
    no profile has an id (the registers number profiles by sorted name then)."""
    used = {p.id for p in cal.profiles.values() if p.id is not None}
    if not used:
        return None
    if max(used) < MAX_PROFILE_ID:
        return max(used) + 1
    free = next((i for i in range(MAX_PROFILE_ID + 1) if i not in used), None)
    if free is None:
        raise CalibrationError("calibration.profiles: every profile id is taken")
    return free


def check_writable(path: str | Path) -> Path:
    """The real file behind ``path`` (symlinks resolved), if it can be replaced; else a
    CalibrationError now, before any measuring."""
    p = Path(os.path.realpath(path))
    if not p.is_file():
        raise CalibrationError(f"{path}: configuration file does not exist")
    if not os.access(p.parent, os.W_OK | os.X_OK):
        raise CalibrationError(f"{path}: cannot write into {p.parent} (permission denied)")
    if not os.access(p, os.R_OK):
        raise CalibrationError(f"{path}: cannot read the configuration (permission denied)")
    return p


def check_profile_name(name: str) -> str:
    if not PROFILE_NAME.match(name or ""):
        raise CalibrationError(
            f"--profile {name!r}: use 1-64 letters, digits, '_' or '-' (e.g. depth_75mm)"
        )
    return name


def updated_text(
    original: str,
    profile: str,
    values: dict[str, float],
    implicit_profiles: dict[str, dict[str, float]] | None = None,
    activate: bool = False,
    new_id: int | None = None,
) -> tuple[str, bool]:
    """The file's text with ``values`` set in ``[calibration.profiles.<profile>]``, and whether
    the profile had to be created. Other keys, comments and layout are kept. ``activate``:
    ``calibration.active`` is set to the profile too; ``new_id``: the ``id`` a created profile
    gets (an existing profile keeps its own).

    A file without a ``calibration.profiles`` table runs on the built-in profiles; a new table
    would replace them, so ``implicit_profiles`` (name -> keys) are written out with it and the
    configuration keeps its meaning.
    """
    unknown = set(values) - set(PROFILE_KEYS)
    if unknown:
        raise CalibrationError(f"not a calibration profile key: {', '.join(sorted(unknown))}")
    try:
        doc = tomlkit.parse(original)
    except TOMLKitError as err:
        raise CalibrationError(f"configuration is not valid TOML: {err}") from None
    cal = doc.get("calibration")
    if cal is None:
        cal = tomlkit.table()
        doc.add("calibration", cal)
    if not isinstance(cal, MutableMapping):
        raise CalibrationError("calibration: is not a table in the configuration")
    profiles = cal.get("profiles")
    if profiles is None:
        profiles = tomlkit.table(is_super_table=True)
        cal.add("profiles", profiles)
        for name, keys in (implicit_profiles or {}).items():
            if name != profile:
                implicit = tomlkit.table()
                for k, v in keys.items():
                    implicit.add(k, v)
                implicit.add(tomlkit.nl())
                profiles.add(name, implicit)
    if not isinstance(profiles, MutableMapping):
        raise CalibrationError("calibration.profiles: is not a table in the configuration")
    created = profile not in profiles
    if created:
        table = tomlkit.table()
        if new_id is not None:
            table.add("id", new_id)
            values = {"id": new_id, **values}
        for k in PROFILE_KEYS:
            if k in values:
                table.add(k, values[k])
        table.add(tomlkit.nl())
        profiles[profile] = table
    else:
        table = profiles[profile]
        if not isinstance(table, MutableMapping):
            raise CalibrationError(f"calibration.profiles.{profile}: is not a table")
        for k in PROFILE_KEYS:
            if k in values:
                table[k] = values[k]
    if activate:
        cal["active"] = profile
    new_text = tomlkit.dumps(doc)
    _check_only_profile_changed(original, new_text, profile, values, implicit_profiles, activate)
    return new_text, created


def _check_only_profile_changed(
    original: str,
    new_text: str,
    profile: str,
    values: dict[str, float],
    implicit_profiles: dict[str, dict[str, float]] | None,
    activate: bool = False,
) -> None:
    """The edited document must mean the old one plus exactly the new values: a guard against
    layouts the editor may mishandle (dotted keys spread over tables, for one)."""
    try:
        old, new = tomllib.loads(original), tomllib.loads(new_text)
    except tomllib.TOMLDecodeError as err:
        raise CalibrationError(f"edited configuration would not parse: {err}") from None
    cal = old.setdefault("calibration", {})
    if "profiles" not in cal:
        cal["profiles"] = {k: dict(v) for k, v in (implicit_profiles or {}).items()}
    cal["profiles"].setdefault(profile, {}).update(values)
    if activate:
        cal["active"] = profile
    if old != new:
        raise CalibrationError(
            f"cannot edit this configuration's layout safely (dotted keys?): write "
            f"[calibration.profiles.{profile}] as a table of its own, or set "
            + ", ".join(f"{k} = {v}" for k, v in values.items())
            + " by hand"
        )


def write_profile(
    path: str | Path, profile: str, values: dict[str, float], activate: bool = False
) -> WriteResult:
    """Set ``values`` in the profile of the file at ``path`` (see the module docstring), and
    with ``activate`` make it ``calibration.active``.

    Raises CalibrationError, with the file untouched, when it cannot be read, the result would
    not validate, or the write fails.
    """
    check_profile_name(profile)
    real = check_writable(path)
    try:
        original = real.read_bytes()
    except OSError as err:
        raise CalibrationError(f"{path}: cannot read: {err.strerror or err}") from None
    try:
        text = original.decode("utf-8")
    except UnicodeDecodeError:
        raise CalibrationError(f"{path}: configuration is not UTF-8 text") from None
    try:
        current = load_settings(real)
    except ConfigError as err:
        raise CalibrationError(f"not written: the configuration is invalid now: {err}") from None
    implicit = {
        name: p.model_dump(exclude_none=True)
        for name, p in current.calibration.profiles.items()
    }
    new_id = (next_profile_id(current.calibration)
              if profile not in current.calibration.profiles else None)
    new_text, created = updated_text(text, profile, values, implicit, activate, new_id)
    st = real.stat()
    mode = stat.S_IMODE(st.st_mode)
    tmp = _write_temp(real, new_text.encode("utf-8"), mode)
    with contextlib.suppress(OSError):  # keep the owner when allowed to (root)
        if (st.st_uid, st.st_gid) != (os.getuid(), os.getgid()):
            os.chown(tmp, st.st_uid, st.st_gid)
    try:
        try:
            load_settings(tmp)
        except ConfigError as err:
            msg = str(err).removeprefix(f"{tmp}: ").replace(str(tmp), str(path))
            raise CalibrationError(
                f"{path}: not written: with profile {profile!r} the configuration would not "
                f"validate: {msg}"
            ) from None
        backup = _write_backup(real, original, mode)
        try:
            os.replace(tmp, real)
        except OSError as err:
            raise CalibrationError(f"{path}: cannot replace: {err.strerror or err}") from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    _fsync_dir(real.parent)
    keys = tuple(k for k in PROFILE_KEYS if k in values)
    return WriteResult(real, backup, created, keys, activate, new_id if created else None)


def _write_temp(real: Path, data: bytes, mode: int) -> Path:
    try:
        fd, name = tempfile.mkstemp(prefix=f".{real.name}.", suffix=".tmp", dir=real.parent)
    except OSError as err:
        raise CalibrationError(f"{real}: cannot create a temporary file: {err.strerror}") from None
    tmp = Path(name)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
    except OSError as err:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise CalibrationError(f"{real}: cannot write: {err.strerror or err}") from None
    return tmp


def _write_backup(real: Path, original: bytes, mode: int) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for n in range(100):
        suffix = f".{stamp}.bak" if n == 0 else f".{stamp}-{n}.bak"
        backup = real.with_name(real.name + suffix)
        try:
            fd = os.open(backup, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
        except FileExistsError:
            continue
        except OSError as err:
            raise CalibrationError(f"{backup}: cannot write the backup: {err.strerror}") from None
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(original)
                f.flush()
                os.fsync(f.fileno())
        except OSError as err:
            with contextlib.suppress(FileNotFoundError):
                backup.unlink()
            raise CalibrationError(f"{backup}: cannot write the backup: {err.strerror}") from None
        return backup
    raise CalibrationError(f"{real}: too many backups from this second")


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
