"""Screenshots of the status page in each state, 1280x800, for docs/ (headless Chromium).

    python -m tools.screenshots [--out docs] [--chromium /usr/bin/chromium] [STATE...]

The real status page output (built through the registry, as the daemon builds it) is fed a
synthetic scene: a speckled frame with dark ellipses and their features, in each state the
page distinguishes (valid, uncalibrated and simulated, a lost target with its reason, paused,
stale, source lost, four targets) and the token dialog of a page on a network address. Each
state is photographed in headless Chromium (under Selenium, the viewport set to exactly
1280x800) once the page shows it, into ``docs/status_page_<state>.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from daemon import commands as cmd
from daemon import registry
from daemon.config import settings_from_dict
from daemon.features import FeatureVector, StatusFlags, TargetFeatures, TargetStatus
from daemon.frames import Frame

CENTRES = ((170.0, 150.0), (460.0, 170.0), (180.0, 350.0), (450.0, 345.0))
AXES_PX = (46.0, 30.0)
MM_PER_PX = 0.24
CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--hide-scrollbars", "--window-size=1280,800")


def scene(n: int, seed: int = 7) -> np.ndarray:
    """A B-mode-like 640x480 frame: speckle, depth gain, ``n`` dark ellipses."""
    import cv2

    rng = np.random.default_rng(seed)
    speckle = rng.rayleigh(1.0, (480, 640))
    gain = np.linspace(1.0, 0.55, 480)[:, None]
    img = np.clip(70 * speckle * gain, 0, 255)
    mask = np.zeros((480, 640), np.uint8)
    for cx, cy in CENTRES[:n]:
        axes = (int(AXES_PX[0]), int(AXES_PX[1]))
        cv2.ellipse(mask, (int(cx), int(cy)), axes, -20, 0, 360, 1, -1)
    img = np.where(mask > 0, img * 0.15, img)
    return cv2.GaussianBlur(img.astype(np.uint8), (7, 7), 2.0)  # speckle grains, small PNGs


def target(i: int, status: TargetStatus = TargetStatus.TRACKING, reason: str = "",
           mm: float = MM_PER_PX) -> TargetFeatures:
    cx, cy = CENTRES[i]
    a, b = AXES_PX
    th = math.radians(20.0)
    s = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    xs = cx + a * np.cos(s) * math.cos(th) + b * np.sin(s) * math.sin(th)
    ys = cy - a * np.cos(s) * math.sin(th) + b * np.sin(s) * math.cos(th)
    ok = status == TargetStatus.TRACKING
    return TargetFeatures(
        target_id=i, status=status, valid=ok, reason=reason, area_px=math.pi * a * b,
        cx_px=cx, cy_px=cy, theta_deg=20.0, semi_major_px=a, semi_minor_px=b,
        eccentricity=math.sqrt(1 - (b / a) ** 2), area_mm2=math.pi * a * b * mm * mm,
        cx_mm=cx * mm, cy_mm=cy * mm, theta_mm_deg=20.0, semi_major_mm=a * mm,
        semi_minor_mm=b * mm, iterations=9 + i, quality=0.82, stop="converged",
        contour_px=tuple(zip(xs.tolist(), ys.tolist(), strict=True)) if ok else None,
    )


BASE = StatusFlags.RUNNING | StatusFlags.SOURCE_OK | StatusFlags.CALIBRATION_LOADED


def vector(seq: int, targets: tuple[TargetFeatures, ...], flags: StatusFlags = BASE,
           expiry_s: float = math.inf, profile: str = "depth_75mm") -> FeatureVector:
    if any(t.valid for t in targets):
        flags |= StatusFlags.TARGET_ACQUIRED | StatusFlags.FEATURES_VALID
    if any(t.status == TargetStatus.LOST for t in targets):
        flags |= StatusFlags.TRACKING_LOST
    now = time.monotonic()
    return FeatureVector(seq=seq, heartbeat=seq, t_capture_s=now, t_publish_s=now,
                         wall_time_s=time.time(), flags=flags, proc_ms=7.4, latency_ms=12.0,
                         profile=profile, targets=targets, t_expiry_s=expiry_s)


def _invalid(targets, why):
    return tuple(dataclasses.replace(t, valid=False, reason=why) for t in targets)


#: state -> (targets in the image, vector for frame seq, stop publishing after a while)
STATES: dict[str, tuple[int, Callable[[int], FeatureVector], bool]] = {
    "valid": (2, lambda i: vector(i, (target(0), target(1))), False),
    "uncalibrated_simulated": (2, lambda i: vector(
        i, (target(0, mm=0.1), target(1, mm=0.1)),
        (BASE & ~StatusFlags.CALIBRATION_LOADED) | StatusFlags.SIMULATED, profile="default"),
        False),
    "lost_target": (2, lambda i: vector(i, (
        target(0) if i < 20 else target(0, TargetStatus.LOST, "quality 0.21 below 0.30"),
        target(1))), False),
    "paused": (2, lambda i: vector(i, _invalid((target(0), target(1)), "paused"),
                                   BASE | StatusFlags.PAUSED), False),
    "stale": (2, lambda i: vector(i, (target(0), target(1)), expiry_s=time.monotonic() + 0.08),
              True),
    "source_lost": (2, lambda i: vector(i, (target(0), target(1))) if i < 20 else vector(
        i, _invalid((target(0), target(1)), "source lost"), BASE & ~StatusFlags.SOURCE_OK),
        False),
    "four_targets": (4, lambda i: vector(i, tuple(target(k) for k in range(4))), False),
    "token_dialog": (2, lambda i: vector(i, (target(0), target(1))), False),
}
#: states shown by a page on a network address (a token), and what is clicked first
HTTP_CONFIG = {"token_dialog": {"host": "0.0.0.0", "token": "docs-screenshot-token-0"}}
CLICK = {"token_dialog": "btn-pause"}


def _server(settings):
    drv = next(d for d in registry.output_drivers() if d.section == "http")
    srv = drv.build(settings.http, registry.OutputContext(settings, {
        "product": "sonotrack", "version": "docs", "config_checksum": 0x5A17C0DE}))
    srv.start(cmd.CommandQueue())
    return srv


#: what the page's badge says once the state is on screen
EXPECTED_BADGE = {"paused": "PAUSED", "stale": "STALE", "source_lost": "SOURCE LOST"}


def start_browser(chromium: str, chromedriver: str):
    """Headless Chromium under Selenium, its viewport exactly 1280x800."""
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        raise SystemExit("screenshots: needs selenium (pip install -e '.[test]')") from None
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for arg in CHROMIUM_ARGS:
        opts.add_argument(arg)
    service = Service(executable_path=chromedriver, log_output=subprocess.DEVNULL)
    driver = webdriver.Chrome(options=opts, service=service)
    driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {
        "width": 1280, "height": 800, "deviceScaleFactor": 1, "mobile": False})
    return driver


def _wait(driver, script: str, timeout_s: float = 20.0) -> None:
    end_s = time.monotonic() + timeout_s
    while not driver.execute_script(script):
        if time.monotonic() > end_s:
            raise SystemExit(f"screenshots: the page never showed: {script}")
        time.sleep(0.05)


def shoot(state: str, out: Path, driver) -> Path:
    """Feed the state into a fresh server, load the page, wait until it shows it, save."""
    n, make, stop_early = STATES[state]
    srv = _server(settings_from_dict({"http": {"port": 0, **HTTP_CONFIG.get(state, {})}}))
    image, stop = scene(n), threading.Event()

    def publish() -> None:
        i = 0
        while not stop.is_set() and not (stop_early and i > 30):
            fv = make(i)
            srv.publish_frame(Frame(image=image, seq=i, t_capture_s=fv.t_capture_s), fv)
            i += 1
            stop.wait(0.04)

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    path = out / f"status_page_{state}.png"
    try:
        driver.get(f"http://127.0.0.1:{srv.port}/")
        driver.execute_script("sessionStorage.clear()")
        _wait(driver, "return document.getElementById('frame').naturalWidth === 640")
        badge = EXPECTED_BADGE.get(state, "VALID")
        _wait(driver, f"return document.getElementById('badge').textContent === '{badge}'")
        _wait(driver, "return Number(document.getElementById('seq').textContent) > 25"
              if not stop_early else "return true")
        if state in CLICK:
            driver.find_element("id", CLICK[state]).click()
            _wait(driver, "return document.getElementById('token-dialog').className === 'open'")
        time.sleep(1.6)  # the stream repeats its last image each second: it shows too
        driver.save_screenshot(str(path))
    finally:
        stop.set()
        th.join(5)
        srv.stop()
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.screenshots", description=__doc__)
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    p.add_argument("--chromedriver", default="/usr/bin/chromedriver")
    p.add_argument("states", nargs="*", default=list(STATES), metavar="STATE")
    args = p.parse_args(argv)
    bad = [st for st in args.states if st not in STATES]
    if bad:
        print(f"screenshots: {bad[0]!r}: no such state ({', '.join(STATES)})", file=sys.stderr)
        return 2
    logging.getLogger("sonotrack.http").setLevel(logging.ERROR)  # "not loopback" is on purpose
    driver = start_browser(args.chromium, args.chromedriver)
    try:
        for state in args.states:
            print(shoot(state, args.out, driver))
    finally:
        driver.quit()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
