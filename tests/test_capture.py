"""The newest-frame slot and the capture thread, with real sources (phantom, video files)."""

from __future__ import annotations

import json
import logging
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_until
from sample_data import PYMUST

from daemon.capture import CaptureThread, LatestFrameSlot, SourceState
from daemon.drivers.phantom import PhantomSource
from daemon.drivers.video import VideoSource
from daemon.frames import Frame

SAMPLE = PYMUST / "sample01_irregular.avi"


def frame(seq: int) -> Frame:
    return Frame(np.zeros((4, 4), np.uint8), seq, float(seq))


def need_sample() -> Path:
    if not SAMPLE.is_file():
        pytest.skip(f"shared sample data not found at {SAMPLE}")
    return SAMPLE


def test_slot_keeps_only_the_newest_and_counts_the_rest() -> None:
    slot = LatestFrameSlot()
    assert slot.take(0.01) is None
    assert slot.put(frame(1)) is False
    assert slot.put(frame(2)) is True
    assert slot.put(frame(3)) is True
    got = slot.take(0.01)
    assert got is not None and got.seq == 3
    assert slot.dropped == 2 and slot.delivered == 1
    assert slot.take(0.01) is None  # taken frames are gone


def test_slot_take_wakes_on_put_and_on_wake() -> None:
    slot = LatestFrameSlot()
    threading.Timer(0.05, slot.put, args=(frame(7),)).start()
    got = slot.take(5.0)
    assert got is not None and got.seq == 7
    threading.Timer(0.05, slot.wake).start()
    t0 = time.monotonic()
    assert slot.take(5.0) is None
    assert time.monotonic() - t0 < 4.0  # woken, not timed out
    assert slot.wait_empty(0.01)
    slot.put(frame(8))
    assert not slot.wait_empty(0.01)


def test_a_slow_consumer_gets_the_newest_frames_and_drops_are_counted() -> None:
    slot = LatestFrameSlot()
    cap = CaptureThread(PhantomSource("lateral", realtime=True), slot)
    cap.start()
    taken = []
    try:
        while len(taken) < 8:
            f = slot.take(1.0)
            if f is not None:
                taken.append(f)
                time.sleep(0.2)  # 5 periods of "processing"
    finally:
        assert cap.stop(1.0)
    seqs = [f.seq for f in taken]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    unseen = (seqs[-1] - seqs[0] + 1) - len(seqs)  # made between first and last, not taken
    assert slot.dropped + cap.source_gaps >= unseen > 0
    assert slot.dropped >= 8
    assert cap.state == SourceState.OK and not cap.alive


def test_lossless_capture_delivers_every_frame_of_a_file() -> None:
    slot = LatestFrameSlot()
    cap = CaptureThread(VideoSource(need_sample(), realtime=False), slot, lossless=True)
    cap.start()
    seqs = []
    while True:
        f = slot.take(1.0)
        if f is None:
            if cap.state == SourceState.ENDED:
                break
            continue
        seqs.append(f.seq)
        time.sleep(0.005)
    n = json.loads((PYMUST / "sample01_irregular" / "truth.json").read_text())["n_frames"]
    assert seqs == list(range(n)) and slot.dropped == 0
    assert cap.stop(1.0)


def test_a_source_that_appears_later_is_opened_on_retry(tmp_path: Path, caplog) -> None:
    path = tmp_path / "late.avi"
    slot = LatestFrameSlot()
    cap = CaptureThread(VideoSource(path, realtime=True, loop=True), slot,
                        backoff_min_s=0.02, backoff_max_s=0.05)
    with caplog.at_level(logging.DEBUG, "daemon.capture"):
        cap.start()
        assert wait_until(lambda: cap.open_failures >= 3, 20.0, interval_s=0.01)
        assert cap.state == SourceState.LOST and "no such file" in cap.error
        shutil.copy(need_sample(), path)
        assert wait_until(lambda: cap.state == SourceState.OK, 20.0, interval_s=0.01)
        assert slot.take(2.0) is not None
        assert cap.stop(1.0)
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "late.avi: no such file or folder" in errors[0].message
    assert cap.reopens == 1 and cap.open_failures == 0 and cap.error == ""
    assert any("source back" in r.message for r in caplog.records)


def test_stop_is_prompt_while_the_source_waits() -> None:
    slot = LatestFrameSlot()
    cap = CaptureThread(PhantomSource("tilt", realtime=True, fps=1.0), slot,
                        read_timeout_s=0.1)
    cap.start()
    assert slot.take(2.0) is not None  # frame 0 at once, the next one in a second
    t0 = time.monotonic()
    assert cap.stop(1.0)
    assert time.monotonic() - t0 < 0.9
