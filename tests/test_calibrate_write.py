"""Writing a calibration profile: comments kept, only calibration lines change, validated before
the rename, atomic, with a backup; a refused write leaves the file byte for byte."""

from __future__ import annotations

import difflib
import hashlib
import os
import re
import shutil
from pathlib import Path

import pytest

from daemon.config import REPO_DEFAULT_PATH, load_settings
from daemon.errors import CalibrationError
from tools.config_write import updated_text, write_profile

CAL_LINE = re.compile(r"^(id|sx_mm_per_px|sy_mm_per_px|sx_sigma|sy_sigma|depth_mm) = [0-9.e-]+$")


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def config(tmp_path) -> Path:
    p = tmp_path / "sonotrack.toml"
    shutil.copyfile(REPO_DEFAULT_PATH, p)
    return p


def changed_lines(old: str, new: str) -> list[str]:
    return [
        line for line in difflib.ndiff(old.splitlines(), new.splitlines())
        if line.startswith(("+ ", "- "))
    ]


def test_update_keeps_comments_and_changes_only_calibration_lines(config) -> None:
    before = config.read_text()
    res = write_profile(config, "default", {"sx_mm_per_px": 0.2401, "sx_sigma": 0.0017})
    after = config.read_text()
    diff = changed_lines(before, after)
    assert diff == ["- sx_mm_per_px = 0.1", "+ sx_mm_per_px = 0.2401", "+ sx_sigma = 0.0017"]
    assert [ln for ln in before.splitlines() if ln.lstrip().startswith("#")] == [
        ln for ln in after.splitlines() if ln.lstrip().startswith("#")
    ]
    s = load_settings(config)
    assert s.calibration.profiles["default"].sx_mm_per_px == 0.2401
    assert s.calibration.profiles["default"].sx_sigma == 0.0017
    assert s.calibration.profiles["default"].sy_mm_per_px == 0.1  # not measured: untouched
    assert not res.created_profile and res.keys == ("sx_mm_per_px", "sx_sigma")
    assert res.backup.read_text() == before
    assert res.backup.name.startswith("sonotrack.toml.") and res.backup.suffix == ".bak"


def test_new_profile_gets_its_own_table(config) -> None:
    before = config.read_text()
    values = {"sx_mm_per_px": 0.31, "sx_sigma": 0.0022, "depth_mm": 100.0}
    res = write_profile(config, "depth_100mm", values)
    after = config.read_text()
    assert res.created_profile
    assert "[calibration.profiles.depth_100mm]" in after
    for line in changed_lines(before, after):
        body = line[2:]
        assert line.startswith("+ ") and (
            body in ("", "[calibration.profiles.depth_100mm]") or CAL_LINE.match(body)
        ), line
    prof = load_settings(config).calibration.profiles["depth_100mm"]
    assert (prof.sx_mm_per_px, prof.sx_sigma, prof.depth_mm) == (0.31, 0.0022, 100.0)
    # the next table still starts on its own line after a blank one
    assert "\n\n[roi]" in after


def test_second_pattern_completes_the_profile_and_each_write_keeps_a_backup(config) -> None:
    r1 = write_profile(config, "d75", {"sx_mm_per_px": 0.24, "sx_sigma": 0.0016})
    r2 = write_profile(config, "d75", {"sy_mm_per_px": 0.23, "sy_sigma": 0.0023})
    prof = load_settings(config).calibration.profiles["d75"]
    assert (prof.sx_mm_per_px, prof.sy_mm_per_px) == (0.24, 0.23)
    assert r1.backup != r2.backup and r1.backup.exists() and r2.backup.exists()
    assert "d75" not in r1.backup.read_text()
    assert "[calibration.profiles.d75]" in r2.backup.read_text()


def test_file_without_profiles_keeps_its_builtin_default(tmp_path) -> None:
    """A new profiles table would replace the built-in ``default`` the file runs on (and the
    active profile would vanish): it is written out along with the new one."""
    p = tmp_path / "small.toml"
    p.write_text('# cart 3\n[source]\nkind = "phantom"  # no grabber yet\n')
    write_profile(p, "d130", {"sx_mm_per_px": 0.39, "sx_sigma": 0.003})
    text = p.read_text()
    assert text.startswith('# cart 3\n[source]\nkind = "phantom"  # no grabber yet\n')
    cal = load_settings(p).calibration
    assert cal.active == "default" and cal.profiles["default"].sx_mm_per_px == 0.1
    assert cal.profiles["d130"].sx_mm_per_px == 0.39


def test_inline_profile_table_is_updated_in_place() -> None:
    text = (
        "[calibration]\n"
        "active = \"a\"\n"
        "profiles = { a = { sx_mm_per_px = 0.1, sy_mm_per_px = 0.1 } }  # one line\n"
    )
    new, created = updated_text(text, "a", {"sy_mm_per_px": 0.29})
    assert not created
    assert new.endswith("# one line\n") and "sy_mm_per_px = 0.29" in new


DOTTED = (
    "[calibration]\n"
    "active = \"default\"\n"
    "profiles.default.sx_mm_per_px = 0.1  # dotted keys\n"
    "profiles.default.sy_mm_per_px = 0.1\n"
    "\n"
    "[roi]\n"
    "mode = \"auto\"\n"
)


def test_dotted_profile_keys_are_updated_in_place(tmp_path) -> None:
    p = tmp_path / "dotted.toml"
    p.write_text(DOTTED)
    write_profile(p, "default", {"sx_mm_per_px": 0.24, "sx_sigma": 0.002})
    text = p.read_text()
    assert "profiles.default.sx_mm_per_px = 0.24  # dotted keys\n" in text
    prof = load_settings(p).calibration.profiles["default"]
    assert (prof.sx_mm_per_px, prof.sx_sigma, prof.sy_mm_per_px) == (0.24, 0.002, 0.1)


def test_layout_the_editor_would_mangle_is_refused(tmp_path) -> None:
    """tomlkit puts a new table amid dotted keys, which changes their meaning: the semantic
    check (old document + new values == new document) refuses to write."""
    p = tmp_path / "dotted.toml"
    p.write_text(DOTTED)
    before = digest(p)
    with pytest.raises(CalibrationError, match="cannot edit this configuration's layout"):
        write_profile(p, "d130", {"sx_mm_per_px": 0.39})
    assert digest(p) == before and sorted(os.listdir(tmp_path)) == ["dotted.toml"]


def test_invalid_result_writes_nothing(config) -> None:
    """Validated before the rename: a value the model refuses leaves no trace."""
    before = digest(config)
    with pytest.raises(CalibrationError) as ei:
        write_profile(config, "default", {"sx_mm_per_px": -0.24})
    msg = str(ei.value)
    assert "not written" in msg and "calibration.profiles.default.sx_mm_per_px" in msg
    assert "\n" not in msg and ".tmp" not in msg
    assert digest(config) == before
    assert sorted(os.listdir(config.parent)) == ["sonotrack.toml"]


def test_invalid_existing_file_is_not_touched(tmp_path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[snake]\nharmonic = 6\n")
    before = digest(p)
    with pytest.raises(CalibrationError, match=r"snake\.harmonic: unknown key"):
        write_profile(p, "default", {"sx_mm_per_px": 0.24})
    assert digest(p) == before and sorted(os.listdir(tmp_path)) == ["bad.toml"]


def test_mode_kept_no_temporary_left_symlink_followed(config, tmp_path) -> None:
    os.chmod(config, 0o640)
    link = tmp_path / "current.toml"
    link.symlink_to(config.name)
    res = write_profile(link, "default", {"sy_mm_per_px": 0.3})
    assert link.is_symlink() and res.path == config.resolve()
    assert load_settings(config).calibration.profiles["default"].sy_mm_per_px == 0.3
    assert (config.stat().st_mode & 0o777) == 0o640
    assert (res.backup.stat().st_mode & 0o777) == 0o640
    assert not [n for n in os.listdir(tmp_path) if n.endswith(".tmp")]


@pytest.mark.parametrize("name", ["", "a.b", "with space", "x" * 65, "d75]"])
def test_bad_profile_names(config, name) -> None:
    before = digest(config)
    with pytest.raises(CalibrationError, match="--profile"):
        write_profile(config, name, {"sx_mm_per_px": 0.24})
    assert digest(config) == before


def test_missing_file(tmp_path) -> None:
    with pytest.raises(CalibrationError, match="does not exist"):
        write_profile(tmp_path / "nope.toml", "default", {"sx_mm_per_px": 0.24})


def test_activate_makes_the_new_profile_the_active_one(config) -> None:
    before = config.read_text()
    values = {"sx_mm_per_px": 0.31, "sy_mm_per_px": 0.29}
    res = write_profile(config, "depth_100mm", values, activate=True)
    assert res.activated and res.created_profile
    s = load_settings(config)
    assert s.calibration.active == "depth_100mm"
    assert s.calibration.active_profile().sx_mm_per_px == 0.31
    diff = changed_lines(before, config.read_text())
    assert '- active = "default"' in diff and '+ active = "depth_100mm"' in diff
    assert not [d for d in diff if d.startswith("- ") and d != '- active = "default"']
    # without --activate the active profile stays
    write_profile(config, "depth_75mm", {"sx_mm_per_px": 0.24})
    assert load_settings(config).calibration.active == "depth_100mm"


def test_new_profile_gets_the_next_stable_id(config) -> None:
    """A created profile is given an id above every one in use, so the PLC can select it by
    number (cmd_profile) beside the profiles that have ids; rewriting it keeps that id."""
    res = write_profile(config, "depth_100mm", {"sx_mm_per_px": 0.31})
    cal = load_settings(config).calibration
    used = [p.id for n, p in cal.profiles.items() if n != "depth_100mm"]
    assert res.new_id == max(used) + 1 == cal.profiles["depth_100mm"].id
    assert cal.profile_numbers()["depth_100mm"] == res.new_id
    again = write_profile(config, "depth_100mm", {"sy_mm_per_px": 0.3})
    assert again.new_id is None
    assert load_settings(config).calibration.profiles["depth_100mm"].id == res.new_id
    second = write_profile(config, "depth_130mm", {"sx_mm_per_px": 0.39})
    assert second.new_id == res.new_id + 1


def test_profiles_without_ids_stay_without(tmp_path) -> None:
    """Where no profile has an id (numbered by sorted name), a new one gets none either."""
    p = tmp_path / "legacy.toml"
    p.write_text('[calibration]\nactive = "a"\n[calibration.profiles.a]\nsx_mm_per_px = 0.2\n')
    res = write_profile(p, "b", {"sx_mm_per_px": 0.3})
    cal = load_settings(p).calibration
    assert res.new_id is None and cal.profiles["b"].id is None
    assert cal.profile_numbers() == {"a": 0, "b": 1}
