"""Recorder: lossless frames + timestamps + features, replayable; slow and full disks drop
frames from the recording only (counted, logged), never block the publisher."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import wait_until
from http_support import make_fv, sample_image, truth_targets

from daemon.drivers.recorder import INDEX_NAME, META_NAME, Recorder
from daemon.drivers.video import VideoSource
from daemon.errors import OutputError
from daemon.frames import Frame
from daemon.playback import FrameReader


def _frames(n: int, seq0: int = 0, t0_s: float = 100.0) -> list[Frame]:
    """Distinct real frames: the sample shifted by a few pixels each (and exact timestamps)."""
    base = sample_image()
    return [
        Frame(image=np.roll(base, 3 * i, axis=1).copy(), seq=seq0 + i, t_capture_s=t0_s + 0.04 * i)
        for i in range(n)
    ]


def _lines(directory: Path) -> list[dict]:
    return [json.loads(s) for s in (directory / INDEX_NAME).read_text().splitlines()]


def test_records_losslessly_and_the_folder_replays_through_the_video_source(tmp_path):
    rec = Recorder(tmp_path / "rec", max_queue_frames=50, fmt="png")
    rec.start(None)
    frames = _frames(6)
    targets = truth_targets(0)
    fvs = []
    for fr in frames:
        fv = make_fv(fr.seq, targets, t_capture_s=fr.t_capture_s)
        fvs.append(fv)
        rec.publish_frame(fr, fv)
        rec.publish(fv)  # the loop hands the same vector to publish too: written once
    heartbeat = make_fv(frames[-1].seq, targets)
    rec.publish(heartbeat)  # a tick without a frame: a line without a file
    rec.stop()
    assert rec.join(10.0)

    d = rec.directory
    assert d == tmp_path / "rec"
    pngs = sorted(p.name for p in d.glob("*.png"))
    assert pngs == [f"frame_{i:08d}.png" for i in range(6)]
    assert not list(d.glob("*.part"))

    # replay the folder with the real video source: bit-identical frames, in order
    src = VideoSource(d, realtime=False)
    src.open()
    try:
        for fr in frames:
            got = src.read(1.0)
            assert got is not None
            assert got.image.dtype == np.uint8 and np.array_equal(got.image, fr.image)
        with pytest.raises(EOFError):
            src.read(1.0)
    finally:
        src.close()

    lines = _lines(d)
    assert [ln["file"] for ln in lines] == pngs + [None]
    assert [ln["seq"] for ln in lines[:6]] == [fr.seq for fr in frames]
    assert [ln["t_capture_s"] for ln in lines[:6]] == [fr.t_capture_s for fr in frames]
    for ln, fv in zip(lines, [*fvs, heartbeat], strict=True):
        assert ln["features"] == json.loads(json.dumps(fv.to_json_dict()))
        assert ln["recording_dropped"] == 0
    meta = json.loads((d / META_NAME).read_text())
    assert meta["frames_written"] == 6 and meta["frames_dropped"] == 0
    assert rec.stats().active is False


def test_a_second_recording_never_overwrites_the_first(tmp_path):
    first = Recorder(tmp_path, max_queue_frames=10, fmt="png")
    first.start(None)
    first.publish_frame(_frames(1)[0], make_fv(0))
    first.stop()
    assert first.join(10.0)
    second = Recorder(tmp_path, max_queue_frames=10, fmt="png")
    second.start(None)
    second.publish_frame(_frames(1, seq0=7)[0], make_fv(7))
    second.stop()
    assert second.join(10.0)
    assert second.directory.parent == tmp_path and second.directory.name.startswith("session-")
    assert _lines(tmp_path)[0]["seq"] == 0
    assert _lines(second.directory)[0]["seq"] == 7


def test_slow_disk_drops_frames_from_the_recording_without_blocking(tmp_path, caplog):
    """A burst far faster than PNG writing: the bounded queue overflows and drops; every
    publish returns, and what was written is complete and consistent."""
    caplog.set_level(logging.WARNING, logger="sonotrack.recorder")
    rec = Recorder(tmp_path / "rec", max_queue_frames=3, fmt="png")
    rec.start(None)
    frames = _frames(200)
    for fr in frames:
        rec.publish_frame(fr, make_fv(fr.seq, t_capture_s=fr.t_capture_s))
    dropped_in_burst = rec.dropped_queue_full
    rec.stop()
    assert rec.join(30.0)
    assert dropped_in_burst > 0
    assert rec.frames_written + rec.frames_dropped == 200
    assert rec.dropped_write_error == 0
    pngs = sorted(rec.directory.glob("frame_*.png"))
    lines = _lines(rec.directory)
    assert len(pngs) == len(lines) == rec.frames_written
    by_seq = {fr.seq: fr for fr in frames}
    for ln in lines:  # each written frame is the frame its line names, bit for bit
        img = cv2.imread(str(rec.directory / ln["file"]), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(img, by_seq[ln["seq"]].image)
    drops = [ln["recording_dropped"] for ln in lines]
    assert drops == sorted(drops) and drops[-1] > 0
    assert any("recording queue full" in r.getMessage() for r in caplog.records)
    assert any("tracking is not affected" in r.getMessage() for r in caplog.records)


@contextlib.contextmanager
def _tiny_filesystem(path: Path, size: str = "1m"):
    """A real 1 MiB tmpfs (needs mount privileges); skips the test otherwise."""
    path.mkdir()
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
        capture_output=True,
        text=True,
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({res.stderr.strip()})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_full_disk_drops_frames_and_recovers_when_space_returns(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="sonotrack.recorder")
    with _tiny_filesystem(tmp_path / "disk") as disk:
        filler = disk / "filler.bin"
        filler.write_bytes(os.urandom(700 * 1024))  # leaves room for one or two frames
        rec = Recorder(disk / "rec", max_queue_frames=50, fmt="png")
        rec.start(None)
        frames = _frames(12)
        for fr in frames:  # paced so the queue never fills: drops come from the disk
            rec.publish_frame(fr, make_fv(fr.seq, t_capture_s=fr.t_capture_s))
            wait_until(lambda: rec.stats().queued == 0, 20.0)
        assert wait_until(lambda: rec.stats().queued == 0, 20.0)
        written_full = rec.frames_written
        assert rec.dropped_write_error > 0
        assert rec.dropped_queue_full == 0
        assert "No space left on device" in rec.stats().last_error
        assert written_full + rec.frames_dropped == 12
        assert not list((disk / "rec").glob("*.part"))  # no half-written frame left behind

        filler.unlink()  # space comes back: writing resumes after the retry pause
        time.sleep(1.1)
        more = _frames(3, seq0=100)
        for fr in more:
            rec.publish_frame(fr, make_fv(fr.seq, t_capture_s=fr.t_capture_s))
            wait_until(lambda: rec.stats().queued == 0, 20.0)
        rec.stop()
        assert rec.join(10.0)
        assert rec.frames_written == written_full + 3

        lines = _lines(rec.directory)  # parseable: no half line from the full disk
        files = [ln["file"] for ln in lines if ln["file"]]
        assert len(files) == rec.frames_written
        assert sorted(p.name for p in rec.directory.glob("frame_*.png")) == sorted(files)
        assert [ln["seq"] for ln in lines][-3:] == [100, 101, 102]
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("cannot write" in m and "No space left on device" in m for m in msgs) == 1
    assert any("writing again" in m for m in msgs)


def test_unwritable_directory_is_one_clear_error(tmp_path):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    rec = Recorder(blocker / "rec", max_queue_frames=5, fmt="png")
    with pytest.raises(OutputError) as err:
        rec.start(None)
    msg = str(err.value)
    assert "\n" not in msg and str(blocker / "rec") in msg and "recorder" in msg


def test_enospc_on_the_index_drops_the_frames_it_would_orphan(tmp_path):
    """Without mount rights too: the index opened on /dev/full gets the kernel's ENOSPC on
    every write; no frame is kept without its line, and every one is counted."""
    d = tmp_path / "rec"
    d.mkdir()
    (d / INDEX_NAME).symlink_to("/dev/full")
    rec = Recorder(d, max_queue_frames=50, fmt="png")
    rec.start(None)
    for fr in _frames(4):
        rec.publish_frame(fr, make_fv(fr.seq))
        wait_until(lambda: rec.stats().queued == 0, 20.0)
    rec.stop()
    assert rec.join(10.0)
    assert rec.frames_written == 0 and rec.frames_dropped == 4
    assert "No space left on device" in rec.last_error
    assert not list(d.glob("frame_*")) and not list(d.glob("*.part"))


def test_ffv1_segments_keep_every_frame_exactly_with_the_journal_at_its_frame(tmp_path):
    rec = Recorder(tmp_path / "rec", max_queue_frames=50)  # the default format: FFV1
    rec.start(None)
    frames = _frames(4, seq0=10)
    frames[2] = Frame(frames[2].image, seq=14, t_capture_s=frames[2].t_capture_s)  # 2 lost
    frames[3] = Frame(frames[3].image[:240, :320].copy(), seq=15, t_capture_s=200.0)  # resized
    targets = truth_targets(0)
    rec.record_event("command", {"type": "Pause", "args": {}})
    rec.publish_frame(frames[0], make_fv(frames[0].seq, targets))
    rec.record_event("acquire_submit", {"job": 1, "what": "auto"})
    rec.record_event("tick", {"tracked": True, "deferred": True})
    rec.record_event("acquire_submit", {"job": 2, "what": "reacquire"})
    for fr in frames[1:]:
        rec.publish_frame(fr, make_fv(fr.seq, targets))
    rec.record_event("acquire_taken", {"job": 1})  # after the last frame: frame null
    rec.stop()
    assert rec.join(10.0)

    lines = _lines(rec.directory)
    events = [(ln["event"], ln["frame"], ln["phase"]) for ln in lines if "event" in ln]
    assert events == [("command", 10, "before"), ("acquire_submit", 11, "before"),
                      ("acquire_submit", 11, "after"), ("acquire_taken", None, "before")]
    framed = [ln for ln in lines if "features" in ln]
    assert [(ln["file"], ln["index"]) for ln in framed] == [
        ("frames_000.mkv", 0), ("frames_000.mkv", 1), ("frames_000.mkv", 2), ("frames_001.mkv", 0)]
    assert [ln["gap"] for ln in framed] == [0, 0, 2, 0]
    assert [ln["tick"] for ln in framed] == [None, {"tracked": True, "deferred": True}, None, None]
    reader = FrameReader(rec.directory)
    for ln, fr in zip(framed, frames, strict=True):  # bit for bit, through OpenCV's decoder
        assert np.array_equal(reader.image(ln["file"], ln["index"]), fr.image)
    reader.close()
    meta = json.loads((rec.directory / META_NAME).read_text())
    assert meta["frame_format"] == "ffv1" and meta["frames_written"] == 4
    assert meta["events_written"] == 4 and meta["write_ms"]["median"] > 0


def test_journal_events_are_never_dropped_when_frames_are(tmp_path):
    rec = Recorder(tmp_path / "rec", max_queue_frames=1, fmt="png")
    rec.start(None)
    frames = _frames(30)
    for i, fr in enumerate(frames):  # faster than PNG encoding: frames are dropped
        rec.record_event("command", {"type": "Release", "args": {"target_id": i}})
        rec.publish_frame(fr, make_fv(fr.seq, truth_targets(0)))
    rec.stop()
    assert rec.join(30.0)
    lines = _lines(rec.directory)
    released = [ln["args"]["target_id"] for ln in lines if ln.get("event") == "command"]
    assert released == list(range(30))
    assert rec.frames_dropped > 0 and rec.frames_written + rec.frames_dropped == 30
