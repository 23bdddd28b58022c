"""V4L2 grabber: failure paths through the real OpenCV and kernel, raw-buffer luma, USB look-up.

No grabber exists on a test machine: opening goes through OpenCV's real V4L2 backend up to the
missing device, then through the capture thread's retry/back-off path. The sysfs mapping is
checked on a directory tree shaped like the kernel's (links from the video node into a USB
device), and the USB side through the real pyusb/libusb.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import wait_until

from daemon.capture import CaptureThread, LatestFrameSlot, SourceState
from daemon.config import Settings, settings_from_dict
from daemon.drivers.usb import find_usb_device, find_video_node, list_video_nodes, parse_usb_id
from daemon.drivers.v4l2 import (
    KNOWN_FOURCCS,
    V4l2Source,
    V4l2SourceConfig,
    deinterlace,
    describe,
    jpeg_problem,
    luma_from_raw,
    query_device,
)
from daemon.errors import SourceError

REPO = Path(__file__).resolve().parents[1]
ABSENT = "/dev/video99"


def test_opening_a_missing_device_is_one_clear_error() -> None:
    assert not os.path.exists(ABSENT)
    src = V4l2Source(V4l2SourceConfig(device=ABSENT))
    with pytest.raises(SourceError) as ei:
        src.open()
    assert str(ei.value) == f"{ABSENT}: cannot open V4L2 device: no such device node"
    assert src.failed_opens == 1
    with pytest.raises(SourceError, match="not open"):
        src.read(0.1)


@pytest.mark.parametrize(
    ("path", "why"),
    [("/dev/null", "could not open it"), ("/etc/hostname", "not a character device")],
)
def test_opening_something_that_is_not_a_grabber(path: str, why: str) -> None:
    if not os.path.exists(path):
        pytest.skip(f"{path} absent")
    with pytest.raises(SourceError, match=why):
        V4l2Source(V4l2SourceConfig(device=path)).open()


def test_missing_device_goes_through_retry_with_back_off(caplog) -> None:
    cfg = V4l2SourceConfig(device=ABSENT, reopen_backoff_min_s=0.02, reopen_backoff_max_s=0.08)
    slot = LatestFrameSlot()
    cap = CaptureThread(V4l2Source(cfg), slot, backoff_min_s=cfg.reopen_backoff_min_s,
                        backoff_max_s=cfg.reopen_backoff_max_s)
    with caplog.at_level(logging.DEBUG):
        t0 = time.monotonic()
        cap.start()
        wait_until(lambda: cap.open_failures >= 5, 20.0, 0.01, "five failed opens")
        elapsed_s = time.monotonic() - t0
        assert cap.stop(1.0)
    assert cap.open_failures >= 5 and cap.state == SourceState.LOST
    assert "no such device node" in cap.error
    # back-off: five failures need at least 0.02 + 0.04 + 0.08 + 0.08 s of waiting
    assert elapsed_s >= 0.2
    errors = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(errors) == 1, [r.message for r in errors]
    assert errors[0].message.startswith(f"source lost: {ABSENT}: cannot open V4L2 device")
    assert slot.take(0.01) is None


def test_usb_id_with_no_such_grabber_fails_clearly_and_tries_the_reset(caplog) -> None:
    cfg = V4l2SourceConfig(usb_id="1b71:3002", usb_reset_after=2)
    src = V4l2Source(cfg, sysfs_root="/nonexistent-sysfs")
    with caplog.at_level(logging.WARNING):
        for _ in range(2):
            with pytest.raises(SourceError, match="USB grabber 1b71:3002: no video node found"):
                src.open()
    # after the second failure the driver asked pyusb for the device to reset it
    resets = [r.message for r in caplog.records if "after 2 failed opens" in r.message]
    assert len(resets) == 1 and "1b71:3002" in resets[0]


# --------------------------------------------------------------------------- raw buffers
@pytest.fixture
def gray() -> np.ndarray:
    return np.random.default_rng(5).integers(0, 256, (48, 64), dtype=np.uint8)


def test_luma_of_packed_422_buffers_matches_opencv(gray: np.ndarray) -> None:
    h, w = gray.shape
    chroma = np.random.default_rng(6).integers(0, 256, (h, w), dtype=np.uint8)
    yuyv = np.dstack([gray, chroma])
    uyvy = np.dstack([chroma, gray])
    got = luma_from_raw(yuyv.reshape(1, -1), "YUYV", w, h)  # as OpenCV hands raw buffers
    assert np.array_equal(got, cv2.cvtColor(yuyv, cv2.COLOR_YUV2GRAY_YUY2))
    assert np.array_equal(got, gray)
    got = luma_from_raw(uyvy, "UYVY", w, h)
    assert np.array_equal(got, cv2.cvtColor(uyvy, cv2.COLOR_YUV2GRAY_UYVY))


def test_luma_of_planar_grey_mjpg_and_bgr(gray: np.ndarray) -> None:
    h, w = gray.shape
    nv12 = np.concatenate([gray.reshape(-1), np.full(h * w // 2, 128, np.uint8)])
    assert np.array_equal(luma_from_raw(nv12, "NV12", w, h),
                          cv2.cvtColor(nv12.reshape(h * 3 // 2, w), cv2.COLOR_YUV2GRAY_NV12))
    assert np.array_equal(luma_from_raw(gray.reshape(-1), "GREY", w, h), gray)
    ok, jpg = cv2.imencode(".jpg", gray, [cv2.IMWRITE_JPEG_QUALITY, 100])
    assert ok
    dec = luma_from_raw(jpg, "MJPG", w, h)
    assert dec.shape == (h, w) and np.abs(dec.astype(int) - gray).max() <= 3
    bgr = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    assert np.array_equal(luma_from_raw(bgr, "YUYV", w, h), gray)


def test_a_buffer_of_the_wrong_size_names_format_and_size(gray: np.ndarray) -> None:
    with pytest.raises(SourceError, match=r"format YUYV 720x576, 6144 bytes"):
        luma_from_raw(np.dstack([gray, gray]).reshape(-1), "YUYV", 720, 576)
    with pytest.raises(SourceError, match="MJPG frame of 100 bytes"):
        luma_from_raw(np.zeros(100, np.uint8), "MJPG", 64, 48)


# --------------------------------------------------------------------------- device queries
def test_query_device_through_the_kernel() -> None:
    with pytest.raises(SourceError, match=f"{ABSENT}: cannot open: No such file"):
        query_device(ABSENT)
    with pytest.raises(SourceError, match=r"/dev/null: not a V4L2 device"):
        query_device("/dev/null")


def make_sysfs(root: Path) -> Path:
    """A sysfs-shaped tree: one USB grabber (two nodes), one PCI capture card."""
    usb = root / "devices" / "pci0000:00" / "0000:00:14.0" / "usb1" / "1-2"
    intf = usb / "1-2:1.0"
    intf.mkdir(parents=True)
    (usb / "idVendor").write_text("1b71\n")
    (usb / "idProduct").write_text("3002\n")
    pci = root / "devices" / "pci0000:00" / "0000:03:00.0"
    pci.mkdir(parents=True)
    cls = root / "class" / "video4linux"
    cls.mkdir(parents=True)
    for n, dev, idx, name in ((3, intf, 1, "usbtv"), (2, intf, 0, "usbtv"), (0, pci, 0, "bttv")):
        node = cls / f"video{n}"
        node.mkdir()
        (node / "name").write_text(name + "\n")
        (node / "index").write_text(f"{idx}\n")
        (node / "device").symlink_to(dev)
    return root


def test_usb_id_maps_to_its_capture_node(tmp_path: Path) -> None:
    root = make_sysfs(tmp_path)
    nodes = list_video_nodes(root)
    assert [n.device for n in nodes] == ["/dev/video0", "/dev/video2", "/dev/video3"]
    assert nodes[1].usb_id == "1b71:3002" and nodes[1].bus == "usb 1-2"
    assert nodes[0].usb_id is None
    assert find_video_node("1B71:3002", root) == "/dev/video2"  # index 0, not the VBI node
    with pytest.raises(SourceError, match="05e1:0408: no video node found"):
        find_video_node("05e1:0408", root)
    assert list_video_nodes(tmp_path / "none") == []


def test_usb_ids_and_pyusb_lookup() -> None:
    assert parse_usb_id("1b71:3002") == (0x1B71, 0x3002)
    with pytest.raises(SourceError, match="USB id '1b71-3002': expected vendor:product"):
        parse_usb_id("1b71-3002")
    with pytest.raises(SourceError, match=r"USB 1b71:3002: no such device on any USB bus"):
        find_usb_device("1b71:3002")


def test_devices_report_marks_the_configured_grabber(tmp_path: Path) -> None:
    nodes = list_video_nodes(make_sysfs(tmp_path))
    s = settings_from_dict({"source": {"kind": "v4l2", "v4l2": {"usb_id": "1b71:3002"}}})
    text = describe(nodes, s)  # the real ioctls: the nodes do not exist on this machine
    assert text[0].startswith("  /dev/video0  bttv")
    assert text[2].startswith("* /dev/video2  usbtv  [usb 1-2, USB 1b71:3002]")
    assert "cannot query: /dev/video2: cannot open" in text[3]
    assert not text[4].startswith("*")
    assert text[-1] == "configured grabber: 1b71:3002 (in use); marked *"


def test_devices_on_a_machine_without_any() -> None:
    lines = describe([], Settings())
    assert lines[0].startswith("no V4L2 capture devices found on this machine")
    assert lines[-1] == ("configured grabber: /dev/video0 (not in use: source.kind = "
                         "'phantom'); not present")
    if list_video_nodes():
        pytest.skip("this machine has V4L2 devices")
    out = subprocess.run(
        [sys.executable, "-m", "daemon", "devices"], cwd=REPO, capture_output=True, text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("no V4L2 capture devices found on this machine")


# --------------------------------------------------------------------------- settings, fields
@pytest.mark.parametrize(("v4l2", "says"), [
    ({"fourcc": "H264"}, "source.v4l2.fourcc = 'H264': 'H264' is not a pixel format"),
    ({"width": 99999}, "source.v4l2.width = 99999: Input should be less than or equal to 8192"),
    ({"height": 8}, "source.v4l2.height = 8: Input should be greater than or equal to 16"),
    ({"width": 641}, "source.v4l2.width = 641: packed 4:2:2 (YUYV) needs an even width"),
    ({"deinterlace": "weave"}, "source.v4l2.deinterlace = 'weave': Input should be 'none'"),
])
def test_grabber_settings_out_of_what_v4l2_can_do_are_refused(v4l2: dict, says: str) -> None:
    from daemon.errors import ConfigError

    with pytest.raises(ConfigError) as ei:
        settings_from_dict({"source": {"kind": "phantom", "v4l2": v4l2}}, "x.toml")
    assert str(ei.value).startswith(f"x.toml: {says}")


def test_check_config_refuses_an_unreadable_fourcc(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text('[source]\nkind = "v4l2"\n[source.v4l2]\nfourcc = "H264"\n')
    r = subprocess.run([sys.executable, "-m", "daemon", "check-config", str(cfg)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    assert r.stderr.strip().splitlines() == [
        f"sonotrackd check-config: error: {cfg}: source.v4l2.fourcc = 'H264': 'H264' is not a "
        "pixel format the grabber path can read; one of " + ", ".join(KNOWN_FOURCCS)]
    assert V4l2SourceConfig(fourcc="mjpg").fourcc == "MJPG"


def test_deinterlace_bob_and_linear_from_the_top_field() -> None:
    img = np.arange(5 * 3, dtype=np.uint8).reshape(5, 3) * 10
    assert deinterlace(img, "none") is img
    bob = deinterlace(img, "bob")
    assert np.array_equal(bob[0::2], img[0::2]) and np.array_equal(bob[1::2], img[0:4:2])
    lin = deinterlace(img, "linear")
    assert np.array_equal(lin[0::2], img[0::2])
    assert np.array_equal(lin[1], (img[0].astype(int) + img[2] + 1) // 2)
    assert np.array_equal(lin[3], (img[2].astype(int) + img[4] + 1) // 2)


def test_a_jpeg_without_its_markers_is_named(gray: np.ndarray) -> None:
    jpg = cv2.imencode(".jpg", gray)[1].reshape(-1)
    assert jpeg_problem(np.concatenate([jpg, np.zeros(64, np.uint8)])) == ""  # driver padding
    assert "cut short" in jpeg_problem(jpg[: jpg.size // 2])
    assert "does not start with a JPEG marker" in jpeg_problem(np.full(100, 7, np.uint8))
