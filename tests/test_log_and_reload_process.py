"""The feature log never loses a line silently, and a reload refuses the suspicious: the real
``sonotrackd run`` process, read through ``/api/status``, ``/metrics``, a pymodbus client of
the status block and the feature log itself.

Filesystem faults are real: a small tmpfs that fills (and is grown again by a remount), a
tmpfs mounted read-only at start (then remounted read-write), a path under a regular file.
Completeness is checked from the stop record: every processed frame is a line in the log or
counted as lost.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import mount_tmpfs, remount
from daemon_support import Proc, base_env, get_json, get_text, metric, wait_until
from pymodbus.client import ModbusTcpClient

from daemon import registers as rm
from daemon.features import ErrorCode, StatusFlags

pytestmark = pytest.mark.integration
START_S = 40.0  # imports, the Modbus child and the first frame on a loaded machine
EVENT_S = 20.0  # a fault to show, or a recovery


def config(path: Path, log_dir: Path, extra: str = "") -> Path:
    path.write_text(
        '[source]\nkind = "phantom"\n[source.phantom]\nsequence = "lateral"\n'
        "[http]\nport = 0\n[modbus.tcp]\nport = 0\n"
        f'[feature_log]\ndirectory = "{log_dir}"\nflush = "every_frame"\n{extra}'
    )
    return path


def status(port: int) -> dict:
    return get_json(port, "/api/status")


def modbus_status(port: int) -> dict:
    c = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=1)
    assert c.connect()
    try:
        r = c.read_input_registers(rm.STATUS_BASE, count=64)
        assert not r.isError(), r
        return rm.decode_block(r.registers, rm.STATUS_BASE)
    finally:
        c.close()


def records(log_dir: Path) -> list[dict]:
    out = []
    for p in sorted(log_dir.glob("features.jsonl*"), reverse=True):
        out += [json.loads(x) for x in p.read_text().splitlines()]
    return out


def complete(recs: list[dict]) -> dict:
    """The stop record, after checking that logged + lost frame lines == processed frames."""
    stops = [r for r in recs if r.get("event") == "stop"]
    assert len(stops) == 1, [r.get("event") for r in recs if "event" in r]
    stop = stops[0]
    frames = [r for r in recs if "seq" in r and "event" not in r and not r.get("heartbeat_only")]
    assert len(frames) + stop["log_frame_lines_lost"] == stop["frames"], stop
    return stop


@pytest.fixture
def mnt(tmp_path: Path):
    where = tmp_path / "mnt"
    yield where
    subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=30)


# --------------------------------------------------------------------------- feature log
def test_read_only_log_directory_at_start_runs_flagged_then_resumes(tmp_path, mnt) -> None:
    mount_tmpfs(mnt, "size=4m")
    log_dir = mnt / "features"
    log_dir.mkdir()
    remount(mnt, "ro")
    d = Proc(config(tmp_path / "c.toml", log_dir))
    try:
        http, mb = d.http_port(), d.modbus_port()
        line = d.wait_for("feature log: cannot write")
        assert " ERROR " in line and "Read-only file system" in line
        st = wait_until(lambda: (s := status(http)).get("have_data")
                        and s["feature_log"]["lost_lines"] > 25 and s, START_S, "lost lines")
        assert st["feature_log"]["failed"] and "LOG_FAILED" in st["flag_names"]
        # tracking goes on: a failing log never clears VALID
        wait_until(lambda: (s := status(http))["valid"] and "LOG_FAILED" in s["flag_names"],
                   START_S, "valid features while the log fails")
        blk = modbus_status(mb)
        assert blk["status_flags"] & StatusFlags.LOG_FAILED
        assert blk["status_flags"] & StatusFlags.ERROR
        assert blk["error_code"] == ErrorCode.LOG_FAILED
        m = get_text(http, "/metrics")
        assert metric(m, "sonotrack_feature_log_lost_lines_total") >= 25
        assert metric(m, "sonotrack_status_flag", 'flag="LOG_FAILED"') == 1.0
        remount(mnt, "rw")
        back = d.wait_for("feature log: writing to", EVENT_S)
        assert " INFO " in back and "lines lost meanwhile" in back
        # the flag goes down a few seconds after the last loss
        wait_until(lambda: "LOG_FAILED" not in status(http)["flag_names"], EVENT_S,
                   "LOG_FAILED to clear")
        assert not modbus_status(mb)["status_flags"] & StatusFlags.LOG_FAILED
    finally:
        code = d.stop()
    assert code == 0, d.stderr
    assert d.count("feature log: cannot write") == 1 and d.count("feature log: writing") == 1
    assert "Traceback" not in d.stderr
    stop = complete(records(log_dir))
    assert stop["log_frame_lines_lost"] >= 25


def test_full_disk_counts_every_lost_line_and_says_when_it_resumes(tmp_path, mnt) -> None:
    mount_tmpfs(mnt, "size=32k")  # a few seconds of lines at 25 fps
    log_dir = mnt / "features"
    d = Proc(config(tmp_path / "c.toml", log_dir))
    try:
        http = d.http_port()
        line = d.wait_for("feature log: cannot write", START_S)
        assert " ERROR " in line and "No space left on device" in line
        wait_until(lambda: status(http)["feature_log"]["lost_lines"] > 25, EVENT_S, "losses")
        assert "LOG_FAILED" in status(http)["flag_names"]
        remount(mnt, "size=8m")  # room again
        back = d.wait_for("feature log: writing to", EVENT_S)
        assert "lines lost meanwhile" in back
        # lines flow again: the file grows
        size = sum(p.stat().st_size for p in log_dir.iterdir())
        wait_until(lambda: sum(p.stat().st_size for p in log_dir.iterdir()) > size + 4096,
                   EVENT_S, "the log to grow")
    finally:
        code = d.stop()
    assert code == 0, d.stderr
    assert "Traceback" not in d.stderr
    stop = complete(records(log_dir))
    assert stop["log_frame_lines_lost"] > 25
    lost_lines = [int(ln.split("; ")[1].split()[0]) for ln in d.stderr.splitlines()
                  if "feature log: writing to" in ln]
    assert sum(lost_lines) == stop["log_lines_lost"]  # the INFO lines account for them all


def test_reload_to_an_unwritable_directory_keeps_the_old_log(tmp_path) -> None:
    old_dir, new_dir = tmp_path / "old", tmp_path / "new"
    blocker = tmp_path / "a-file"
    blocker.write_text("")  # a directory under a regular file cannot exist, even for root
    cfg = config(tmp_path / "c.toml", old_dir)
    d = Proc(cfg)
    try:
        http = d.http_port()
        wait_until(lambda: status(http).get("have_data"), START_S, "a status")
        config(cfg, blocker / "features")
        d.proc.send_signal(signal.SIGHUP)
        line = d.wait_for("configuration reloaded from", EVENT_S)
        assert " ERROR " in line and "feature_log output (it keeps the old settings)" in line
        n = len(records(old_dir))
        wait_until(lambda: len(records(old_dir)) > n + 10, EVENT_S, "the old log to go on")
        st = status(http)
        assert "ERROR" in st["flag_names"] and st["error_code"] == ErrorCode.CONFIG_RELOAD_FAILED
        assert "LOG_FAILED" not in st["flag_names"] and st["feature_log"]["lost_lines"] == 0
        # a good reload moves the log: the new one opened first, the old one closed whole
        config(cfg, new_dir)
        d.proc.send_signal(signal.SIGHUP)
        d.wait_for("configuration reloaded from", EVENT_S, n=2)
        wait_until(lambda: len(records(new_dir)) > 10, EVENT_S, "the new log")
    finally:
        code = d.stop()
    assert code == 0, d.stderr
    recs = records(old_dir) + records(new_dir)
    stop = complete(recs)
    assert stop["log_lines_lost"] == 0
    seqs = [r["seq"] for r in recs if "seq" in r and "event" not in r
            and not r.get("heartbeat_only")]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # none twice, in order


# --------------------------------------------------------------------------- reload refuses
def sonotrackd(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "daemon", *args], capture_output=True,
                          text=True, timeout=120, env=base_env())


@pytest.mark.parametrize("content", [b"", b"# the technician's notes only\n\n"])
def test_empty_file_at_start_is_exit_2_in_one_line_for_run_and_check_config(
        tmp_path, content: bytes) -> None:
    p = tmp_path / "empty.toml"
    p.write_bytes(content)
    for args in (["run", "--config", str(p)], ["check-config", str(p)]):
        r = sonotrackd(*args)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 78 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
        assert f"{p}: empty configuration" in lines[0] and "all-defaults" in lines[0]


def test_reload_refuses_empty_comment_only_and_non_utf8_files(tmp_path) -> None:
    cfg = config(tmp_path / "c.toml", tmp_path / "features")
    d = Proc(cfg)
    try:
        http, mb = d.http_port(), d.modbus_port()
        wait_until(lambda: status(http).get("have_data"), START_S, "a status")
        cases = [(b"", "empty configuration"), (b"# nothing\n  \n", "empty configuration"),
                 ('[http]\nport = 0 # f\xfcr\n'.encode("latin-1"), "not UTF-8 text (byte 0xfc")]
        for i, (content, needle) in enumerate(cases, start=1):
            cfg.write_bytes(content)
            d.proc.send_signal(signal.SIGHUP)
            line = d.wait_for("configuration reload refused", EVENT_S, n=i)
            assert " ERROR " in line and needle in line, line
            assert d.count("configuration reload refused") == i  # one line each
            # the same ports: neither the page nor Modbus moved; the error bit is up
            st = wait_until(lambda: (s := status(http))["error_code"] ==
                            ErrorCode.CONFIG_RELOAD_FAILED and s, EVENT_S, "the error code")
            assert "ERROR" in st["flag_names"]
            blk = wait_until(lambda: (b := modbus_status(mb))["error_code"] ==
                             ErrorCode.CONFIG_RELOAD_FAILED and b, EVENT_S, "Modbus error")
            assert blk["status_flags"] & StatusFlags.ERROR
        assert "configuration reloaded from" not in d.stderr
    finally:
        code = d.stop()
    assert code == 0 and "Traceback" not in d.stderr, d.stderr
