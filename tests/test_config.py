"""Configuration: defaults agree with default.toml, errors name key, value and rule."""

from __future__ import annotations

import os
import tomllib

import pytest

from daemon.config import (
    REPO_DEFAULT_PATH,
    Settings,
    changed_while_read,
    load_settings,
    settings_from_dict,
)
from daemon.errors import ConfigError


def test_default_toml_agrees_with_models() -> None:
    data = tomllib.loads(REPO_DEFAULT_PATH.read_text())
    from_file = settings_from_dict(data, str(REPO_DEFAULT_PATH))
    assert from_file == Settings()


def test_default_toml_lists_every_key() -> None:
    """Every default lives in the models; the file shows them all, so none hides."""
    data = tomllib.loads(REPO_DEFAULT_PATH.read_text())
    want = Settings().model_dump(mode="json")

    def keys(d: dict, prefix: str = "") -> set[str]:
        out: set[str] = set()
        for k, v in d.items():
            path = f"{prefix}{k}"
            if isinstance(v, dict) and v:
                out |= keys(v, path + ".")
            else:
                out.add(path)
        return out

    missing = {k for k in keys(want) if want_value(want, k) is not None} - keys(data)
    assert not missing, f"default.toml lacks {sorted(missing)}"


def want_value(d: dict, dotted: str):
    for part in dotted.split("."):
        d = d[part]
    return d


def test_unknown_key_is_an_error_naming_the_path() -> None:
    with pytest.raises(ConfigError, match=r"snake\.harmonic: unknown key"):
        settings_from_dict({"snake": {"harmonic": 6}}, "x.toml")


def test_bad_value_names_path_value_and_rule() -> None:
    with pytest.raises(ConfigError) as ei:
        settings_from_dict({"snake": {"points": 4}}, "x.toml")
    msg = str(ei.value)
    assert "x.toml" in msg and "snake.points" in msg and "4" in msg and "greater than" in msg


def test_missing_file_and_bad_toml(tmp_path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_settings(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[snake\nharmonics = 6\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_settings(bad)


def test_active_profile_must_exist() -> None:
    with pytest.raises(ConfigError, match="calibration.active = 'deep'"):
        settings_from_dict({"calibration": {"active": "deep"}})


def test_unstable_designs_are_rejected_with_their_bound() -> None:
    with pytest.raises(ConfigError, match=r"snake\.rho .*3\.48"):
        settings_from_dict({"snake": {"rho": 3.0}})
    with pytest.raises(ConfigError, match=r"snake\.p .*oscillates"):
        settings_from_dict({"snake": {"p": -0.5}})
    with pytest.raises(ConfigError, match=r"snake\.p .*stability"):
        settings_from_dict({"snake": {"p": -1.5}})
    d = Settings().design()
    h = d.harmonics
    lam_max = (d.k1 * h**2 + d.k2 * h**4 + abs(d.k3) * h) / d.gamma
    with pytest.raises(ConfigError, match=r"snake\.dt .*non-oscillation"):
        settings_from_dict({"snake": {"dt": 1.5 / lam_max}})
    with pytest.raises(ConfigError, match=r"snake\.dt .*stability bound"):
        settings_from_dict({"snake": {"dt": 2.5 / lam_max}})


def test_design_with_non_finite_gains_is_rejected() -> None:
    with pytest.raises(ConfigError, match=r"derived gamma = inf"):
        settings_from_dict({"snake": {"force_norm": 1e308}})


# --------------------------------------------------------------------------- suspicious files
@pytest.mark.parametrize("text", ["", "\n\n  \n", "# only a comment\n# and another\n"])
def test_an_empty_or_comment_only_file_is_refused(tmp_path, text: str) -> None:
    p = tmp_path / "empty.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=r"empty\.toml: empty configuration .*not taken as "
                                          r"all-defaults") as info:
        load_settings(p)
    assert "\n" not in str(info.value)


def test_a_file_with_one_setting_is_not_empty(tmp_path) -> None:
    p = tmp_path / "one.toml"
    p.write_text("# the rest as default\n[loop]\nfps = 20.0\n")
    assert load_settings(p).loop.fps == 20.0


def test_a_file_that_is_not_utf8_is_refused_naming_the_byte(tmp_path) -> None:
    p = tmp_path / "latin1.toml"
    p.write_bytes('[calibration]\nactive = "tiefe"  # Tiefenprofil für 8 cm\n'.encode("latin-1"))
    with pytest.raises(ConfigError, match=r"latin1\.toml: not UTF-8 text \(byte 0xfc at offset "
                                          r"\d+\)"):
        load_settings(p)


def test_a_path_that_is_not_a_regular_file_is_refused_without_blocking(tmp_path) -> None:
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)  # opening it to read would wait for a writer: never, in a reload
    with pytest.raises(ConfigError, match=r"fifo\.toml: not a regular file"):
        load_settings(fifo)
    with pytest.raises(ConfigError, match=r"cannot read configuration: Is a directory|"
                                          r"not a regular file"):
        load_settings(tmp_path)


def test_a_read_that_races_a_change_is_named(tmp_path) -> None:
    """The judgement on real stat results: the path gone, another file, a size moved."""
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text("[loop]\nfps = 20.0\n")
    b.write_text("[loop]\nfps = 20.0\n")
    sa, sb = os.stat(a), os.stat(b)
    n = sa.st_size
    assert changed_while_read(sa, sa, sa, n) == ""
    assert changed_while_read(sa, sa, None, n) == "vanished"
    assert changed_while_read(sa, sa, sb, n) == "replaced"
    assert changed_while_read(sa, sa, sa, n - 3) == "changed"
    a.write_text("[loop]\nfps = 20.0\nbudget_ms = 10.0\n")
    assert changed_while_read(sa, os.stat(a), os.stat(a), n) == "changed"
