"""Shared helpers of the status-page, HTTP and recorder tests: real frames and FeatureVectors.

Frames are the shared pymust sample (a simulated B-mode frame with two dark targets); the
FeatureVectors are built from that sample's ground truth, so the overlay and the numbers on
the page describe what is really in the image.
"""

from __future__ import annotations

import functools
import json
import math
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from conftest import wait_until
from sample_data import PYMUST

from daemon.features import FeatureVector, StatusFlags, TargetFeatures, TargetStatus
from daemon.frames import Frame

REPO = Path(__file__).resolve().parent.parent


def shared_dir() -> Path:
    """/work/shared here, ../shared relative to the repo root in CI."""
    for cand in (REPO.parent / "shared", Path("/work/shared")):
        if (cand / "data" / "pymust_sample").is_dir():
            return cand
    raise FileNotFoundError("shared data (../shared/data/pymust_sample) not found")


SAMPLE = "sample02_two_targets"


def sample_dir() -> Path:
    return PYMUST / SAMPLE  # the shared copy, or the trimmed one in tests/data


def sample_image() -> np.ndarray:
    img = cv2.imread(str(sample_dir() / "frame_0000.png"), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape == (480, 640)
    return img


@functools.lru_cache(maxsize=1)
def sample_truth() -> dict:
    """The sample's truth.json (cached: treat as read-only)."""
    return json.loads((sample_dir() / "truth.json").read_text())


@functools.lru_cache(maxsize=1)
def sample_video_frames() -> tuple[np.ndarray, ...]:
    """Every frame of the sample's lossless video, gray (OpenCV decodes 3 equal channels)."""
    cap = cv2.VideoCapture(str(sample_dir().with_suffix(".avi")))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(np.ascontiguousarray(img[:, :, 0]))
    cap.release()
    assert len(frames) == sample_truth()["n_frames"]
    return tuple(frames)


def truth_targets(frame_index: int = 0, status: TargetStatus = TargetStatus.TRACKING):
    """TargetFeatures of the sample's targets from the ground truth (0.1 mm/px)."""
    truth = sample_truth()
    bbox = truth["bmode_bbox"]
    out = []
    for tg in truth["frames"][frame_index]["targets"]:
        poly = tuple((float(x), float(y)) for x, y in tg["polygon"][::4])
        a, b = float(tg["a"]), float(tg["b"])
        out.append(
            TargetFeatures(
                target_id=int(tg["id"]),
                status=status,
                valid=status == TargetStatus.TRACKING,
                area_px=tg["area_px2"],
                cx_px=tg["cx"],
                cy_px=tg["cy"],
                theta_deg=tg["angle_deg"],
                semi_major_px=a,
                semi_minor_px=b,
                eccentricity=float(np.sqrt(max(1 - (b * b) / (a * a), 0.0))),
                area_mm2=tg["area_mm2"],
                cx_mm=(tg["cx"] - bbox["x0"]) * 0.1,
                cy_mm=(tg["cy"] - bbox["y0"]) * 0.1,
                theta_mm_deg=tg["angle_deg"],
                semi_major_mm=a * 0.1,
                semi_minor_mm=b * 0.1,
                iterations=12,
                stop="converged",
                contour_px=poly,
            )
        )
    return tuple(out)


def make_fv(
    seq: int,
    targets: tuple[TargetFeatures, ...] = (),
    flags: StatusFlags | None = None,
    proc_ms: float = 8.0,
    latency_ms: float = 11.0,
    t_capture_s: float | None = None,
    dropped: int = 0,
    misses: int = 0,
) -> FeatureVector:
    now = time.monotonic()
    if flags is None:
        flags = StatusFlags.RUNNING | StatusFlags.SOURCE_OK
        if any(t.valid for t in targets):
            flags |= StatusFlags.TARGET_ACQUIRED | StatusFlags.FEATURES_VALID
    return FeatureVector(
        seq=seq,
        heartbeat=seq,
        t_capture_s=now if t_capture_s is None else t_capture_s,
        t_publish_s=now,
        wall_time_s=time.time(),
        flags=flags,
        proc_ms=proc_ms,
        latency_ms=latency_ms,
        dropped_frames=dropped,
        deadline_misses=misses,
        profile="default",
        targets=targets,
    )


def make_frame(seq: int, image: np.ndarray | None = None) -> Frame:
    return Frame(
        image=sample_image() if image is None else image, seq=seq, t_capture_s=time.monotonic()
    )


# ---------------------------------------------------------------------- headless Chromium
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"


def browser_available() -> str | None:
    """None when headless Chromium and chromedriver are usable, else why not."""
    for exe in (CHROMIUM, CHROMEDRIVER):
        if not Path(exe).exists():
            return f"{exe} not installed (Debian packages chromium, chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium not installed (test extra)"
    return None


def start_browser(width: int = 1280, height: int = 800):
    """A fresh headless Chromium (own profile dir, no network chatter) under Selenium."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="sonotrack-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-dev-shm-usage",
        f"--user-data-dir={profile}",
        f"--window-size={width},{height}",
    ):
        opts.add_argument(arg)
    service = Service(executable_path=CHROMEDRIVER, log_output=subprocess.DEVNULL)
    driver = webdriver.Chrome(options=opts, service=service)
    driver.set_page_load_timeout(20)
    driver._sonotrack_profile = profile  # removed by stop_browser
    return driver


def stop_browser(driver) -> None:
    profile = getattr(driver, "_sonotrack_profile", None)
    try:
        driver.quit()
    finally:
        if profile:
            shutil.rmtree(profile, ignore_errors=True)


def wait_for(driver, predicate, timeout_s: float = 20.0, what: str = "condition"):
    """``predicate(driver)`` once truthy (an exception counts as "element not there yet")."""
    return wait_until(lambda: predicate(driver), timeout_s, 0.05, what, ignore=(Exception,))


def text(driver, element_id: str) -> str:
    return driver.execute_script(f"return document.getElementById('{element_id}').textContent;")


def cell(driver, target: int, field: str) -> str:
    return driver.execute_script(
        "const td = document.querySelector("
        f'\'td[data-target="{target}"][data-field="{field}"]\'); return td ? td.textContent : null;'
    )


def open_page(driver, srv) -> None:
    """Load the page of ``srv`` (anything with ``.url``) and wait for the first image."""
    driver.get(srv.url)
    wait_for(
        driver,
        lambda d: d.execute_script("return document.getElementById('frame').naturalWidth") == 640,
        what="the live image",
    )


def frame_rect(driver) -> dict:
    return driver.execute_script(
        "const r = document.getElementById('frame').getBoundingClientRect();"
        "return {x: r.left, y: r.top, w: r.width, h: r.height};"
    )


def click_frame_pixel(driver, x_px: float, y_px: float) -> None:
    """Click where frame pixel (x_px, y_px) is displayed, wherever the page scaled it to."""
    from selenium.webdriver.common.action_chains import ActionChains

    r = frame_rect(driver)
    s = r["w"] / 640.0
    img = driver.find_element("id", "frame")
    dx = (x_px + 0.5) * s - r["w"] / 2  # offsets from the element's centre
    dy = (y_px + 0.5) * s - r["h"] / 2
    ActionChains(driver).move_to_element_with_offset(
        img, int(round(dx)), int(round(dy))
    ).click().perform()


# ---------------------------------------------------------------------- a synthetic scene
#: where the synthetic scene's targets sit (frame pixels), up to four
SCENE_CENTRES: tuple[tuple[float, float], ...] = ((160.0, 140.0), (470.0, 150.0),
                                                  (170.0, 350.0), (460.0, 340.0))
SCENE_AXES_PX = (48.0, 32.0)


def scene_image(n: int) -> np.ndarray:
    """A 640x480 gray frame with ``n`` dark ellipses at SCENE_CENTRES (no shared data)."""
    img = np.full((480, 640), 120, np.uint8)
    a, b = SCENE_AXES_PX
    for cx, cy in SCENE_CENTRES[:n]:
        cv2.ellipse(img, (int(cx), int(cy)), (int(a), int(b)), -20, 0, 360, 25, -1)
    return img


def scene_target(i: int, status: TargetStatus = TargetStatus.TRACKING, reason: str = ""):
    """TargetFeatures of ellipse ``i`` of the scene (0.1 mm/px), contour only when tracked."""
    cx, cy = SCENE_CENTRES[i]
    a, b = SCENE_AXES_PX
    th = np.radians(20.0)
    s = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    xs = cx + a * np.cos(s) * np.cos(th) + b * np.sin(s) * np.sin(th)
    ys = cy - a * np.cos(s) * np.sin(th) + b * np.sin(s) * np.cos(th)
    tracking = status == TargetStatus.TRACKING
    return TargetFeatures(
        target_id=i, status=status, valid=tracking, reason=reason,
        area_px=float(np.pi * a * b), cx_px=cx, cy_px=cy, theta_deg=20.0,
        semi_major_px=a, semi_minor_px=b, eccentricity=float(np.sqrt(1 - (b / a) ** 2)),
        area_mm2=float(np.pi * a * b) * 0.01, cx_mm=cx * 0.1, cy_mm=cy * 0.1, theta_mm_deg=20.0,
        semi_major_mm=a * 0.1, semi_minor_mm=b * 0.1, iterations=12, stop="converged",
        contour_px=tuple(zip(xs.tolist(), ys.tolist(), strict=True)) if tracking else None,
    )


def click_frame_pixel_exact(driver, x_px: int, y_px: int) -> float:
    """Press and release the mouse on the CSS pixel that shows frame pixel (x_px, y_px)'s
    centre (as a real mouse would: whole CSS pixels); returns the display scale."""
    r = frame_rect(driver)
    s = r["w"] / 640.0
    x = math.floor(r["x"] + (x_px + 0.5) * s)
    y = math.floor(r["y"] + (y_px + 0.5) * s)
    for kind in ("mousePressed", "mouseReleased"):
        driver.execute_cdp_cmd("Input.dispatchMouseEvent", {
            "type": kind, "x": x, "y": y, "button": "left", "clickCount": 1})
    return s
