"""The grabber path through OpenCV's real V4L2 backend, on the emulated device (tests/v4l2emu).

Each test runs ``V4l2Source`` (or a CLI command) in a child process with the emulator
preloaded; the emulator's event log says which source frame and timestamp each buffer had,
so the frames read are checked pixel by pixel against what the "grabber" sent.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from v4l2emu import DEVICE, EmulatedGrabber, library, sysfs_tree

from daemon.drivers.phantom import render

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[1]
PROBE = Path(__file__).with_name("v4l2emu") / "probe.py"

if library() is None:
    pytest.skip("no C compiler to build the emulated V4L2 device (.ci/run installs gcc)",
                allow_module_level=True)


def phantom_frames(n: int = 12) -> np.ndarray:
    return np.stack([render("lateral", i, seed=1)[0] for i in range(n)])


def child_env(g: EmulatedGrabber, **extra: str) -> dict[str, str]:
    env = {**os.environ, **g.env, "PYTHONPATH": str(REPO), "OPENCV_NUM_THREADS": "1", **extra}
    env.pop("NOTIFY_SOCKET", None)
    return env


def probe(g: EmulatedGrabber, tmp: Path, frames: int, **cfg: object) -> dict[str, np.ndarray]:
    out = tmp / "probe.npz"
    r = subprocess.run([sys.executable, str(PROBE), json.dumps({"device": g.device, **cfg}),
                        str(frames), str(out)], env=child_env(g), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    return dict(np.load(out))


def sources_of(g: EmulatedGrabber, t_capture: np.ndarray) -> list[int]:
    """The emulator's source frame of each buffer, found by its timestamp (µs)."""
    by_ts = g.source_of()
    return [by_ts[int(round(t * 1e6))] for t in t_capture]


@pytest.mark.parametrize("fourcc", ["YUYV", "GREY"])
def test_raw_formats_give_the_sent_frames_exactly(tmp_path: Path, fourcc: str) -> None:
    src = phantom_frames()
    g = EmulatedGrabber(tmp_path, src)
    d = probe(g, tmp_path, 6, fourcc=fourcc)
    assert list(d["negotiated"]) == [fourcc, "640", "480", "25.0"]
    assert [ln for ln in d["log"]] == [f"INFO {DEVICE}: open, {fourcc} 640x480 at 25 fps"]
    # a driver that grants exactly what is asked: two buffers (OpenCV's waitAny needs two)
    assert g.lines("reqbufs ")[-1] == "reqbufs 2"
    for img, k in zip(d["images"], sources_of(g, d["t_capture"]), strict=True):
        assert np.array_equal(img, src[k % len(src)])
    # capture time = the buffer's timestamp, before the read; seq counts frame periods
    assert np.all(d["t_capture"] <= d["t_read"])
    assert np.array_equal(np.diff(d["seq"]), np.round(np.diff(d["t_capture"]) * 25))


def test_mjpeg_frames_decode_and_bad_buffers_are_bad_frames(tmp_path: Path) -> None:
    src = phantom_frames(6)
    jpegs = [cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes() for f in src]
    g = EmulatedGrabber(tmp_path, src, mjpeg=jpegs)
    g.corrupt(3)  # the first buffers: OpenCV drops the very first one itself
    d = probe(g, tmp_path, 8, fourcc="MJPG")
    assert d["negotiated"][0] == "MJPG"
    produced = g.produced()
    kinds = ["corrupt" if "corrupt" in produced[int(round(t * 1e6))].fields else "ok"
             for t in d["t_capture"]]
    assert kinds.count("corrupt") >= 1
    for img, bad, kind, k in zip(d["images"], d["bad"], kinds, sources_of(g, d["t_capture"]),
                                 strict=True):
        if kind == "corrupt":
            assert "MJPG" in bad and "corrupt" in bad
        else:
            assert bad == ""
            assert np.abs(img.astype(int) - src[k % len(src)]).mean() < 2.0
    g.cut(2)
    d = probe(g, tmp_path, 6, fourcc="MJPG")
    assert any("no JPEG end marker (cut short)" in b for b in d["bad"])


def test_timestamps_off_the_monotonic_clock_fall_back_to_the_read_time(tmp_path: Path) -> None:
    g = EmulatedGrabber(tmp_path, phantom_frames(), realtime_stamps=True)
    d = probe(g, tmp_path, 5)
    said = [ln for ln in d["log"] if "is not on the monotonic clock" in ln]
    assert len(said) == 1 and said[0].startswith(f"WARNING {DEVICE}: buffer timestamp")
    assert np.all(d["t_capture"] <= d["t_read"]) and np.all(d["t_read"] - d["t_capture"] < 1.0)
    assert np.all(np.diff(d["seq"]) >= 1)


def test_short_raw_buffers_do_not_break_the_stream(tmp_path: Path) -> None:
    """OpenCV hands a YUYV buffer of the full size whatever ``bytesused`` says (the tail is
    the previous frame's): not detectable here, but the stream goes on."""
    g = EmulatedGrabber(tmp_path, phantom_frames())
    g.cut(3)
    d = probe(g, tmp_path, 6)
    assert len(d["images"]) == 6 and all(b == "" for b in d["bad"])
    assert len(g.lines("frame ")) >= 6 and any("short" in ln for ln in g.lines("frame "))


def test_a_refused_size_and_rate_is_negotiated_and_said_once(tmp_path: Path) -> None:
    src = phantom_frames()
    g = EmulatedGrabber(tmp_path, src, sizes="720x576")  # a PAL-only grabber (usbtv)
    d = probe(g, tmp_path, 4, width=640, height=480, fps=30)
    assert list(d["negotiated"]) == ["YUYV", "720", "576", "25.0"]
    assert list(d["log"]) == [f"WARNING {DEVICE}: asked for YUYV 640x480 at 30 fps, device "
                              "negotiated YUYV 720x576 at 25 fps"]
    assert g.lines("s_fmt asked YUYV 640x480 got YUYV 720x576")
    assert d["images"].shape == (4, 576, 720)


def interlaced_source(lines: int = 576) -> np.ndarray:
    """Fields that differ: a bright bar that moves 40 px between successive fields."""
    frames = np.full((8, lines, 720), 30, np.uint8)
    for i in range(8):
        frames[i, 200:380, 100 + 40 * i:180 + 40 * i] = 220
    return frames


@pytest.mark.parametrize("method", ["none", "bob", "linear"])
def test_interlaced_frames_go_through_the_deinterlace_setting(tmp_path: Path,
                                                             method: str) -> None:
    src = interlaced_source()
    g = EmulatedGrabber(tmp_path, src, sizes="720x576")
    d = probe(g, tmp_path, 3, width=720, height=576, deinterlace=method)
    for img, k in zip(d["images"], sources_of(g, d["t_capture"]), strict=True):
        first, second = src[k % 8], src[(k + 1) % 8]  # 576 lines: top field first
        top = first[0::2]
        if method == "none":  # the comb: odd lines from the later field
            assert np.array_equal(img[0::2], top) and np.array_equal(img[1::2], second[1::2])
        elif method == "bob":
            assert np.array_equal(img[0::2], top) and np.array_equal(img[1::2], top)
        else:
            below = np.concatenate([top[1:], top[-1:]]).astype(int)
            assert np.array_equal(img[1::2], (top.astype(int) + below + 1) // 2)
            assert np.array_equal(img[0::2], top)


def test_ntsc_frames_send_the_bottom_field_first(tmp_path: Path) -> None:
    src = interlaced_source(480)
    g = EmulatedGrabber(tmp_path, src, sizes="720x480")
    d = probe(g, tmp_path, 2, width=720, height=480)
    assert list(d["negotiated"][:3]) == ["YUYV", "720", "480"]
    assert float(d["negotiated"][3]) == pytest.approx(30000 / 1001)
    assert list(d["log"]) == [f"WARNING {DEVICE}: asked for YUYV 720x480 at 25 fps, device "
                              "negotiated YUYV 720x480 at 29.97 fps"]
    for img, k in zip(d["images"], sources_of(g, d["t_capture"]), strict=True):
        assert np.array_equal(img[1::2], src[k % 8][1::2])  # earlier field: bottom
        assert np.array_equal(img[0::2], src[(k + 1) % 8][0::2])


def test_devices_lists_the_emulated_grabber_with_its_formats(tmp_path: Path) -> None:
    g = EmulatedGrabber(tmp_path / "emu", phantom_frames(2), sizes="720x576,720x480")
    cfg = tmp_path / "c.toml"
    cfg.write_text('[source]\nkind = "v4l2"\n[source.v4l2]\nusb_id = "1b71:3002"\n')
    env = child_env(g, SONOTRACK_SYSFS_ROOT=str(sysfs_tree(tmp_path / "sys")))
    r = subprocess.run([sys.executable, "-m", "daemon", "devices", "--config", str(cfg)],
                       env=env, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == f"* {DEVICE}  usbtv  [usb 1-2, USB 1b71:3002]"
    assert lines[1] == "    driver usbtv, card 'usbtv', bus usb-0000:00:14.0-2"
    assert lines[2] == "    YUYV (YUYV 4:2:2): 720x576 (25 fps), 720x480 (29.97 fps)"
    assert lines[3] == "    GREY (8-bit Greyscale): 720x576 (25 fps), 720x480 (29.97 fps)"
    assert lines[-1] == "configured grabber: 1b71:3002 (in use); marked *"


def test_read_io_gives_one_frame_per_call(tmp_path: Path) -> None:
    """The read() method of V4L2 (no buffers): each call one frame of the current format."""
    src = phantom_frames(4)
    g = EmulatedGrabber(tmp_path, src, formats="GREY")
    code = (f"import os, numpy as np; fd = os.open({g.device!r}, os.O_RDWR); "
            "a = [np.frombuffer(os.read(fd, 640 * 480), np.uint8) for _ in range(2)]; "
            f"os.close(fd); np.save({str(tmp_path / 'r.npy')!r}, np.stack(a))")
    r = subprocess.run([sys.executable, "-c", code], env=child_env(g), capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    got = np.load(tmp_path / "r.npy").reshape(2, 480, 640)
    assert np.array_equal(got[0], src[0]) and np.array_equal(got[1], src[1])


def test_calibrate_grabs_from_the_emulated_grabber(tmp_path: Path) -> None:
    from tools.nwire_phantom import PhantomSpec
    from tools.nwire_phantom import render as render_nwire

    frames = np.stack([render_nwire(PhantomSpec(sx_mm_per_px=0.24, seed=s)).image
                       for s in range(4)])
    g = EmulatedGrabber(tmp_path / "emu", frames)
    sysfs = sysfs_tree(tmp_path / "sys")
    cfg = tmp_path / "c.toml"
    cfg.write_text('[source]\nkind = "v4l2"\n[source.v4l2]\nusb_id = "1b71:3002"\n')
    r = subprocess.run([sys.executable, "-m", "daemon", "calibrate", "--pattern", "horizontal",
                        "--profile", "d75", "--config", str(cfg), "--frames", "4",
                        "--dry-run", "--json"], env=child_env(g, SONOTRACK_SYSFS_ROOT=str(sysfs)),
                       cwd=REPO, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["frames"] == 4 and out["per_frame"][0]["label"] == "v4l2:1b71:3002 frame 0"
    assert out["sx_mm_per_px"] == pytest.approx(0.24, rel=0.01)  # the phantom's truth
    assert len(g.lines("dqbuf ")) >= 4  # the frames came through the device
