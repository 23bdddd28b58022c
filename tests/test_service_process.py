"""``sonotrackd run`` as a real process: systemd notify on a real socket, signals, reload.

The test binds an AF_UNIX datagram socket, hands it to the daemon as ``NOTIFY_SOCKET`` (with
``WATCHDOG_USEC``) and reads what a service manager would read.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import START_TIMEOUT_S, DaemonProcess, wait_until
from sample_data import PYMUST

REPO = Path(__file__).resolve().parents[1]
SAMPLE = PYMUST / "sample01_irregular.avi"


PHANTOM = '[source.phantom]\nsequence = "lateral"\n'


def config_text(features: Path, extra: str = "", source: str = PHANTOM) -> str:
    return (
        f"{extra}{source}"
        f"[feature_log]\ndirectory = \"{features}\"\nflush = \"every_frame\"\n"
        "[modbus.tcp]\nenabled = false\n"
        "[http]\nenabled = false\n"
        "[calibration.profiles.default]\n"
        "[calibration.profiles.deep]\nsx_mm_per_px = 0.25\nsy_mm_per_px = 0.25\n"
    )


def log_records(features: Path) -> list[dict]:
    path = features / "features.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def wait_records(features: Path, predicate, timeout_s: float) -> list[dict]:
    def found() -> list[dict] | None:
        recs = log_records(features)
        return recs if any(predicate(r) for r in recs) else None

    return wait_until(found, timeout_s, 0.05, "a feature-log record",
                      detail=lambda: f"last records: {log_records(features)[-2:]}")


@pytest.fixture
def workdir(tmp_path: Path) -> Path:
    return tmp_path


def test_notify_reload_and_sigterm_on_the_real_process(workdir: Path, daemon_process) -> None:
    features = workdir / "features"
    cfg = workdir / "sonotrack.toml"
    cfg.write_text(config_text(features))
    d: DaemonProcess = daemon_process(cfg, watchdog_usec=300_000)  # WATCHDOG=1 every 0.15 s
    try:
        ready = d.wait_notify(lambda m: "READY=1" in m, START_TIMEOUT_S)
        assert "STATUS=" in ready
        d.wait_notify(lambda m: m.startswith("STATUS=") and "fps" in m and "target 0 tracking" in m,
                      20.0)
        t0 = time.monotonic()

        def pings_since_t0() -> list[str]:
            return [m for m in d.notify.received(t0) if m == "WATCHDOG=1"]

        d.wait_until(lambda: len(pings_since_t0()) >= 3, 20.0, "three watchdog pings")
        pings = pings_since_t0()
        assert len(pings) >= 3, d.notify.received(t0)

        # a bad file on SIGHUP: one log line, the old configuration stays
        good_text = cfg.read_text()
        cfg.write_text(good_text + "[loop]\nfps = 500\n")
        t_hup = time.monotonic()
        d.proc.send_signal(signal.SIGHUP)
        d.wait_notify(lambda m: m.startswith("READY=1"), 20.0, since_s=t_hup)
        assert any(m.startswith("RELOADING=1") for m in d.notify.received(t_hup))
        # the notify socket and the stderr pipe are two channels: the line may come later
        d.wait_for_line("reload refused", 20.0, since_s=t_hup)
        refused = [x for x in d.stderr.splitlines() if "reload refused" in x]
        assert len(refused) == 1 and "loop.fps = 500" in refused[0], d.stderr
        wait_records(features, lambda r: r.get("event") == "reload_refused", 20.0)
        t_ok = time.monotonic()
        d.wait_until(lambda: "WATCHDOG=1" in d.notify.received(t_ok), 20.0, "a watchdog ping")
        assert "WATCHDOG=1" in d.notify.received(t_ok)  # still running and keeping its deadline
        recs = wait_records(features, lambda r: r.get("error_code") == 2, 20.0)
        last = [r for r in recs if "seq" in r][-1]
        assert last["profile"] == "default" and "ERROR" in last["flag_names"]

        # a good file on SIGHUP: the new calibration profile shows in the feature log
        cfg.write_text('[calibration]\nactive = "deep"\n' + good_text)
        t_hup = time.monotonic()
        d.proc.send_signal(signal.SIGHUP)
        d.wait_notify(lambda m: m.startswith("READY=1"), 20.0, since_s=t_hup)
        # a processed frame (a heartbeat record may repeat the frame before the reload)
        def deep_frame(r: dict) -> bool:
            valid = bool(r.get("flags", 0) & 8)
            return r.get("profile") == "deep" and valid and r.get("proc_ms", 0) > 0

        recs = wait_records(features, deep_frame, 20.0)
        deep = [r for r in recs if deep_frame(r)][-1]
        t = deep["targets"][0]
        assert t["semi_major_mm"] == pytest.approx(0.25 * t["semi_major_px"], rel=1e-6)
        assert deep["error_code"] == 0 and "ERROR" not in deep["flag_names"]
        assert d.wait_for_line("configuration reloaded", 20.0, since_s=t_hup)

        # SIGTERM: STOPPING=1, exit 0 (promptly: well inside systemd's stop timeout)
        t_term = time.monotonic()
        d.proc.send_signal(signal.SIGTERM)
        rc = d.wait(timeout_s=10.0)
        assert rc == 0
        d.wait_notify(lambda m: m == "STOPPING=1", 5.0, since_s=t_term)
        err = d.stderr
        assert "Traceback" not in err and "SIGTERM: stopping" in err
        assert log_records(features)[-1]["event"] == "stop"
    finally:
        d.close()


def test_watchdog_stops_when_frames_stop_and_status_goes_on(
    workdir: Path, daemon_process
) -> None:
    if not SAMPLE.is_file():
        pytest.skip(f"shared sample data not found at {SAMPLE}")
    features = workdir / "features"
    cfg = workdir / "video.toml"
    source = f'[source]\nkind = "video"\n[source.video]\npath = "{SAMPLE}"\nloop = false\n'
    cfg.write_text(config_text(features, source=source))
    d: DaemonProcess = daemon_process(cfg, watchdog_usec=200_000)
    try:
        d.wait_notify(lambda m: "READY=1" in m, START_TIMEOUT_S)
        d.wait_notify(lambda m: m == "WATCHDOG=1", 20.0)
        ended = d.wait_notify(lambda m: m.startswith("STATUS=") and "source ended" in m, 20.0)
        t_end = next(t for t, m in d.notify.timed() if m == ended)
        # watch for 1.2 s at least, and until a status update has come in that window
        d.wait_until(lambda: time.monotonic() >= t_end + 1.2 and any(
            m.startswith("STATUS=") for m in d.notify.received(t_end + 0.25)), 20.0,
            "a status update after the source ended")  # fmt: skip
        late = d.notify.received(t_end + 0.25)
        assert "WATCHDOG=1" not in late, late  # no frames: systemd would restart us
        assert sum(m.startswith("STATUS=") for m in late) >= 1  # but we are alive
        recs = log_records(features)
        frames = [r for r in recs if "seq" in r and r["proc_ms"] > 0]
        stale = [r for r in recs if "seq" in r and "DATA_STALE" in r["flag_names"]
                 and r["heartbeat"] > frames[-1]["heartbeat"]]
        assert len(frames) >= 25 and stale
        assert not stale[-1]["flags"] & 8
        assert all(not t["valid"] for t in stale[-1]["targets"])
        d.proc.send_signal(signal.SIGINT)
        assert d.wait(timeout_s=10.0) == 0
    finally:
        d.close()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[source]\nkind = "video"\n[source.video]\npath = "/nonexistent/clip.avi"\n',
         "source.video.path = '/nonexistent/clip.avi': no such file or folder"),
        ("[loop]\nfps = 25\nbudget_ms = 45\n", "loop.budget_ms = 45: must be below"),
        ("[loop\n", "not valid TOML"),
    ],
)
def test_bad_configuration_at_start_is_one_line_and_status_2(
    workdir: Path, text: str, message: str
) -> None:
    cfg = workdir / "bad.toml"
    cfg.write_text(text + "[feature_log]\nenabled = false\n[modbus.tcp]\nenabled = false\n"
                   "[http]\nenabled = false\n")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run(
        [sys.executable, "-m", "daemon", "run", "--config", str(cfg)], cwd=workdir, env=env,
        capture_output=True, text=True, timeout=60,
    )
    assert out.returncode == 78  # EX_CONFIG (the unit's RestartPreventExitStatus)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sonotrackd run: error: "), out.stderr
    assert message in lines[0]
