"""The real-time loop in-process: real tracker, real phantom and video sources, real threads.

The outputs here are small real Output implementations that keep what they receive.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from sample_data import PYMUST

from daemon import commands as cmd
from daemon.config import Settings, settings_from_dict
from daemon.drivers.phantom import PhantomSource
from daemon.drivers.video import VideoSource
from daemon.errors import ConfigError
from daemon.features import ErrorCode, FeatureVector, StatusFlags, TargetStatus
from daemon.frames import Frame
from daemon.outputs import OutputBase, _load, build_outputs
from daemon.service import Service, build_source
from daemon.tracking import TrackingPipeline

SAMPLES = PYMUST
PERIOD_MS = 40.0


class Collector(OutputBase):
    """An Output that keeps every vector and the frames handed with them."""

    name = "collector"

    def __init__(self) -> None:
        self.fvs: list[FeatureVector] = []
        self.frames: dict[int, Frame] = {}  # heartbeat -> frame
        self.commands: cmd.CommandQueue | None = None
        self.stopped = False

    def start(self, commands: cmd.CommandQueue) -> None:
        self.commands = commands

    def publish(self, fv: FeatureVector) -> None:
        self.fvs.append(fv)

    def publish_frame(self, frame: Frame, fv: FeatureVector) -> None:
        self.frames[fv.heartbeat] = frame

    def stop(self) -> None:
        self.stopped = True


class Failing(OutputBase):
    """An Output whose publish always raises (a driver bug)."""

    name = "failing"

    def start(self, commands: cmd.CommandQueue) -> None:
        pass

    def publish(self, fv: FeatureVector) -> None:
        raise RuntimeError("socket on fire")

    def stop(self) -> None:
        pass


class SlowPipeline(TrackingPipeline):
    """The real pipeline, then an artificial delay: a tracker slower than the frame rate."""

    delay_s = 0.07

    def process(self, frame, budget_s=None, with_contour=True):
        out = super().process(frame, budget_s, with_contour)
        time.sleep(self.delay_s)
        return out


def settings(**sections) -> Settings:
    base = {"feature_log": {"enabled": False}}
    base.update(sections)
    return settings_from_dict(base, "test")


def service(s: Settings, source=None, pipeline=None, outputs=None) -> tuple[Service, Collector]:
    col = Collector()
    svc = Service(s, source=source, pipeline=pipeline, outputs=[col, *(outputs or [])])
    return svc, col


def run_until(svc: Service, done, timeout_s: float) -> None:
    svc.start()
    try:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end and not done():
            svc.tick()
    finally:
        svc.close()


def frame_vectors(col: Collector) -> list[FeatureVector]:
    """Vectors of processed frames (heartbeat ticks repeat the previous seq)."""
    out, last = [], None
    for fv in col.fvs:
        if fv.heartbeat in col.frames or (fv.proc_ms > 0 and fv.seq != last):
            out.append(fv)
        last = fv.seq
    return out


def pymust(name: str) -> tuple[Path, dict]:
    if not SAMPLES.is_dir():
        pytest.skip(f"shared sample data not found at {SAMPLES}")
    return SAMPLES / f"{name}.avi", json.loads((SAMPLES / name / "truth.json").read_text())


# --------------------------------------------------------------------------- accuracy
def test_loop_on_the_phantom_tracks_the_truth_and_accounts_every_frame() -> None:
    s = settings(source={"phantom": {"sequence": "lateral"}})
    svc, col = service(s)
    run_until(svc, lambda: len(col.frames) >= 60, 30.0)
    assert col.stopped
    valid = [fv for fv in col.fvs if fv.valid and fv.heartbeat in col.frames]
    assert len(valid) >= 45, f"only {len(valid)} valid frames of {len(col.frames)}"
    dc, da = [], []
    for fv in valid:
        truth = next(t for t in col.frames[fv.heartbeat].truth if t.kind == "target")
        (f,) = fv.targets
        assert f.status == TargetStatus.TRACKING
        dc.append(np.hypot(f.cx_px - truth.cx_px, f.cy_px - truth.cy_px))
        da.append(abs(f.area_px - truth.area_px) / truth.area_px)
        assert f.semi_major_mm == pytest.approx(f.semi_major_px * 0.1, rel=1e-6)
    assert np.median(dc) <= 1.5 and max(dc) <= 3.0, (np.median(dc), max(dc))
    assert np.median(da) <= 0.05 and max(da) <= 0.10, (np.median(da), max(da))
    # heartbeat counts every publication; a deadline miss is exactly a latency over a period
    beats = [fv.heartbeat for fv in col.fvs]
    assert beats == list(range(1, len(beats) + 1))
    frames = frame_vectors(col)
    for prev, fv in zip(frames, frames[1:], strict=False):
        assert fv.seq > prev.seq
        assert fv.latency_ms >= fv.proc_ms > 0
        assert fv.deadline_misses - prev.deadline_misses == int(fv.latency_ms > PERIOD_MS)
        assert fv.t_publish_s - fv.t_capture_s == pytest.approx(fv.latency_ms / 1e3, abs=1e-6)
    assert svc.ready
    on = valid[-1].flags
    for bit in (StatusFlags.RUNNING, StatusFlags.SOURCE_OK, StatusFlags.TARGET_ACQUIRED):
        assert bit in on
    assert StatusFlags.DATA_STALE not in on and StatusFlags.ERROR not in on


def test_loop_on_a_replayed_video_file_matches_its_truth() -> None:
    """Accuracy, whatever the machine's load: the file is played losslessly (every frame
    reaches the loop, none dropped) and the tracker's budget is ample (190 ms at 5 fps), so
    no frame is cut short by a busy CPU; speed is measured in ``make bench``."""
    path, truth = pymust("sample01_irregular")
    s = settings(source={"kind": "video", "video": {"path": str(path), "realtime": False}},
                 loop={"fps": 5.0, "budget_ms": 190.0})
    svc, col = service(s)
    run_until(svc, lambda: svc.capture.state == "source ended" and svc.slot.delivered
              >= truth["n_frames"] and len(col.frames) >= truth["n_frames"], 60.0)
    assert len(col.frames) == truth["n_frames"]  # lossless: the loop sees every frame
    assert svc.dropped_frames == 0
    valid = [fv for fv in col.fvs if fv.valid and fv.heartbeat in col.frames]
    assert len(valid) >= truth["n_frames"] - 4  # the first frames go to auto-acquisition
    dc, da = [], []
    for fv in valid:
        tg = truth["frames"][col.frames[fv.heartbeat].meta["index"]]["target"]
        (f,) = fv.targets
        dc.append(np.hypot(f.cx_px - tg["cx"], f.cy_px - tg["cy"]))
        da.append(abs(f.area_px - tg["area_px2"]) / tg["area_px2"])
    assert np.median(dc) <= 1.5 and max(dc) <= 3.0, (np.median(dc), max(dc))
    assert np.median(da) <= 0.05 and max(da) <= 0.10, (np.median(da), max(da))


# --------------------------------------------------------------------------- deadline, drops
def test_slow_tracker_drops_and_counts_frames_while_latency_stays_bounded() -> None:
    s = settings(source={"phantom": {"sequence": "axial"}})
    svc, col = service(s, pipeline=SlowPipeline(s))
    run_until(svc, lambda: len(col.frames) >= 30
              and sum(bool(fv.targets) for fv in frame_vectors(col)) >= 20, 60.0)
    frames = frame_vectors(col)
    tracked = [fv for fv in frames if fv.targets]
    assert len(tracked) >= 20
    last = frames[-1]
    assert last.dropped_frames > 0 and last.deadline_misses > 0
    # drops account for the frames the source made that the loop never saw (the counter may
    # already include newer frames replaced while this one was processed)
    unseen = last.seq + 1 - len(frames)
    assert unseen <= last.dropped_frames <= unseen + 3
    # newest frame wins: latency is one slow processing plus at most one period, never a queue.
    # Measured by the loop's own times, not against a wall-clock bound (a loaded machine slows
    # every processing down): a frame waits for the loop at most while the frame before it was
    # processed (plus a period of slack); behind a queue it would wait for several.
    for prev, fv in zip(frames[len(frames) // 2:], frames[len(frames) // 2 + 1:], strict=False):
        waited_ms = fv.latency_ms - fv.proc_ms
        assert waited_ms < prev.proc_ms + PERIOD_MS + 60.0, (fv.seq, waited_ms, prev.proc_ms)
    assert StatusFlags.DEADLINE_MISSED in last.flags


# --------------------------------------------------------------------------- staleness
def test_when_the_source_stops_outputs_go_not_valid_and_the_heartbeat_goes_on() -> None:
    path, truth = pymust("sample01_irregular")
    # at 10 fps (file and loop), so that a loaded machine still tracks the last frame: the
    # tracker gets 95 ms a frame, acquisition 2.8 s of video
    period_ms = 100.0
    s = settings(source={"kind": "video", "video": {"path": str(path)}},
                 loop={"stale_periods": 3, "fps": 1e3 / period_ms, "budget_ms": 95.0})
    svc, col = service(s, source=VideoSource(path, realtime=True, fps=1e3 / period_ms))
    stale_after_s = 3 * period_ms / 1e3

    def late_vectors() -> list[FeatureVector]:
        frames = frame_vectors(col)
        processed = {id(fv) for fv in frames}
        return [fv for fv in col.fvs if id(fv) not in processed
                and fv.t_publish_s - frames[-1].t_capture_s > stale_after_s] if frames else []

    # until the source ended and eight heartbeats came after the stale window
    run_until(svc, lambda: svc.capture.state == "source ended" and len(late_vectors()) >= 8, 60.0)
    frames = frame_vectors(col)
    last_capture = frames[-1].t_capture_s
    assert frames[-1].valid
    processed = {id(fv) for fv in frames}
    after = [fv for fv in col.fvs if fv.t_publish_s > last_capture and id(fv) not in processed]
    late = [fv for fv in after if fv.t_publish_s - last_capture > stale_after_s]
    assert len(late) >= 8, "the heartbeat must keep counting without frames"
    assert [fv.heartbeat for fv in late] == list(range(late[0].heartbeat, late[-1].heartbeat + 1))
    for fv in late:
        assert not fv.valid and StatusFlags.DATA_STALE in fv.flags
        assert StatusFlags.SOURCE_OK not in fv.flags
        assert all(not t.valid and t.values() == (0.0,) * 13 for t in fv.targets)
        assert fv.seq == frames[-1].seq


# --------------------------------------------------------------------------- commands
def test_commands_pause_resume_release_profile_and_desired(caplog) -> None:
    s = settings(
        source={"phantom": {"sequence": "tilt"}},
        loop={"auto_acquire": True},
        calibration={
            "active": "default",
            "profiles": {"default": {}, "deep": {"sx_mm_per_px": 0.2, "sy_mm_per_px": 0.2}},
        },
    )
    svc, col = service(s)
    q = svc.commands
    steps = iter([
        (lambda: col.fvs and col.fvs[-1].valid, lambda: q.submit(cmd.Pause())),
        (lambda: StatusFlags.PAUSED in col.fvs[-1].flags, lambda: q.submit(cmd.Resume())),
        (lambda: col.fvs[-1].valid, lambda: q.submit(cmd.SelectProfile("nope"))),
        (lambda: True, lambda: q.submit(cmd.SelectProfile("deep"))),
        (lambda: col.fvs[-1].profile == "deep" and col.fvs[-1].valid,
         lambda: q.submit(cmd.SetDesired(0, (("cx_mm", 20.0), ("area_mm2", 50.0))))),
        (lambda: col.fvs[-1].desired, lambda: q.submit(cmd.Release(None))),
        (lambda: not col.fvs[-1].targets, lambda: None),
    ])
    marks: list[int] = []
    current = [next(steps)]

    def done() -> bool:
        cond, act = current[0]
        if col.fvs and cond():
            act()
            marks.append(len(col.fvs))
            try:
                current[0] = next(steps)
            except StopIteration:
                return True
        return False

    with caplog.at_level(logging.INFO, "sonotrack.service"):
        run_until(svc, done, 15.0)
    assert len(marks) == 7, f"stuck after step {len(marks)}"
    paused = [fv for fv in col.fvs[marks[0]:marks[1]] if StatusFlags.PAUSED in fv.flags]
    assert paused and all(not fv.valid for fv in paused)
    assert any("SelectProfile refused" in r.message and "nope" in r.message
               for r in caplog.records)
    deep = [fv for fv in col.fvs if fv.profile == "deep" and fv.valid]
    assert deep
    t = deep[-1].targets[0]
    assert t.semi_major_mm == pytest.approx(t.semi_major_px * 0.2, rel=1e-6)
    assert StatusFlags.CALIBRATION_LOADED in deep[-1].flags
    assert StatusFlags.CALIBRATION_LOADED not in col.fvs[marks[0]].flags
    with_desired = [fv for fv in col.fvs if fv.desired]
    assert with_desired[-1].desired == {0: {"cx_mm": 20.0, "area_mm2": 50.0}}
    assert any("released all targets" in r.message for r in caplog.records)


def test_release_without_auto_acquisition_leaves_no_target() -> None:
    s = settings(source={"phantom": {"sequence": "lateral"}}, loop={"auto_acquire": False})
    svc, col = service(s)
    sent = []

    def done() -> bool:
        if not sent and col.fvs and svc._last_frame is not None:
            truth = svc._last_frame.truth[0]
            svc.commands.submit(cmd.AcquireSeed(truth.cx_px, truth.cy_px))
            sent.append("seed")
        elif sent == ["seed"] and col.fvs[-1].valid:
            svc.commands.submit(cmd.Release(0))
            sent.append("release")
            return False
        return len(sent) == 2 and len(col.fvs) > 20 and not col.fvs[-1].targets

    run_until(svc, done, 10.0)
    assert sent == ["seed", "release"]
    assert not col.fvs[-1].targets and not col.fvs[-1].valid
    assert StatusFlags.TARGET_ACQUIRED not in col.fvs[-1].flags


def test_a_bad_frame_is_reported_not_valid_and_the_loop_goes_on(tmp_path: Path) -> None:
    path, _ = pymust("sample01_irregular")
    folder = tmp_path / "frames"
    folder.mkdir()
    cap = cv2.VideoCapture(str(path))
    for i in range(12):
        ok, img = cap.read()
        assert ok
        cv2.imwrite(str(folder / f"frame_{i:04d}.png"), img[:, :, 0])
    cap.release()
    (folder / "frame_0008.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not a picture")
    # however loaded the machine: every frame reaches the loop (lossless), with an ample
    # budget, and the folder loops so that the last frame is not the one the source ends on
    # (that one is not valid: "source ended"); the run stops at the last frame of the 1st pass
    s = settings(source={"kind": "video", "video": {"path": str(folder), "realtime": False,
                                                    "loop": True}},
                 loop={"fps": 5.0, "budget_ms": 190.0})
    svc, col = service(s, outputs=[Failing()])
    run_until(svc, lambda: len(col.frames) >= 11, 60.0)
    frames = frame_vectors(col)
    bad = [fv for fv in frames if fv.error_code == ErrorCode.BAD_FRAME]
    assert [fv.seq for fv in bad] == [8]
    assert not bad[0].valid and StatusFlags.ERROR in bad[0].flags
    after = [fv for fv in frames if fv.seq > 8]
    assert after and all(fv.valid for fv in after)
    # the failing output did not stop the collector; it is reported as an output failure
    assert after[-1].error_code == ErrorCode.OUTPUT_FAILED
    assert 8 not in {col.frames[h].seq for h in col.frames}  # bad frames are not shown


# --------------------------------------------------------------------------- reload
def test_reload_good_and_bad_files(tmp_path: Path, caplog) -> None:
    cfg = tmp_path / "sonotrack.toml"
    base = (
        '[source.phantom]\nsequence = "lateral"\n[feature_log]\nenabled = false\n'
        '[calibration.profiles.default]\n[calibration.profiles.deep]\n'
        'sx_mm_per_px = 0.25\nsy_mm_per_px = 0.25\n'
    )
    cfg.write_text(base)
    from daemon.config import load_settings

    svc = Service(load_settings(cfg), config_path=cfg, outputs=[col := Collector()])
    svc.start()
    try:
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and not (col.fvs and col.fvs[-1].valid):
            svc.tick()
        cfg.write_text(base + "[loop]\nfps = -3\n")
        with caplog.at_level(logging.ERROR):
            assert svc.reload() is False
        refused = [r for r in caplog.records if "reload refused" in r.message]
        assert len(refused) == 1 and "loop.fps" in refused[0].message
        for _ in range(3):
            svc.tick()
        assert col.fvs[-1].error_code == ErrorCode.CONFIG_RELOAD_FAILED
        assert svc.settings.loop.fps == 25.0 and col.fvs[-1].profile == "default"
        cfg.write_text('[calibration]\nactive = "deep"\n' + base)
        assert svc.reload() is True
        n_before = len(col.fvs)
        t_end = time.monotonic() + 5
        while (time.monotonic() < t_end and not col.fvs[-1].valid) or len(col.fvs) == n_before:
            svc.tick()
        fv = col.fvs[-1]
        # the refused reload's code is gone; a loaded machine may be missing deadlines
        assert fv.valid and fv.profile == "deep"
        assert fv.error_code in (ErrorCode.NONE, ErrorCode.DEADLINE), fv.error_code
        t = fv.targets[0]
        assert t.semi_minor_mm == pytest.approx(t.semi_minor_px * 0.25, rel=1e-6)
        assert svc.settings.calibration.active == "deep"
    finally:
        svc.close()


# --------------------------------------------------------------------------- building
def test_source_and_output_builders(tmp_path: Path, caplog, monkeypatch) -> None:
    src, opts = build_source(settings(source={"phantom": {"realtime": False}}))
    assert isinstance(src, PhantomSource) and opts["lossless"] is True
    with pytest.raises(ConfigError, match=r"source\.video\.path = .*nope.*no such file"):
        build_source(settings(source={"kind": "video", "video": {"path": str(tmp_path / "nope")}}))
    with pytest.raises(ConfigError, match=r"source\.phantom\.sequence = 'spiral'"):
        build_source(settings(source={"phantom": {"sequence": "spiral"}}))
    video, _ = build_source(settings(source={"kind": "video", "video": {"path": str(tmp_path)}}))
    assert isinstance(video, VideoSource)
    off = settings(modbus={"tcp": {"enabled": False}}, http={"enabled": False})
    assert build_outputs(off) == []
    # a driver module that does not exist is skipped with one warning ...
    with caplog.at_level(logging.WARNING, "daemon.outputs"):
        assert _load("daemon.drivers.no_such_driver", "Thing") is None
    assert len(caplog.records) == 1 and "no_such_driver" in caplog.records[0].message
    # ... but a driver that exists and fails to import something else is a bug that shows
    pkg = tmp_path / "fakepkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "broken.py").write_text("import a_dependency_that_is_missing\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ModuleNotFoundError, match="a_dependency_that_is_missing"):
        _load("fakepkg.broken", "Thing")


def test_a_video_played_as_fast_as_possible_is_lossless(tmp_path: Path) -> None:
    """No clock of its own: the capture thread waits for the loop instead of dropping."""
    path, truth = pymust("sample02_two_targets")
    copy = tmp_path / "clip.avi"
    shutil.copy(path, copy)
    s = settings(source={"kind": "video", "video": {"path": str(copy), "realtime": False}},
                 loop={"fps": 5.0, "budget_ms": 190.0})  # an ample budget, whatever the load
    src, opts = build_source(s)
    assert opts["lossless"] is True
    svc, col = service(s)
    run_until(svc, lambda: svc.capture.state == "source ended" and len(col.frames)
              >= truth["n_frames"], 60.0)
    # as fast as possible but lossless: every frame of the file reaches the loop, in order
    seqs = [col.frames[h].seq for h in sorted(col.frames)]
    assert seqs == list(range(truth["n_frames"]))
    assert svc.dropped_frames == 0
    assert sum(fv.valid for fv in col.fvs) >= truth["n_frames"] - 6
