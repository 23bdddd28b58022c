"""Simulated data says so: the SIMULATED bit on the phantom in every output, the installed
configuration on the grabber, and the phantom refused under the unit unless allowed.

The daemon is started exactly as the unit's ExecStart starts it (the unit's Environment=,
SONOTRACK_INSTALLED=1 among it), then read as a PLC and a browser would: a pymodbus client,
``/api/status``, ``/metrics``, the serial stream through a socat pty pair, the feature log.
"""

from __future__ import annotations

import json
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import serial
from daemon_support import Proc, base_env, get_json, get_text, metric, wait_until
from pymodbus.client import ModbusTcpClient
from test_modbus_peers import need_socat, start_socat, stop_socat
from test_systemd import INSTALL, UNIT_CONFIG, UNIT_VENV, _run, unit_settings, venv_for_unit

from daemon import registers as rm
from daemon.config import load_settings
from daemon.drivers.serial import read_binary
from daemon.features import StatusFlags
from daemon.registry import source_drivers

pytestmark = pytest.mark.integration
START_S = 40.0  # imports, the Modbus child and the first frame on a loaded machine


def unit_env(extra: dict[str, str]) -> dict[str, str]:
    env = base_env(**extra)
    for assignment in unit_settings().get("Service.Environment", []):
        for kv in shlex.split(assignment):
            k, _, v = kv.partition("=")
            env[k] = v
    return env


def unit_proc(tmp_path: Path, config: Path) -> Proc:
    """The unit's ExecStart with only the venv and the config paths substituted."""
    venv, extra = venv_for_unit(tmp_path)
    argv = shlex.split(unit_settings()["Service.ExecStart"][-1])
    argv = [a.replace(UNIT_VENV, str(venv)).replace(UNIT_CONFIG, str(config)) for a in argv]
    return Proc(config, env=unit_env(extra), argv=argv, cwd=tmp_path)


def test_the_unit_says_it_is_the_installed_service() -> None:
    env = unit_env({})
    assert env["SONOTRACK_INSTALLED"] == "1"


def test_only_the_phantom_declares_itself_simulated() -> None:
    assert {k for k, d in source_drivers().items() if d.simulated} == {"phantom"}


def test_install_writes_a_grabber_configuration_the_service_accepts(tmp_path: Path) -> None:
    dest = tmp_path / "root"
    res = _run(INSTALL, dest, "--no-venv")
    assert res.returncode == 0, res.stderr
    conf = dest / "etc/sonotrack/sonotrack.toml"
    s = load_settings(conf)
    assert s.source.kind == "v4l2" and s.source.v4l2.device == "/dev/sonotrack/grabber"
    assert s.source.allow_simulated is False
    # check-config as the service checks it: the grabber is fine (absent: only noted) ...
    env = base_env(SONOTRACK_INSTALLED="1")
    r = subprocess.run([sys.executable, "-m", "daemon", "check-config", str(conf)], env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    # ... the phantom is not, and says how to allow it, in one line
    conf.write_text(conf.read_text().replace('kind = "v4l2"', 'kind = "phantom"'))
    r = subprocess.run([sys.executable, "-m", "daemon", "check-config", str(conf)], env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 78 and len(r.stderr.strip().splitlines()) == 1, r.stderr  # EX_CONFIG
    assert "source.kind = 'phantom' is a simulator" in r.stderr
    assert "allow_simulated = true" in r.stderr and "Traceback" not in r.stderr


def _config(tmp_path: Path, allow: bool | None, serial_port: Path | None = None) -> Path:
    cfg = tmp_path / "sonotrack.toml"
    allow_line = "" if allow is None else f"allow_simulated = {'true' if allow else 'false'}\n"
    ser = (f'[serial]\nenabled = true\nport = "{serial_port}"\nformat = "binary"\n'
           if serial_port else "")
    cfg.write_text(
        f'[source]\nkind = "phantom"\n{allow_line}[source.phantom]\nsequence = "lateral"\n'
        "[http]\nport = 0\n[modbus.tcp]\nport = 0\n"
        f'[feature_log]\ndirectory = "{tmp_path / "features"}"\nflush = "every_frame"\n{ser}'
    )
    return cfg


@pytest.mark.parametrize("allow", [None, False])
def test_phantom_under_the_unit_is_refused_in_one_line(tmp_path: Path, allow) -> None:
    d = unit_proc(tmp_path, _config(tmp_path, allow))
    code = d.proc.wait(60)
    d._reader.join(5)
    lines = d.stderr.strip().splitlines()
    assert code == 78, d.stderr  # EX_CONFIG: the unit does not restart
    assert len(lines) == 1 and "Traceback" not in d.stderr, d.stderr
    assert lines[0].startswith("sonotrackd run: error: ")
    assert "is a simulator, not a scanner" in lines[0] and "allow_simulated = true" in lines[0]


def test_the_same_phantom_outside_the_unit_runs_and_says_simulated(tmp_path: Path) -> None:
    """Without SONOTRACK_INSTALLED (a developer's `make run`) the phantom needs no allowance,
    and says SIMULATED all the same."""
    d = Proc(_config(tmp_path, None))
    try:
        port = d.http_port()
        st = wait_until(lambda: (s := get_json(port, "/api/status")).get("have_data") and s,
                        START_S, "a status")
        assert st["simulated"] is True and "SIMULATED" in st["flag_names"]
    finally:
        assert d.stop() == 0, d.stderr


@need_socat
def test_allowed_phantom_under_the_unit_says_simulated_everywhere(tmp_path: Path) -> None:
    a, b = tmp_path / "ttyA", tmp_path / "ttyB"
    socat = start_socat(a, b)
    reader = serial.Serial(str(b), 115200, timeout=0.05)
    d = unit_proc(tmp_path, _config(tmp_path, True, serial_port=a))
    try:
        http, mb = d.http_port(), d.modbus_port()
        # the PLC: status_flags bit 10, read by a real client
        client = ModbusTcpClient("127.0.0.1", port=mb, timeout=2, retries=1)
        assert client.connect()

        def block() -> dict | None:
            r = client.read_input_registers(rm.STATUS_BASE, count=64)
            if r.isError():
                return None
            blk = rm.decode_block(r.registers, rm.STATUS_BASE)
            return blk if blk["status_flags"] & StatusFlags.RUNNING else None

        blk = wait_until(block, START_S, "a Modbus status block")
        assert blk["status_flags"] & StatusFlags.SIMULATED
        client.close()
        # the page and the API
        st = wait_until(lambda: (s := get_json(http, "/api/status")).get("have_data") and s,
                        START_S, "a status")
        assert st["simulated"] is True and "SIMULATED" in st["flag_names"]
        assert 'id="simulated"' in get_text(http, "/")
        # the metrics
        m = get_text(http, "/metrics")
        assert metric(m, "sonotrack_status_flag", 'flag="SIMULATED"') == 1.0
        assert metric(m, "sonotrack_status_flag", 'flag="LOG_FAILED"') == 0.0
        assert metric(m, "sonotrack_feature_log_lost_lines_total") == 0.0
        # the serial stream: the status word of every telegram
        buf = bytearray()

        def telegrams() -> list:
            buf.extend(reader.read(4096))
            good, _ = read_binary(buf)
            return good

        got = wait_until(telegrams, START_S, "serial telegrams")
        assert all(t.flags & StatusFlags.SIMULATED for t in got)
    finally:
        code = d.stop()
        reader.close()
        stop_socat(socat)
    assert code == 0, d.stderr
    assert "Traceback" not in d.stderr
    # the feature log: every vector line says so
    recs = [json.loads(x) for x in (tmp_path / "features" / "features.jsonl").read_text()
            .splitlines()]
    vectors = [r for r in recs if "flag_names" in r]
    assert vectors and all("SIMULATED" in r["flag_names"] for r in vectors)


def test_a_reload_under_the_unit_that_drops_the_allowance_is_refused(tmp_path: Path) -> None:
    cfg = _config(tmp_path, True)
    d = unit_proc(tmp_path, cfg)
    try:
        http = d.http_port()
        wait_until(lambda: get_json(http, "/api/status").get("have_data"), START_S, "a status")
        _config(tmp_path, False)
        d.proc.send_signal(signal.SIGHUP)
        line = d.wait_for("configuration reload refused", START_S)
        assert "is a simulator, not a scanner" in line
        st = wait_until(lambda: (s := get_json(http, "/api/status"))["error_code"] == 2 and s,
                        START_S, "the reload's error code")
        assert "SIMULATED" in st["flag_names"] and "ERROR" in st["flag_names"]
    finally:
        code = d.stop()
    assert code == 0 and "Traceback" not in d.stderr, d.stderr
