"""``sonotrackd run`` with ``source.kind = "v4l2"`` on the emulated grabber (tests/v4l2emu).

The real daemon, OpenCV's real V4L2 backend, the emulator's buffers: it tracks the video that
``replay`` tracks from the files, and the grabber's failures (unplug and replug, a stall,
corrupt MJPG buffers) come out as the README says. Every frame's capture time in the feature
log is the emulator's buffer timestamp, which also names the source frame it carried.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import START_TIMEOUT_S, DaemonProcess
from v4l2emu import DEVICE, EmulatedGrabber, library, sysfs_tree, unplug_node

from daemon.drivers.phantom import render
from daemon.features import ErrorCode, StatusFlags

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[1]
#: run against replay, frames valid in both: centroid within this (px), area within AREA_REL
CENTROID_TOL_PX = 1.0
AREA_REL = 0.03
#: back-off of the tests' configurations (s): a replugged grabber is back within the longest
BACKOFF_MAX_S = 1.0

if library() is None:
    pytest.skip("no C compiler to build the emulated V4L2 device (.ci/run installs gcc)",
                allow_module_level=True)


def video(still: int = 30, moving: int = 70) -> np.ndarray:
    """The phantom's lateral sequence after ``still`` copies of its first frame (a target at
    rest while the daemon acquires it, as an operator would start)."""
    first = render("lateral", 0, seed=1)[0]
    return np.stack([first] * still + [render("lateral", i, seed=1)[0] for i in range(moving)])


def start(tmp: Path, g: EmulatedGrabber, v4l2: str = "", extra: str = "") -> DaemonProcess:
    cfg = tmp / "sonotrack.toml"
    cfg.write_text(
        f'[source]\nkind = "v4l2"\n[source.v4l2]\ndevice = "{g.device}"\n'
        f"reopen_backoff_min_s = 0.2\nreopen_backoff_max_s = {BACKOFF_MAX_S}\n{v4l2}\n"
        f'[feature_log]\ndirectory = "{tmp / "features"}"\nflush = "every_frame"\n'
        "[modbus.tcp]\nport = 0\n[http]\nport = 0\n" + extra)
    return DaemonProcess(cfg, env=g.env, new_session=True)


def vectors(tmp: Path) -> list[dict]:
    path = tmp / "features" / "features.jsonl"
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            d = json.loads(line)
        except json.JSONDecodeError:  # the line being written
            continue
        if "seq" in d:
            out.append(d)
    return out


def valid_after(tmp: Path, t_s: float) -> dict | None:
    return next((v for v in vectors(tmp) if v["flags"] & StatusFlags.FEATURES_VALID
                 and v["t_capture_s"] > t_s), None)


def errors(d: DaemonProcess) -> list[str]:
    return [ln for ln in d.lines if " ERROR " in ln]


def test_run_on_the_grabber_tracks_what_replay_tracks_from_the_files(tmp_path: Path) -> None:
    frames = video()
    g = EmulatedGrabber(tmp_path / "emu", frames)
    with start(tmp_path, g) as d:
        d.wait_until(lambda: any(int(e.fields["src"]) >= len(frames) for e in g.events("frame")),
                     START_TIMEOUT_S + 30, "the grabber to have sent the whole video")
        assert d.stop() == 0
    assert d.count(f"{DEVICE}: open, YUYV 640x480 at 25 fps") == 1 and not errors(d)
    folder = tmp_path / "png"
    folder.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"f{i:03d}.png"), f)
    out = tmp_path / "replay.jsonl"
    r = subprocess.run([sys.executable, "-m", "daemon", "replay", str(folder), "--out", str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    replayed = {x["frame"]: x for x in map(json.loads, out.read_text().splitlines())}

    src_of = g.source_of()
    live = [v for v in vectors(tmp_path) if not v.get("heartbeat_only")]
    # the capture time of every frame is its buffer's timestamp, which names its source frame
    matched = [(src_of[round(v["t_capture_s"] * 1e6)], v) for v in live]
    pairs = [(replayed[k], v["targets"][0]) for k, v in matched
             if k in replayed and v["targets"]]
    both = [(a, b) for a, b in pairs if a["valid"] and b["valid"]]
    assert len(both) >= 0.7 * len(pairs) and len(both) >= 40, (len(both), len(pairs))
    dcx = np.array([b["cx_px"] - a["cx_px"] for a, b in both])
    dcy = np.array([b["cy_px"] - a["cy_px"] for a, b in both])
    darea = np.array([b["area_px"] / a["area_px"] - 1 for a, b in both])
    assert np.abs(dcx).max() <= CENTROID_TOL_PX and np.abs(dcy).max() <= CENTROID_TOL_PX
    assert np.abs(darea).max() <= AREA_REL
    assert np.median(np.abs(dcx)) < 0.1 and np.median(np.abs(dcy)) < 0.1
    # the moving part was tracked, not only the still start
    assert max(b["cx_px"] for _, b in both) - min(b["cx_px"] for _, b in both) > 40


def test_unplug_is_one_error_lost_at_once_and_a_replug_resumes(tmp_path: Path) -> None:
    g = EmulatedGrabber(tmp_path / "emu", video(still=100, moving=0), sizes="720x576")
    with start(tmp_path, g) as d:  # asks 640x480: a PAL-only grabber gives 720x576
        d.wait_until(lambda: valid_after(tmp_path, 0.0), START_TIMEOUT_S, "a valid target")
        before = len(errors(d))
        t_unplug = time.monotonic()
        g.unplug()
        lost = d.wait_for_line("source lost:", 30.0)
        assert f"{DEVICE}: capture failed (device error or unplugged)" in lost.string
        d.wait_for_line(re.compile(r"still lost: .*the device is gone \(ENODEV"), 30.0)

        def lost_vector() -> dict | None:
            return next((v for v in vectors(tmp_path) if v["t_publish_s"] > t_unplug
                         and v["error_code"] == ErrorCode.SOURCE_LOST), None)

        first_lost = d.wait_until(lost_vector, 30.0, "a SOURCE_LOST vector")
        assert not first_lost["flags"] & StatusFlags.FEATURES_VALID
        assert not first_lost["flags"] & StatusFlags.SOURCE_OK
        t_replug = time.monotonic()
        g.replug()
        back = d.wait_until(lambda: valid_after(tmp_path, t_replug), 30.0,
                            "valid tracking after the replug")
        d.wait_for_line("source back after", 10.0)
        assert d.stop() == 0
    # one ERROR line for the whole outage; the negotiation said once over both opens
    assert len(errors(d)) - before == 1, errors(d)
    assert d.count("asked for YUYV 640x480 at 25 fps, device negotiated YUYV 720x576 at 25 "
                   "fps") == 1
    assert len(g.lines("streamon ")) == 2
    # nothing valid between the loss and the first frame after the replug
    gap = [v for v in vectors(tmp_path) if first_lost["t_publish_s"] <= v["t_publish_s"]
           and v["t_capture_s"] < t_replug]
    assert gap and not any(v["flags"] & StatusFlags.FEATURES_VALID for v in gap)
    # the first reopen after the replug came within the longest back-off
    assert back["t_capture_s"] - t_replug <= BACKOFF_MAX_S + 1.0 + 10.0  # + start of stream


def test_a_stall_turns_the_outputs_not_valid_within_the_expiry(tmp_path: Path) -> None:
    g = EmulatedGrabber(tmp_path / "emu", video(still=100, moving=0))
    with start(tmp_path, g) as d:
        d.wait_until(lambda: valid_after(tmp_path, 0.0), START_TIMEOUT_S, "a valid target")
        t_stall = time.monotonic()
        g.stall(1500)

        def stale() -> dict | None:
            return next((v for v in vectors(tmp_path) if v["t_publish_s"] > t_stall
                         and v["flags"] & StatusFlags.DATA_STALE), None)

        first_stale = d.wait_until(stale, 30.0, "a stale vector")
        assert not first_stale["flags"] & StatusFlags.FEATURES_VALID
        d.wait_until(lambda: valid_after(tmp_path, t_stall + 1.5), 30.0,
                     "valid tracking after the stall")
        assert d.stop() == 0
    # no vector is published valid past its expiry (the last frame's capture + stale_after)
    late = [v for v in vectors(tmp_path) if v["flags"] & StatusFlags.FEATURES_VALID
            and v["t_publish_s"] > v["t_expiry_s"]]
    assert not late, late[:2]
    assert g.lines("stall 1500 ms")


def test_corrupt_mjpg_buffers_are_bad_frames_not_a_crash(tmp_path: Path) -> None:
    frames = video(still=20, moving=0)
    jpegs = [cv2.imencode(".jpg", frames[0], [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()]
    g = EmulatedGrabber(tmp_path / "emu", frames, mjpeg=jpegs, formats="MJPG")
    with start(tmp_path, g, v4l2='fourcc = "MJPG"') as d:
        d.wait_until(lambda: valid_after(tmp_path, 0.0), START_TIMEOUT_S, "a valid target")
        t_bad = time.monotonic()
        g.corrupt(3)

        def bad() -> dict | None:
            return next((v for v in vectors(tmp_path) if v["t_publish_s"] > t_bad
                         and v["error_code"] == ErrorCode.BAD_FRAME), None)

        first_bad = d.wait_until(bad, 30.0, "a BAD_FRAME vector")
        assert not first_bad["flags"] & StatusFlags.FEATURES_VALID
        d.wait_for_line(re.compile(r"frame \d+ not valid: MJPG buffer of \d+ bytes"), 10.0)
        d.wait_until(lambda: valid_after(tmp_path, first_bad["t_capture_s"]), 30.0,
                     "valid tracking after the bad frames")
        assert d.stop() == 0
    assert not errors(d)  # the device was never lost


def test_a_grabber_by_usb_id_that_comes_back_under_another_node(tmp_path: Path) -> None:
    """udev removes the node on unplug; the replugged grabber gets /dev/video43: the daemon
    finds it again by its USB id (sysfs) and resumes, still with one ERROR line."""
    other = "/dev/video43"
    g = EmulatedGrabber(tmp_path / "emu", video(still=100, moving=0), aliases=(other,))
    sysfs = sysfs_tree(tmp_path / "sys")
    g.env["SONOTRACK_SYSFS_ROOT"] = str(sysfs)
    with start(tmp_path, g, v4l2='usb_id = "1b71:3002"') as d:
        d.wait_until(lambda: valid_after(tmp_path, 0.0), START_TIMEOUT_S, "a valid target")
        before = len(errors(d))
        unplug_node(sysfs)
        g.unplug()
        d.wait_for_line("source lost:", 30.0)
        d.wait_for_line("still lost: USB grabber 1b71:3002: no video node found", 30.0)
        t_replug = time.monotonic()
        sysfs_tree(sysfs, "video43")
        g.replug()
        d.wait_until(lambda: valid_after(tmp_path, t_replug), 30.0,
                     "valid tracking after the replug")
        assert d.stop() == 0
    assert len(errors(d)) - before == 1, errors(d)
    assert d.count(f"{DEVICE}: open, YUYV 640x480 at 25 fps") == 1
    assert d.count(f"{other}: open, YUYV 640x480 at 25 fps") == 1  # the new node is said
