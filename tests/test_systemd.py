"""The systemd unit, the udev rule and the install scripts, checked by the real tools; and the
daemon started exactly as the unit's ExecStart starts it, with a real NOTIFY_SOCKET."""

from __future__ import annotations

import contextlib
import os
import shlex
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import START_TIMEOUT_S, DaemonProcess
from http_support import REPO

from daemon.config import load_settings

UNIT = REPO / "systemd" / "sonotrackd.service"
RULES = REPO / "systemd" / "99-sonotrack.rules"
INSTALL = REPO / "tools" / "install.sh"
UNINSTALL = REPO / "tools" / "uninstall.sh"
UNIT_VENV = "/opt/sonotrack/venv"
UNIT_CONFIG = "/etc/sonotrack/sonotrack.toml"


def unit_settings(path: Path = UNIT) -> dict[str, list[str]]:
    """``Section.Key`` -> every value assigned (systemd unit syntax, comments skipped)."""
    out: dict[str, list[str]] = {}
    section = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return out


def venv_for_unit(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """The virtual environment standing in for /opt/sonotrack/venv, and extra environment.

    The venv running these tests, when ``sonotrackd`` is installed in it (``make test`` does
    ``pip install -e``). Otherwise a venv-like tree whose ``bin/sonotrackd`` is the console
    script pip would write, for this interpreter, with the repository on PYTHONPATH.
    """
    prefix = Path(sys.prefix)
    if os.access(prefix / "bin" / "sonotrackd", os.X_OK):
        return prefix, {}
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    script = venv / "bin" / "sonotrackd"
    script.write_text(
        f"#!{sys.executable}\n"
        "import re\nimport sys\nfrom daemon.cli import main\n"
        "if __name__ == '__main__':\n"
        "    sys.argv[0] = re.sub(r'(-script\\.pyw|\\.exe)?$', '', sys.argv[0])\n"
        "    sys.exit(main())\n"
    )
    script.chmod(0o755)
    return venv, {"PYTHONPATH": str(REPO)}


def _unit_copy(tmp_path: Path, venv: Path) -> Path:
    """The unit with only the venv path pointed at an existing one (verify checks ExecStart)."""
    text = UNIT.read_text()
    assert UNIT_VENV in text
    out = tmp_path / "sonotrackd.service"
    out.write_text(text.replace(UNIT_VENV, str(venv)))
    return out


needs_systemd_analyze = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed (Debian systemd)"
)


@needs_systemd_analyze
def test_unit_passes_systemd_analyze_verify(tmp_path):
    venv, _ = venv_for_unit(tmp_path)
    unit = _unit_copy(tmp_path, venv)
    res = subprocess.run(
        ["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stderr
    assert res.stderr.strip() == "", res.stderr  # no "Unknown key", no "Failed to parse"
    # the check itself catches mistakes: a typo and a bad value are reported
    bad = tmp_path / "bad.service"
    bad.write_text(
        unit.read_text()
        .replace("UMask=", "UMsk=")
        .replace("ProtectSystem=strict", "ProtectSystem=strictly")
    )
    res = subprocess.run(
        ["systemd-analyze", "verify", str(bad)], capture_output=True, text=True, timeout=60
    )
    assert "UMsk" in res.stderr and "protect system value" in res.stderr


@needs_systemd_analyze
def test_unit_exposure_stays_low(tmp_path):
    venv, _ = venv_for_unit(tmp_path)
    unit = _unit_copy(tmp_path, venv)
    res = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", "--threshold=25", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stdout[-2000:]


def test_unit_declares_what_the_cart_needs():
    s = unit_settings()
    one = {k: v[-1] for k, v in s.items()}
    assert one["Service.Type"] == "notify"
    assert one["Service.Restart"] == "on-failure"  # also restarts after a watchdog timeout
    assert float(one["Service.WatchdogSec"].rstrip("s")) > 0
    assert one["Service.User"] == "sonotrack"
    assert set(one["Service.SupplementaryGroups"].split()) == {"video", "dialout"}
    assert one["Service.ProtectSystem"] == "strict"
    assert one["Service.DevicePolicy"] == "closed"
    assert {"char-video4linux rw", "char-ttyUSB rw", "char-ttyACM rw", "char-usb_device rw"} <= set(
        s["Service.DeviceAllow"]
    )
    for key in ("StateDirectory", "LogsDirectory", "ConfigurationDirectory"):
        assert one[f"Service.{key}"] == "sonotrack"
    assert one["Service.WorkingDirectory"] == "/var/lib/sonotrack"
    assert "PrivateDevices" not in one  # it would hide the grabber
    argv = shlex.split(one["Service.ExecStart"])
    assert argv == [f"{UNIT_VENV}/bin/sonotrackd", "run", "--config", UNIT_CONFIG]
    text = UNIT.read_text()  # documented, commented-out options
    assert "#   CPUAffinity=" in text and "#   CPUSchedulingPolicy=" in text


def test_execstart_runs_the_daemon_with_ready_and_watchdog(tmp_path):
    """The unit's own ExecStart line, with only the venv and config paths substituted, run
    with NOTIFY_SOCKET / WATCHDOG_USEC / WATCHDOG_PID set as systemd sets them."""
    venv, extra_env = venv_for_unit(tmp_path)
    s = unit_settings()
    config = tmp_path / "sonotrack.toml"
    config.write_text(  # the phantom under the unit: allowed explicitly (SONOTRACK_INSTALLED)
        '[source]\nallow_simulated = true\n[source.phantom]\nsequence = "lateral"\n'
        "[http]\nport = 0\n"
        "[modbus.tcp]\nenabled = false\n"
        f'[feature_log]\ndirectory = "{tmp_path / "features"}"\n'
    )
    argv = shlex.split(s["Service.ExecStart"][-1])
    argv = [a.replace(UNIT_VENV, str(venv)).replace(UNIT_CONFIG, str(config)) for a in argv]
    env = {"PATH": "/usr/bin:/bin", "LANG": "C.UTF-8", **extra_env}
    for assignment in s.get("Service.Environment", []):
        for kv in shlex.split(assignment):
            k, _, v = kv.partition("=")
            env[k] = v
    workdir = tmp_path / "state"  # stands in for WorkingDirectory=/var/lib/sonotrack
    workdir.mkdir()
    # systemd sets WATCHDOG_PID to the main PID: the shell exports its own PID, then execs
    d = DaemonProcess(
        argv=["/bin/sh", "-c", 'export WATCHDOG_PID=$$; exec "$@"', "sh", *argv],
        cwd=workdir, env=env, inherit_env=False,
        watchdog_usec=1_000_000,  # 1 s: pings every 0.5 s
    )  # fmt: skip
    assert d.notify is not None
    notify = d.notify
    try:
        def lines_of(m: str) -> list[str]:
            return m.split("\n")

        def after_ready() -> list[str] | None:
            messages = notify.received()
            k = next((i for i, m in enumerate(messages) if "READY=1" in lines_of(m)), None)
            return None if k is None else messages[k + 1:]

        d.wait_until(
            lambda: (late := after_ready()) is not None
            and sum(lines_of(m)[0] == "WATCHDOG=1" for m in late) >= 3,
            START_TIMEOUT_S, "READY=1 and three watchdog pings",
        )  # fmt: skip
        messages = notify.received()
        assert d.proc.poll() is None, d.tail()
        late = after_ready()
        assert late is not None, messages
        pings = [m for m in late if "WATCHDOG=1" in lines_of(m)]
        assert len(pings) >= 3, messages
        # systemctl reload: ExecReload sends SIGHUP; the daemon reloads and keeps petting
        n = len(messages)
        d.send_signal(signal.SIGHUP)
        d.wait_until(lambda: any("WATCHDOG=1" in m for m in notify.received()[n:]), 20.0,
                     "a watchdog ping after SIGHUP")  # fmt: skip
        messages = notify.received()
        assert any("WATCHDOG=1" in m for m in messages[n:]), messages[n:]
        code = d.stop(signal.SIGTERM, timeout_s=15)  # systemctl stop
        with contextlib.suppress(AssertionError):  # the reader may be a datagram behind
            d.wait_notify(lambda m: "STOPPING=1" in m.split("\n"), 5.0)
        messages = notify.received()
        err = d.stderr
    finally:
        d.close()
    assert code == 0, err[-3000:]
    assert any("STOPPING=1" in m.split("\n") for m in messages)
    assert "Traceback" not in err
    assert "status page at http://127.0.0.1:" in err


def _udev_test(rules_dir: Path) -> subprocess.CompletedProcess:
    """udevadm test with our rules directory in place of /etc/udev/rules.d, in a private mount
    namespace with a scratch /dev and /run (so nothing on this machine is touched)."""
    script = (
        f"mount --bind {shlex.quote(str(rules_dir))} /etc/udev/rules.d && "
        "mount -t tmpfs tmpfs /dev && mount -t tmpfs tmpfs /run && "
        "udevadm test --action=add /sys/class/mem/null"
    )
    return subprocess.run(
        ["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=60
    )


def test_udev_rules_parse_cleanly_in_real_udev(tmp_path):
    if shutil.which("udevadm") is None or shutil.which("unshare") is None:
        pytest.skip("udevadm/unshare not installed")
    if not Path("/etc/udev/rules.d").is_dir() or not Path("/sys/class/mem/null").exists():
        pytest.skip("no /etc/udev/rules.d or /sys/class/mem/null here")
    rules = tmp_path / "rules.d"
    rules.mkdir()
    shutil.copy(RULES, rules / RULES.name)
    # a broken neighbour proves the check reports mistakes, with file and line
    (rules / "98-broken.rules").write_text('SUBSYSTEM=="tty", SYMLNK+="x"\n')
    res = _udev_test(rules)
    out = res.stdout + res.stderr
    if "Reading rules file" not in out:  # unshare or mount refused: udevadm never ran
        pytest.skip(f"no private mount namespace here: {res.stderr.strip()[:200]}")
    assert f"Reading rules file: /etc/udev/rules.d/{RULES.name}" in out, out[-2000:]
    assert "98-broken.rules:1" in out
    problems = [ln for ln in out.splitlines() if f"{RULES.name}:" in ln]
    assert problems == []


def test_udev_rules_name_the_grabber_and_the_serial_adapter():
    lines = [ln for ln in RULES.read_text().splitlines() if ln and not ln.startswith("#")]
    grabbers = [ln for ln in lines if 'SYMLINK+="sonotrack/grabber"' in ln]
    serials = [ln for ln in lines if 'SYMLINK+="sonotrack/serial"' in ln]
    assert grabbers and all(
        'SUBSYSTEM=="video4linux"' in ln and 'GROUP="video"' in ln for ln in grabbers
    )
    assert serials and all('SUBSYSTEM=="tty"' in ln and 'GROUP="dialout"' in ln for ln in serials)


# ---------------------------------------------------------------------- install / uninstall
def _run(script: Path, dest: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    full = {
        "PATH": os.environ.get("PATH", "/usr/bin:/bin"),
        "DESTDIR": str(dest),
        "PYTHON": sys.executable,
        **env,
    }
    return subprocess.run(
        ["bash", str(script), *args], env=full, capture_output=True, text=True, timeout=120
    )


def test_install_stages_unit_rule_and_config_and_uninstall_removes_them(tmp_path):
    dest = tmp_path / "root"
    res = _run(INSTALL, dest, "--no-venv")
    assert res.returncode == 0, res.stderr
    unit = dest / "etc/systemd/system/sonotrackd.service"
    assert unit.read_text() == UNIT.read_text()  # default paths: the unit as shipped
    assert (dest / "etc/udev/rules.d/99-sonotrack.rules").read_bytes() == RULES.read_bytes()
    assert (dest / "opt/sonotrack/README.md").exists()
    conf = dest / "etc/sonotrack/sonotrack.toml"
    assert oct(conf.stat().st_mode & 0o777) == "0o640"
    settings = load_settings(conf)  # valid, with the cart's paths and stable device names
    assert settings.feature_log.directory == "/var/log/sonotrack/features"
    assert settings.record.directory == "/var/lib/sonotrack/recordings"
    assert settings.source.v4l2.device == "/dev/sonotrack/grabber"
    assert settings.modbus.rtu.port == "/dev/sonotrack/serial"
    assert "a test checks it" not in conf.read_text()  # the repository's header is not copied

    # a second install keeps the technician's configuration
    conf.write_text(conf.read_text().replace('level = "INFO"', 'level = "DEBUG"'))
    res = _run(INSTALL, dest, "--no-venv")
    assert res.returncode == 0 and "keeping the existing configuration" in res.stdout
    assert load_settings(conf).logging.level == "DEBUG"

    res = _run(UNINSTALL, dest)
    assert res.returncode == 0, res.stderr
    assert not unit.exists() and not (dest / "etc/udev/rules.d/99-sonotrack.rules").exists()
    assert not (dest / "opt/sonotrack").exists()
    assert conf.exists()  # kept without --purge
    res = _run(UNINSTALL, dest, "--purge")
    assert res.returncode == 0 and not (dest / "etc/sonotrack").exists()


def test_install_with_other_paths_rewrites_the_unit(tmp_path):
    dest = tmp_path / "root"
    res = _run(INSTALL, dest, "--no-venv", PREFIX="/srv/st", CONFDIR="/srv/st-etc")
    assert res.returncode == 0, res.stderr
    s = unit_settings(dest / "etc/systemd/system/sonotrackd.service")
    assert shlex.split(s["Service.ExecStart"][0]) == [
        "/srv/st/venv/bin/sonotrackd",
        "run",
        "--config",
        "/srv/st-etc/sonotrack.toml",
    ]
    assert (dest / "srv/st-etc/sonotrack.toml").exists()


def test_install_refuses_bad_options_and_python_before_changing_anything(tmp_path):
    dest = tmp_path / "root"
    res = _run(INSTALL, dest, "--frobnicate")
    assert res.returncode == 2 and "unknown option: --frobnicate" in res.stderr
    res = _run(INSTALL, dest, PYTHON="/nonexistent/python3")
    assert res.returncode == 2 and "/nonexistent/python3" in res.stderr
    assert not dest.exists()
    res = _run(UNINSTALL, dest, PREFIX="/")
    assert res.returncode == 2 and "refusing" in res.stderr


def test_a_configuration_error_stops_the_unit_instead_of_restarting_it(tmp_path):
    one = {k: v[-1] for k, v in unit_settings().items()}
    assert one["Service.RestartPreventExitStatus"] == "78"
    bad = tmp_path / "sonotrack.toml"
    bad.write_text("[http]\nport = 99999\n")
    r = subprocess.run([sys.executable, "-m", "daemon", "run", "--config", str(bad)],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 78, r.stderr  # the status the unit does not restart on
    assert "http.port" in r.stderr.strip().splitlines()[-1] and "Traceback" not in r.stderr
