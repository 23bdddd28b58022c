"""The integrator's defaults: where the configuration comes from, and what says so.

``--config``, else ``$SONOTRACK_CONFIG``, else ``/etc/sonotrack/sonotrack.toml``, else the
built-in defaults; ``run``, ``check-config`` and ``calibrate`` say which; a configuration error
is exit status 78 (EX_CONFIG); ``sonotrackd --help`` imports no command (it answers at once)
and speaks to a user.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from daemon import cli
from daemon import config as config_mod
from daemon.config import find_config

REPO = Path(__file__).resolve().parents[1]


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("SONOTRACK_CONFIG", "JOURNAL_STREAM", "NOTIFY_SOCKET")}
    env["PYTHONPATH"] = str(REPO)
    env.update(extra)
    return env


def sonotrackd(*args: str, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "daemon", *args], capture_output=True,
                          text=True, timeout=120, cwd=REPO, env=_env(**env))


def _config(path: Path, text: str = "[http]\nport = 0\n") -> Path:
    path.write_text(text)
    return path


def test_the_lookup_order(tmp_path, monkeypatch):
    system = _config(tmp_path / "etc.toml")
    monkeypatch.setattr(config_mod, "SYSTEM_CONFIG_PATH", tmp_path / "absent.toml")
    assert find_config(None, {}) == (None, "built-in default")
    monkeypatch.setattr(config_mod, "SYSTEM_CONFIG_PATH", system)
    assert find_config(None, {}) == (system, "system configuration")
    env = {"SONOTRACK_CONFIG": str(tmp_path / "env.toml")}
    assert find_config(None, env) == (tmp_path / "env.toml", "$SONOTRACK_CONFIG")
    assert find_config("given.toml", env) == (Path("given.toml"), "--config")


def test_check_config_uses_and_names_the_system_configuration(tmp_path, monkeypatch, capsys):
    system = _config(tmp_path / "sonotrack.toml", "[http]\nport = 8181\n")
    monkeypatch.delenv("SONOTRACK_CONFIG", raising=False)
    monkeypatch.setattr(config_mod, "SYSTEM_CONFIG_PATH", system)
    assert cli.main(["check-config"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first == f"configuration: {system} (system configuration)  OK"


def test_the_environment_names_the_configuration_for_every_command(tmp_path):
    good = _config(tmp_path / "good.toml")
    r = sonotrackd("check-config", SONOTRACK_CONFIG=str(good))
    assert r.returncode == 0 and f"configuration: {good} ($SONOTRACK_CONFIG)" in r.stdout
    # run says which file it uses before it starts (here its status page's port is taken)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        src = _config(tmp_path / "src.toml", f"[http]\nport = {busy.getsockname()[1]}\n"
                      "[modbus.tcp]\nenabled = false\n[feature_log]\nenabled = false\n")
        r = sonotrackd("run", SONOTRACK_CONFIG=str(src))
    assert f"configuration: {src} ($SONOTRACK_CONFIG)" in r.stderr, r.stderr
    assert r.returncode == 2 and "http: cannot listen" in r.stderr.strip().splitlines()[-1]
    # calibrate reads and writes the same file (a dry run on the synthetic phantom)
    import cv2

    from tools.nwire_phantom import PhantomSpec, render

    png = tmp_path / "h.png"
    cv2.imwrite(str(png), render(PhantomSpec(pattern="horizontal", sx_mm_per_px=0.24)).image)
    r = sonotrackd("calibrate", str(png), "--pattern", "horizontal", "--profile", "p",
                   "--dry-run", SONOTRACK_CONFIG=str(good))
    assert f"configuration: {good} ($SONOTRACK_CONFIG)" in r.stdout, r.stderr


@pytest.mark.parametrize("command", [["check-config"], ["run"]])
def test_a_configuration_error_is_exit_78_with_one_line(tmp_path, command):
    bad = _config(tmp_path / "bad.toml", "[http]\nport = 99999\n")
    if command[0] == "check-config":
        args = [*command, str(bad)]
    else:
        args = [command[0], "--config", str(bad), *command[1:]]
    r = sonotrackd(*args)
    assert "Traceback" not in r.stderr
    assert r.returncode == 78, r.stderr
    assert "http.port = 99999" in r.stderr.strip().splitlines()[-1]
    r = sonotrackd("check-config", SONOTRACK_CONFIG=str(tmp_path / "missing.toml"))
    assert r.returncode == 78 and "missing.toml" in r.stderr


def test_help_imports_no_command_and_speaks_to_a_user():
    code = (
        "import sys, json\n"
        "from daemon import cli\n"
        "try:\n    cli.main(['--help'])\nexcept SystemExit:\n    pass\n"
        "heavy = ['numpy', 'cv2', 'pydantic', 'daemon.config', 'daemon.run', 'daemon.service']\n"
        "print(json.dumps([m for m in heavy if m in sys.modules]), file=sys.stderr)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=60, cwd=REPO, env=_env())
    assert json.loads(r.stderr.strip().splitlines()[-1]) == []
    text = r.stdout
    for word in ("ultrasound", "SONOTRACK_CONFIG", "/etc/sonotrack/sonotrack.toml", "78",
                 "run", "check-config", "calibrate"):
        assert word in text, word
    assert "module" not in text and "``" not in text  # no developer text
    r = sonotrackd("run", "--help")  # a command's own help still has its options
    assert r.returncode == 0 and "--config" in r.stdout and "SONOTRACK_CONFIG" in r.stdout
