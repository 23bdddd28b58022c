"""What a user sees when things go wrong: the real ``sonotrackd`` process, bad input, signals.

Every bad input must be one line naming what and where, exit status 2 and no traceback; a
signal to the whole process group (Ctrl-C in a terminal, systemd stopping the cgroup) must not
print one either. Each case here was once a traceback, a silent acceptance or a flood of lines.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import START_TIMEOUT_S, DaemonProcess

from daemon.config import settings_from_dict
from daemon.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("JOURNAL_STREAM", None)
    env.pop("NOTIFY_SOCKET", None)
    env.pop("OPENCV_FFMPEG_LOGLEVEL", None)
    env["PYTHONPATH"] = str(REPO)
    env["OPENCV_NUM_THREADS"] = "1"
    return env


def sonotrackd(*args: str, stdout: object = subprocess.PIPE) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "daemon", *args], stdout=stdout, stderr=subprocess.PIPE,
        text=True, timeout=120, cwd=REPO, env=_env(),
    )


def one_line_error(r: subprocess.CompletedProcess[str], *needles: str, code: int = 2) -> str:
    """The run failed with status ``code`` (2: bad input, 78: a configuration error of run or
    check-config) and one stderr line holding every needle."""
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == code, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert lines, "nothing on stderr"
    for needle in needles:
        assert needle in lines[-1], (needle, lines[-1])
    return lines[-1]


def write_config(path: Path, text: str = "", *, feature_dir: Path | None = None) -> Path:
    """A daemon configuration on free ports (0) with the feature log under ``feature_dir``."""
    base = (
        f'[feature_log]\ndirectory = "{feature_dir or path.parent / "features"}"\n'
        "[modbus.tcp]\nport = 0\n[http]\nport = 0\n"
    )
    path.write_text(base + text)
    return path


class RunningDaemon:
    """``sonotrackd run`` in its own process group (the shared ``DaemonProcess``)."""

    def __init__(self, config: Path) -> None:
        self.process = DaemonProcess(config, cwd=config.parent, env=_env(), inherit_env=False,
                                     new_session=True)
        self.proc = self.process.proc

    @property
    def lines(self) -> list[str]:
        return self.process.lines

    @property
    def stderr(self) -> str:
        return self.process.stderr

    def wait_for(self, needle: str, timeout_s: float = START_TIMEOUT_S) -> None:
        self.process.wait_for_line(needle, timeout_s)

    def signal_group(self, sig: int) -> None:
        self.process.signal_group(sig)

    def finish(self, timeout_s: float = 15.0) -> int:
        try:
            return self.process.wait(timeout_s)
        finally:
            self.process.close()


#: the loop's report of a frame it could not use (at most one such line per 10 s)
BAD_FRAME_LINE = re.compile(r"frame (\d+) not valid: ")


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # gone meanwhile
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _last_seq(features: Path) -> int:
    """The newest frame number in the feature log under ``features`` (-1: none yet)."""
    path = features / "features.jsonl"
    if not path.exists():
        return -1
    seqs = []
    for line in path.read_text().splitlines():
        try:
            seqs.append(json.loads(line).get("seq", -1))
        except json.JSONDecodeError:
            continue  # a line being written
    return max(seqs, default=-1)


# --------------------------------------------------------------------------- configuration
def test_wrong_toml_types_and_nan_are_refused_naming_each_key(tmp_path: Path) -> None:
    """true is not 1 harmonic, "5020" is not a port, nan is not a time step (it was a
    traceback from the eigenvalues; on SIGHUP it ended the daemon)."""
    cfg = tmp_path / "types.toml"
    cfg.write_text('[snake]\nharmonics = true\ndt = nan\n[modbus.tcp]\nport = "5020"\n')
    line = one_line_error(
        sonotrackd("check-config", str(cfg)),
        "types.toml: snake.harmonics = true", "snake.dt = nan: Input should be a finite number",
        "modbus.tcp.port = '5020'", code=78,
    )
    assert line.count("types.toml:") == 3


def test_error_wording_for_arrays_tables_and_empty_ports() -> None:
    def msg(data: dict) -> str:
        with pytest.raises(ConfigError) as ei:
            settings_from_dict(data, "c.toml")
        return str(ei.value)

    assert msg({"roi": {"mode": "polygon", "polygon": [[1, 2], [3], [4, 5]]}}) == (
        "c.toml: roi.polygon[1] = [3]: needs 2 or more items"
    )
    assert "c.toml: snake = 5: must be a table ([snake] with keys)" in msg({"snake": 5})
    assert "modbus.stale_after_s = inf" in msg({"modbus": {"stale_after_s": float("inf")}})
    assert "serial.port = ''" in msg({"serial": {"enabled": True, "port": ""}})
    # a polygon given as TOML arrays is still fine under strict validation
    s = settings_from_dict({"roi": {"mode": "polygon", "polygon": [[1, 1], [200, 3], [4, 90]]}})
    assert s.roi.polygon == [(1.0, 1.0), (200.0, 3.0), (4.0, 90.0)]


def test_missing_video_source_is_caught_by_check_config_and_run(tmp_path: Path) -> None:
    cfg = write_config(tmp_path / "video.toml",
                       '[source]\nkind = "video"\n[source.video]\npath = "/nonexistent/a.avi"\n')
    for command in ("check-config", "run --config"):
        r = sonotrackd(*command.split(), str(cfg))
        one_line_error(r, "video.toml: source.video.path = '/nonexistent/a.avi'",
                       "no such file or folder", code=78)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr  # refused before any log


def test_check_config_notes_an_absent_grabber(tmp_path: Path) -> None:
    cfg = tmp_path / "v4l2.toml"
    cfg.write_text('[source]\nkind = "v4l2"\n[source.v4l2]\ndevice = "/dev/video97"\n')
    r = sonotrackd("check-config", str(cfg))
    assert r.returncode == 0, r.stderr
    assert "source: v4l2 /dev/video97 640x480 YUYV at 25 fps (not present now" in r.stdout


# --------------------------------------------------------------------------- replay
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--max-frames", "0"], "argument --max-frames: must be at least 1, got 0"),
        (["--seed", "nan,5"], "--seed nan,5: every number must be finite"),
        (["--init-ellipse", "100,100,0,0,0"], "the semi-axes A and B must be above 0 px"),
        (["--seed", "5000,10"], "--seed 5000,10: outside the 640x480 px frame"),
    ],
)
def test_replay_option_values(args: list[str], needle: str) -> None:
    one_line_error(sonotrackd("replay", "phantom:lateral", *args), needle)


def test_replay_seed_that_finds_nothing_is_said_once(tmp_path: Path) -> None:
    # inside the scan (a seed outside it is an input error: test_replay.py)
    r = sonotrackd("replay", "phantom:lateral", "--seed", "200,400", "--max-frames", "4")
    assert r.returncode == 0, r.stderr
    said = [ln for ln in r.stderr.splitlines() if "seed (200, 400)" in ln]
    assert len(said) == 1 and "not acquired" in said[0], r.stderr
    assert len(r.stdout.splitlines()) == 4  # the frames are still reported


def test_replay_of_single_pictures(tmp_path: Path) -> None:
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a picture")
    one_line_error(sonotrackd("replay", str(junk)), "junk.png: cannot be decoded as an image")
    colour = tmp_path / "colour.png"
    cv2.imwrite(str(colour), np.full((120, 160, 3), 90, np.uint8))
    r = sonotrackd("replay", str(colour))
    assert r.returncode == 0 and r.stderr == "", r.stderr  # FFmpeg used to warn about rgb24
    assert len(r.stdout.splitlines()) == 1


# --------------------------------------------------------------------------- other commands
def test_output_on_a_full_disk_is_one_line() -> None:
    with open("/dev/full", "w") as full:
        r = sonotrackd("registers", "--json", stdout=full)
    one_line_error(r, "sonotrackd registers: error: cannot write the output: No space left")


def test_calibrate_says_why_the_png_cannot_be_written(tmp_path: Path) -> None:
    noise = tmp_path / "noise.png"  # no pattern: the annotated picture shows the frame
    cv2.imwrite(str(noise), np.random.default_rng(1).integers(0, 256, (240, 320), np.uint8))
    r = sonotrackd("calibrate", "--pattern", "horizontal", "--profile", "p", "--dry-run",
                   "--png", str(tmp_path / "no" / "report.png"), str(noise))
    one_line_error(r, "report.png: cannot write the PNG report (no folder")


# --------------------------------------------------------------------------- the daemon
def test_modbus_port_in_use_names_the_reason(tmp_path: Path) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        cfg = tmp_path / "busy.toml"
        cfg.write_text(f'[feature_log]\nenabled = false\n[modbus.tcp]\nport = {port}\n'
                       "[http]\nenabled = false\n")
        r = sonotrackd("run", "--config", str(cfg))
    line = one_line_error(r, f"modbus: cannot listen on 127.0.0.1:{port} (modbus.tcp)",
                          "address already in use")
    assert "pymodbus" not in r.stderr and "stopped after" not in r.stderr, r.stderr
    assert line.startswith("sonotrackd run: error:")


def test_sigterm_to_the_whole_group_stops_cleanly(tmp_path: Path) -> None:
    """systemd stops a service by signalling its cgroup: the forkserver behind the Modbus
    server got SIGTERM too, died, and the stop printed a traceback from the pipe reader."""
    d = RunningDaemon(write_config(tmp_path / "c.toml"))
    d.wait_for("ready: first frame processed")
    d.signal_group(signal.SIGTERM)
    assert d.finish() == 0, d.stderr
    assert "Traceback" not in d.stderr and "stopped after" in d.stderr, d.stderr


def test_ctrl_c_while_starting_prints_no_traceback(tmp_path: Path) -> None:
    """Ctrl-C reaches every process of the terminal's group, the forkserver importing its
    modules included (that was a KeyboardInterrupt traceback, then an EOFError in the daemon)."""
    d = RunningDaemon(write_config(tmp_path / "c.toml"))
    d.wait_for("feature log:")  # next: the Modbus server's forkserver starts
    d.process.wait_until(lambda: _children(d.proc.pid), 30.0, "the forkserver to start", 0.002)
    d.signal_group(signal.SIGINT)
    assert d.finish() in (0, 130), d.stderr
    assert "Traceback" not in d.stderr and "KeyboardInterrupt" not in d.stderr, d.stderr


def test_reload_whose_outputs_fail_is_reported_as_failed(tmp_path: Path) -> None:
    """New outputs that cannot start: the old ones run again, and the log must not say
    "reloaded" as if all were well (it did, and the ERROR bit stayed down)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    cfg = write_config(tmp_path / "c.toml")
    d = RunningDaemon(cfg)
    d.wait_for("ready: first frame processed")
    # Modbus takes the port first, so the status page cannot listen on it
    cfg.write_text(f'[feature_log]\ndirectory = "{tmp_path / "features"}"\n'
                   f"[modbus.tcp]\nport = {free}\n[http]\nport = {free}\n")
    d.proc.send_signal(signal.SIGHUP)
    d.wait_for("configuration reloaded from")
    d.proc.send_signal(signal.SIGTERM)
    assert d.finish() == 0, d.stderr
    reloaded = [ln for ln in d.lines if "configuration reloaded from" in ln]
    assert len(reloaded) == 1 and " ERROR " in reloaded[0], d.stderr
    assert "except the outputs (they keep the old modbus, serial and http settings)" in reloaded[0]
    assert "Traceback" not in d.stderr


def test_a_damaged_video_does_not_flood_the_log(tmp_path: Path) -> None:
    """Every damaged frame gave two FFmpeg lines and two warnings; now one line per 10 s."""
    video = tmp_path / "damaged.avi"
    from daemon.drivers.phantom import render

    first, _ = render("lateral", 0, 1)
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 25,
                        (first.shape[1], first.shape[0]), isColor=False)
    for i in range(40):
        w.write(render("lateral", i, 1)[0])
    w.release()
    data = bytearray(video.read_bytes())
    rng = np.random.default_rng(1)
    step = len(data) // 12
    for off in range(2 * step, 11 * step, step):  # garble a stretch of every few frames
        data[off:off + 4000] = rng.integers(0, 256, 4000, dtype=np.uint8).tobytes()
    video.write_bytes(bytes(data))
    cfg = write_config(tmp_path / "c.toml", '[source]\nkind = "video"\n[source.video]\n'
                       f'path = "{video}"\nrealtime = false\nloop = true\n')
    d = RunningDaemon(cfg)
    seq = int(d.process.wait_for_line(BAD_FRAME_LINE).group(1))
    # a few more passes over the damaged frames (40 a pass), seen in the feature log
    d.process.wait_until(lambda: _last_seq(tmp_path / "features") >= seq + 3 * 40, 60.0,
                         "three more passes over the file", 0.05)
    d.proc.send_signal(signal.SIGTERM)
    assert d.finish() == 0, d.stderr
    # the bad-frame report only (a "data stale ... not valid" warning is another matter)
    assert sum(bool(BAD_FRAME_LINE.search(ln)) for ln in d.lines) == 1, d.stderr
    assert not any("CRC" in ln or "[ffv1" in ln for ln in d.lines), d.stderr
