"""``sonotrackd run`` as a real process: systemd notify on a real socket, signals, reload.

The test binds an AF_UNIX datagram socket, hands it to the daemon as ``NOTIFY_SOCKET`` (with
``WATCHDOG_USEC``) and reads what a service manager would read.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO.parent / "shared" / "data" / "pymust_sample" / "sample01_irregular.avi"
START_TIMEOUT_S = 30.0  # imports and the first frame, on a loaded 2-core machine


class Daemon:
    """A ``python -m daemon run`` child with a notify socket the test reads."""

    def __init__(self, config: Path, watchdog_usec: int | None = None) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="snt", dir="/tmp"))  # short: AF_UNIX path limit
        self.sock_path = self.dir / "notify"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(self.sock_path))
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        env = dict(os.environ)
        env.pop("JOURNAL_STREAM", None)
        env["NOTIFY_SOCKET"] = str(self.sock_path)
        env["PYTHONPATH"] = str(REPO)
        env["OPENCV_NUM_THREADS"] = "1"
        if watchdog_usec:
            env["WATCHDOG_USEC"] = str(watchdog_usec)
        self.stderr_path = self.dir / "stderr"
        self._stderr = open(self.stderr_path, "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "daemon", "run", "--config", str(config)],
            cwd=self.dir, env=env, stdout=subprocess.DEVNULL, stderr=self._stderr,
        )

    def _read(self) -> None:
        while not self._done.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.messages.append((time.monotonic(), data.decode()))

    def received(self, since_s: float = 0.0) -> list[str]:
        with self._lock:
            return [m for t, m in self.messages if t >= since_s]

    def wait_for(self, predicate, timeout_s: float, since_s: float = 0.0) -> str:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            for m in self.received(since_s):
                if predicate(m):
                    return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.02)
        raise AssertionError(
            f"no such notify message; got {self.received(since_s)[-5:]!r}; "
            f"exit {self.proc.poll()}; stderr:\n{self.stderr()}"
        )

    def stderr(self) -> str:
        self._stderr.flush()
        return self.stderr_path.read_text()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self._done.set()
        self._reader.join(1)
        self.sock.close()
        self._stderr.close()
        shutil.rmtree(self.dir, ignore_errors=True)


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
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        recs = log_records(features)
        if any(predicate(r) for r in recs):
            return recs
        time.sleep(0.05)
    raise AssertionError(f"no such feature-log record; last: {log_records(features)[-2:]}")


@pytest.fixture
def workdir(tmp_path: Path) -> Path:
    return tmp_path


def test_notify_reload_and_sigterm_on_the_real_process(workdir: Path) -> None:
    features = workdir / "features"
    cfg = workdir / "sonotrack.toml"
    cfg.write_text(config_text(features))
    d = Daemon(cfg, watchdog_usec=300_000)  # WATCHDOG=1 every 0.15 s
    try:
        ready = d.wait_for(lambda m: "READY=1" in m, START_TIMEOUT_S)
        assert "STATUS=" in ready
        d.wait_for(lambda m: m.startswith("STATUS=") and "fps" in m and "target 0 tracking" in m,
                   10.0)
        t0 = time.monotonic()
        time.sleep(1.0)
        pings = [m for m in d.received(t0) if m == "WATCHDOG=1"]
        assert len(pings) >= 3, d.received(t0)

        # a bad file on SIGHUP: one log line, the old configuration stays
        good_text = cfg.read_text()
        cfg.write_text(good_text + "[loop]\nfps = 500\n")
        t_hup = time.monotonic()
        d.proc.send_signal(signal.SIGHUP)
        d.wait_for(lambda m: m.startswith("READY=1"), 10.0, since_s=t_hup)
        assert any(m.startswith("RELOADING=1") for m in d.received(t_hup))
        refused = [x for x in d.stderr().splitlines() if "reload refused" in x]
        assert len(refused) == 1 and "loop.fps = 500" in refused[0], d.stderr()
        wait_records(features, lambda r: r.get("event") == "reload_refused", 5.0)
        t_ok = time.monotonic()
        time.sleep(0.5)
        assert "WATCHDOG=1" in d.received(t_ok)  # still running and keeping its deadline
        recs = wait_records(features, lambda r: r.get("error_code") == 2, 5.0)
        last = [r for r in recs if "seq" in r][-1]
        assert last["profile"] == "default" and "ERROR" in last["flag_names"]

        # a good file on SIGHUP: the new calibration profile shows in the feature log
        cfg.write_text('[calibration]\nactive = "deep"\n' + good_text)
        t_hup = time.monotonic()
        d.proc.send_signal(signal.SIGHUP)
        d.wait_for(lambda m: m.startswith("READY=1"), 10.0, since_s=t_hup)
        recs = wait_records(
            features, lambda r: r.get("profile") == "deep" and r.get("flags", 0) & 8, 10.0
        )
        deep = [r for r in recs if r.get("profile") == "deep" and r.get("flags", 0) & 8][-1]
        t = deep["targets"][0]
        assert t["semi_major_mm"] == pytest.approx(0.25 * t["semi_major_px"], rel=1e-6)
        assert deep["error_code"] == 0 and "ERROR" not in deep["flag_names"]
        assert "configuration reloaded" in d.stderr()

        # SIGTERM: STOPPING=1, exit 0 within a second
        t_term = time.monotonic()
        d.proc.send_signal(signal.SIGTERM)
        rc = d.proc.wait(timeout=1.0)
        assert rc == 0
        d.wait_for(lambda m: m == "STOPPING=1", 1.0, since_s=t_term)
        err = d.stderr()
        assert "Traceback" not in err and "SIGTERM: stopping" in err
        assert log_records(features)[-1]["event"] == "stop"
    finally:
        d.close()


def test_watchdog_stops_when_frames_stop_and_status_goes_on(workdir: Path) -> None:
    if not SAMPLE.is_file():
        pytest.skip(f"shared sample data not found at {SAMPLE}")
    features = workdir / "features"
    cfg = workdir / "video.toml"
    source = f'[source]\nkind = "video"\n[source.video]\npath = "{SAMPLE}"\nloop = false\n'
    cfg.write_text(config_text(features, source=source))
    d = Daemon(cfg, watchdog_usec=200_000)
    try:
        d.wait_for(lambda m: "READY=1" in m, START_TIMEOUT_S)
        d.wait_for(lambda m: m == "WATCHDOG=1", 5.0)
        ended = d.wait_for(lambda m: m.startswith("STATUS=") and "source ended" in m, 10.0)
        t_end = next(t for t, m in d.messages if m == ended)
        time.sleep(1.2)
        late = d.received(t_end + 0.25)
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
        assert d.proc.wait(timeout=1.0) == 0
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
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sonotrackd run: error: "), out.stderr
    assert message in lines[0]
