"""Configuration: defaults agree with default.toml, errors name key, value and rule."""

from __future__ import annotations

import tomllib

import pytest

from daemon.config import REPO_DEFAULT_PATH, Settings, load_settings, settings_from_dict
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
