"""The JSONL feature log: content, rotation, flush policies, failures."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import mount_tmpfs, remount, wait_until

from daemon.drivers.featurelog import FILE_NAME, FeatureLog, FeatureLogConfig
from daemon.errors import OutputError
from daemon.features import FeatureVector, StatusFlags, TargetFeatures, TargetStatus


def fv(seq: int, contour: bool = True) -> FeatureVector:
    t = TargetFeatures(
        0, TargetStatus.TRACKING, True, area_px=5000.0 + seq, cx_px=300.5, cy_px=200.25,
        theta_deg=12.0, contour_px=((1.0, 2.0), (3.0, 4.0), (5.0, 1.0)) if contour else None,
    )
    return FeatureVector(
        seq=seq, heartbeat=seq + 1, t_capture_s=1.0, t_publish_s=1.004, wall_time_s=2.0,
        flags=StatusFlags.RUNNING | StatusFlags.FEATURES_VALID, proc_ms=3.5, latency_ms=4.0,
        profile="default", targets=(t,), desired={0: {"cx_mm": 20.0}},
    )


def lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def test_every_vector_is_one_json_line(tmp_path: Path) -> None:
    log = FeatureLog(FeatureLogConfig(directory=str(tmp_path / "a" / "b")))
    log.start()
    for i in range(5):
        log.append(fv(i))
    log.append_event("reload", config_checksum=123)
    log.close()
    recs = lines(tmp_path / "a" / "b" / FILE_NAME)
    assert [r["seq"] for r in recs[:5]] == [0, 1, 2, 3, 4]
    r = recs[2]
    assert r["flags"] == 9 and r["flag_names"] == ["RUNNING", "FEATURES_VALID"]
    assert r["targets"][0]["area_px"] == 5002.0 and r["targets"][0]["status"] == "tracking"
    assert "contour_px" not in r["targets"][0]  # not by default
    assert r["desired"] == {"0": {"cx_mm": 20.0}}
    assert recs[5]["event"] == "reload" and recs[5]["config_checksum"] == 123
    assert log.written_lines == 6 and log.lost_lines == 0


def test_contours_when_asked(tmp_path: Path) -> None:
    log = FeatureLog(FeatureLogConfig(directory=str(tmp_path), contours=True))
    log.start()
    log.append(fv(0))
    log.close()
    assert lines(tmp_path / FILE_NAME)[0]["targets"][0]["contour_px"][1] == [3.0, 4.0]


def test_rotation_by_size_keeps_the_newest_lines_contiguous(tmp_path: Path) -> None:
    cfg = FeatureLogConfig(directory=str(tmp_path), max_bytes=4096, backups=2)
    log = FeatureLog(cfg)
    log.start()
    n = 200
    for i in range(n):
        log.append(fv(i))
    log.close()
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == [FILE_NAME, f"{FILE_NAME}.1", f"{FILE_NAME}.2"]
    for name in files:
        assert (tmp_path / name).stat().st_size <= 4096
    seqs = [r["seq"] for name in (f"{FILE_NAME}.2", f"{FILE_NAME}.1", FILE_NAME)
            for r in lines(tmp_path / name)]
    assert seqs[-1] == n - 1 and seqs == list(range(seqs[0], n))  # oldest dropped, none between


def test_a_new_run_appends(tmp_path: Path) -> None:
    for run in range(2):
        log = FeatureLog(FeatureLogConfig(directory=str(tmp_path)))
        log.start()
        log.append(fv(run))
        log.close()
    assert [r["seq"] for r in lines(tmp_path / FILE_NAME)] == [0, 1]


@pytest.mark.parametrize("flush", ["every_frame", "every_second"])
def test_lines_reach_the_file_without_closing(tmp_path: Path, flush: str) -> None:
    log = FeatureLog(FeatureLogConfig(directory=str(tmp_path), flush=flush))
    log.start()
    try:
        log.append(fv(0))
        log.append(fv(1))
        assert wait_until(lambda: len(lines(tmp_path / FILE_NAME)) == 2, 20.0)
    finally:
        log.close()


def test_unwritable_directory_is_one_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    log = FeatureLog(FeatureLogConfig(directory=str(blocker / "sub")))
    with pytest.raises(OutputError, match=r"feature_log\.directory = '.*file/sub': cannot write"):
        log.start()


# --------------------------------------------------------------------------- never silently
# Real failures: a small tmpfs that fills, one mounted read-only, a directory removed, a
# rotation whose rename cannot happen. Every line is either in the file or counted as lost.
@pytest.fixture
def tmpfs(tmp_path: Path):
    """A function mounting a tmpfs at a path under tmp_path; all unmounted afterwards."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root and mount(8) for a real small filesystem")
    mounted: list[Path] = []

    def mount(name: str, options: str) -> Path:
        where = tmp_path / name
        mount_tmpfs(where, options)
        mounted.append(where)
        return where

    yield mount
    for where in reversed(mounted):
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=30)


def _settled(log: FeatureLog, n: int) -> bool:
    return wait_until(lambda: log.written_lines + log.lost_lines >= n, 10.0)


def _check_file(path: Path, written: int) -> list[int]:
    """Every line whole JSON; as many as counted written; the seqs they hold, in order."""
    recs = lines(path)
    assert len(recs) == written
    seqs = [r["seq"] for r in recs if "seq" in r]
    assert seqs == sorted(seqs)
    return seqs


@pytest.mark.parametrize("reserving", [True, False], ids=["reserved", "truncated"])
def test_a_full_disk_loses_lines_counted_and_says_so_once(tmpfs, caplog, reserving) -> None:
    """Both ways of keeping whole lines: the room reserved first, and (where the file system
    cannot reserve: switched off here) a cut line truncated away."""
    caplog.set_level(logging.INFO, logger="daemon.drivers.featurelog")
    mnt = tmpfs("full", "size=128k")
    filler = mnt / "filler"
    filler.write_bytes(b"x" * (112 * 1024))  # about 16 kB left: some 25 lines of 600 B
    log = FeatureLog(FeatureLogConfig(directory=str(mnt / "features"), flush="every_frame"))
    log._can_reserve = reserving
    log.start()
    try:
        for i in range(200):
            log.append(fv(i, contour=False))
        assert _settled(log, 200)
        assert log.lost_lines > 0 and log.written_lines > 0
        h = log.health()
        assert h.failing and h.lost_lines == log.lost_lines
        filler.unlink()  # room again
        for i in range(200, 300):
            log.append(fv(i, contour=False))
        assert _settled(log, 300)
    finally:
        log.close()
    assert log.written_lines + log.lost_lines == 300
    assert log.lost_frame_lines == log.lost_lines
    seqs = _check_file(mnt / "features" / FILE_NAME, log.written_lines)
    assert seqs[-100:] == list(range(200, 300))  # every line after the room came back
    errors = [r for r in caplog.records if r.levelno == logging.ERROR]
    infos = [r.getMessage() for r in caplog.records if "again" in r.getMessage()]
    assert len(errors) == 1 and "No space left" in errors[0].getMessage()
    assert len(infos) == 1 and f"{log.lost_lines} lines lost" in infos[0]


def test_a_read_only_directory_at_start_runs_flagged_and_resumes(tmpfs, caplog) -> None:
    caplog.set_level(logging.INFO, logger="daemon.drivers.featurelog")
    mnt = tmpfs("ro", "size=1m")
    (mnt / "features").mkdir()
    remount(mnt, "ro")
    log = FeatureLog(FeatureLogConfig(directory=str(mnt / "features"), flush="every_frame"))
    log.start(must_open=False)  # what the output does: the daemon runs, flagged
    try:
        assert log.health().failing and not log.health().open
        for i in range(40):
            log.append(fv(i, contour=False))
        assert _settled(log, 40)
        assert log.lost_lines == 40 and log.written_lines == 0
        remount(mnt, "rw")
        for i in range(40, 60):
            log.append(fv(i, contour=False))
        assert _settled(log, 60)
        assert log.health().open
    finally:
        log.close()
    assert _check_file(mnt / "features" / FILE_NAME, 20) == list(range(40, 60))
    errors = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    assert len(errors) == 1 and "Read-only file system" in errors[0]
    assert any("40 lines lost" in r.getMessage() for r in caplog.records)


def test_a_vanished_directory_is_made_again_or_its_lines_counted(tmp_path: Path) -> None:
    top = tmp_path / "a"
    log = FeatureLog(FeatureLogConfig(directory=str(top / "b"), flush="every_frame"))
    log.start()
    try:
        for i in range(10):
            log.append(fv(i, contour=False))
        assert _settled(log, 10)
        shutil.rmtree(top / "b")  # the log's own directory: made again, nothing lost
        for i in range(10, 20):
            log.append(fv(i, contour=False))
        assert _settled(log, 20)
        assert log.lost_lines == 0
        assert [r["seq"] for r in lines(top / "b" / FILE_NAME)][-1] == 19
        shutil.rmtree(top)  # its parent too: cannot be made again, lines counted
        for i in range(20, 30):
            log.append(fv(i, contour=False))
        assert _settled(log, 30)
        assert log.lost_lines == 10 and log.health().failing
        top.mkdir()
        for i in range(30, 40):
            log.append(fv(i, contour=False))
        assert _settled(log, 40)
    finally:
        log.close()
    assert log.written_lines + log.lost_lines == 40
    assert [r["seq"] for r in lines(top / "b" / FILE_NAME)] == list(range(30, 40))


def test_a_failed_rotation_keeps_every_line_and_flags(tmp_path: Path, caplog) -> None:
    caplog.set_level(logging.INFO, logger="daemon.drivers.featurelog")
    blocker = tmp_path / f"{FILE_NAME}.1"
    blocker.mkdir()
    (blocker / "x").write_text("keeps the rename from replacing it")
    log = FeatureLog(FeatureLogConfig(directory=str(tmp_path), max_bytes=4096, backups=1,
                                      flush="every_frame"))
    log.start()
    try:
        for i in range(40):
            log.append(fv(i, contour=False))
        assert _settled(log, 40)
        assert log.health().failing and log.lost_lines == 0
        assert (tmp_path / FILE_NAME).stat().st_size > 4096
        shutil.rmtree(blocker)
        for i in range(40, 44):  # rotates at the first: fewer than fill the new file
            log.append(fv(i, contour=False))
        assert _settled(log, 44)
        assert not log.health().failing
    finally:
        log.close()
    assert len(lines(tmp_path / f"{FILE_NAME}.1")) == 40  # the overgrown file, whole
    seqs = [r["seq"] for name in (f"{FILE_NAME}.1", FILE_NAME) for r in lines(tmp_path / name)]
    assert seqs == list(range(44)) and log.lost_lines == 0
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("cannot rotate" in m for m in msgs) == 1
    assert sum("rotating" in m and "again" in m for m in msgs) == 1


def test_the_stop_record_carries_the_logs_own_counts(tmp_path: Path) -> None:
    log = FeatureLog(FeatureLogConfig(directory=str(tmp_path)))
    log.start()
    for i in range(7):
        log.append(fv(i, contour=False))
    log.append(fv(6, contour=False), frame=False)  # a heartbeat
    log.append_event("stop", counts=True, frames=7)
    log.close()
    recs = lines(tmp_path / FILE_NAME)
    stop = recs[-1]
    assert stop["event"] == "stop" and stop["log_lines_written"] == 8
    assert stop["log_lines_lost"] == 0 and stop["log_frame_lines_lost"] == 0


def test_a_reload_swaps_the_log_only_once_the_new_one_is_open(tmp_path: Path) -> None:
    """A reload's output plan with the real feature-log driver: an unwritable new directory
    keeps the old output (and its settings); a good one replaces it, the lost count carried
    over."""
    from daemon.commands import CommandQueue
    from daemon.config import settings_from_dict
    from daemon.outputs import Fanout, build_sections, plan_outputs, stop_outputs, swap

    def restart_sections(fanout, commands, new, old):
        """What the reloader does: plan beside the old outputs, swap, stop the replaced."""
        plan = plan_outputs(fanout, commands, new, old)
        stop_outputs(swap(fanout, plan))
        return plan.settings, plan.missed

    def settings(directory: Path):
        return settings_from_dict({"feature_log": {"directory": str(directory)},
                                   "modbus": {"tcp": {"enabled": False}},
                                   "http": {"enabled": False}}, "test")

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    old = settings(tmp_path / "old")
    fanout = Fanout()
    for section, out in build_sections(old):
        if section == "feature_log":
            fanout.outputs.append(out)
            fanout.sections[id(out)] = section
    commands = CommandQueue()
    fanout.start(commands)
    (first,) = fanout.of_section("feature_log")
    try:
        first.log._count_lost(3, frames=3)  # as if a full disk had cost three lines
        in_force, missed = restart_sections(fanout, commands, settings(blocker / "x"), old)
        assert fanout.of_section("feature_log") == [first]
        assert missed == ["feature_log output (it keeps the old settings)"]
        assert in_force.feature_log == old.feature_log
        in_force, missed = restart_sections(fanout, commands, settings(tmp_path / "new"), old)
        (second,) = fanout.of_section("feature_log")
        assert second is not first and missed == [] and second.log_health().open
        assert fanout.log_health().lost_lines == 3  # the old output's losses still count
    finally:
        fanout.stop()


# A reader tailing the log (a log shipper, the soak's tailer) reads the file as it grows. It
# must see what the file holds at rest: a byte written and then taken back (a line cut by a
# full disk, truncated away) has been read by then, and the reader reads on past the cut into
# the middle of the next line: one mixed line, one line missed, nothing counted. The probe
# below is that reader at its worst moment: an audit hook reads the file just before any
# ftruncate of it (in a process of its own: an audit hook cannot be removed).
_READER_PROBE = r"""
import json, os, sys, time
from daemon.drivers.featurelog import FILE_NAME, FeatureLog, FeatureLogConfig
from daemon.features import FeatureVector, StatusFlags, TargetFeatures, TargetStatus

mnt = sys.argv[1]
seen = {"fh": None, "rest": b"", "lines": [], "truncations": 0}

def read():
    data = seen["fh"].read() if seen["fh"] else b""
    parts = (seen["rest"] + data).split(b"\n")
    seen["rest"] = parts.pop()
    seen["lines"] += parts

def hook(event, args):
    if event == "os.truncate":
        seen["truncations"] += 1
        read()

sys.addaudithook(hook)

def vector(seq):
    t = TargetFeatures(0, TargetStatus.TRACKING, True, area_px=1000.0 + 7.25 * seq,
                       cx_px=300.0 + seq, cy_px=200.0, theta_deg=float(seq % 90))
    return FeatureVector(seq=seq, heartbeat=seq, t_capture_s=seq / 25.0,
                         t_publish_s=seq / 25.0 + 0.004, wall_time_s=1e9 + seq,
                         flags=StatusFlags.RUNNING, proc_ms=3.5, latency_ms=4.0,
                         profile="default", targets=(t,))

log = FeatureLog(FeatureLogConfig(directory=os.path.join(mnt, "features"),
                                  flush="every_frame"))
log.start()
seen["fh"] = open(os.path.join(mnt, "features", FILE_NAME), "rb", buffering=0)
n = 0

def put(k):
    global n
    for _ in range(k):
        log.append(vector(n))
        n += 1
    deadline = time.monotonic() + 20.0
    while log.written_lines + log.lost_lines < n and time.monotonic() < deadline:
        time.sleep(0.005)
    read()

filler = os.path.join(mnt, "filler")
for _ in range(int(sys.argv[2])):
    put(7)
    with open(filler, "wb", buffering=0) as f:  # to the last byte: the log's page is left
        for size in (65536, 512, 1):
            try:
                while f.write(b"\0" * size):
                    pass
            except OSError:
                pass
    put(5)
    os.unlink(filler)
put(3)
log.close()
read()
with open(os.path.join(mnt, "features", FILE_NAME), "rb") as f:
    at_rest = f.read().split(b"\n")
print(json.dumps({"appended": n, "written": log.written_lines, "lost": log.lost_lines,
                  "lost_frames": log.lost_frame_lines, "truncations": seen["truncations"],
                  "seen": [x.decode(errors="replace") for x in seen["lines"]],
                  "rest": seen["rest"].decode(errors="replace"),
                  "at_rest": [x.decode(errors="replace") for x in at_rest]}))
"""


@pytest.mark.integration
def test_a_reader_tailing_the_log_through_full_disks_sees_what_the_file_holds(tmpfs) -> None:
    mnt = tmpfs("tail", "size=256k")
    r = subprocess.run([sys.executable, "-c", _READER_PROBE, str(mnt), "12"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    at_rest = out["at_rest"]
    assert at_rest[-1] == ""  # the file ends with a whole line
    assert out["lost"] > 0 and out["written"] == len(at_rest) - 1  # the disk did fill
    seqs = [json.loads(x)["seq"] for x in at_rest[:-1]]
    assert seqs == sorted(set(seqs))
    assert out["written"] + out["lost_frames"] == out["appended"]  # every frame: in, or counted
    # what the reader saw as the file grew is what the file holds: no mixed line, none missed
    assert out["rest"] == ""
    assert out["seen"] == at_rest[:-1], (
        f"{out['truncations']} truncations under the reader; first difference: "
        + next((f"{a!r} / {b!r}" for a, b in zip(out["seen"], at_rest, strict=False) if a != b),
               "lengths"))


def test_a_close_that_times_out_leaves_the_file_to_its_writer(tmp_path: Path) -> None:
    """A writer stuck in a write (here a FIFO nobody reads: a stalled disk) when close()
    gives up waiting: its descriptor stays its own until it is done, every line reaches the
    file, nothing reaches the next file opened (here ``other``, a reload's new log, which a
    descriptor number closed under the writer could go to)."""
    path = tmp_path / FILE_NAME
    os.mkfifo(path)
    reader = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    log = FeatureLog(FeatureLogConfig(directory=str(tmp_path), flush="every_second"))
    log.start()
    for i in range(300):  # some 180 kB: the pipe holds 64 kB
        log.append(fv(i, contour=False))
    log.append_event("stop", counts=True)  # a line made at write time: a second write
    for i in range(300, 310):
        log.append(fv(i, contour=False))
    writer = log._thread
    assert writer is not None
    log.close(timeout_s=0.3)
    assert writer.is_alive()  # still in its first write
    other = os.open(tmp_path / "other", os.O_WRONLY | os.O_CREAT, 0o644)
    got = bytearray()

    def drained() -> bool:
        with contextlib.suppress(BlockingIOError):
            while chunk := os.read(reader, 65536):
                got.extend(chunk)
        return not writer.is_alive()

    try:
        assert wait_until(drained, 20.0)
        drained()
    finally:
        os.close(other)
        os.close(reader)
    assert (tmp_path / "other").stat().st_size == 0
    recs = [json.loads(x) for x in bytes(got).splitlines()]
    assert [r["seq"] for r in recs if "seq" in r] == list(range(310))
    assert recs[300]["event"] == "stop" and recs[300]["log_lines_written"] == 300
    assert log.written_lines == 311 and log.lost_lines == 0


def test_the_room_reserved_is_whole_lines_and_shows_no_byte(tmpfs) -> None:
    import errno

    from daemon.drivers.featurelog import lines_that_fit

    mnt = tmpfs("room", "size=64k")
    (mnt / "filler").write_bytes(b"x" * (64 * 1024 - 3 * 4096))  # three pages left
    fd = os.open(mnt / "log", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        assert lines_that_fit(fd, 0, [1000] * 5) == (5, None)
        n, err = lines_that_fit(fd, 0, [1000] * 20, lead=1)
        assert 1 + 1000 * n <= 3 * 4096 < 1 + 1000 * (n + 1)
        assert err is not None and err.errno == errno.ENOSPC
        assert os.fstat(fd).st_size == 0  # reserved, nothing a reader could see
        os.write(fd, b"y" * (1 + 1000 * n))  # what was reserved can be written
    finally:
        os.close(fd)
