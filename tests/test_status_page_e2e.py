"""End to end: `sonotrackd run` on the built-in phantom, its status page in headless Chromium.

The phantom's "distractor" sequence has a still target (id 0 in the truth) and a second balloon
moving beside it. Auto-acquisition is off, so the daemon starts with nothing tracked; the test
clicks on the target in the browser, sees the daemon acquire it, then re-acquires target slot 0
on the moving balloon by a second click, and pauses and resumes from the page.
"""

from __future__ import annotations

import json
import re
import urllib.request

import pytest
from conftest import START_TIMEOUT_S, DaemonProcess
from http_support import (
    REPO,
    browser_available,
    cell,
    click_frame_pixel,
    open_page,
    start_browser,
    stop_browser,
    text,
    wait_for,
)

from daemon.drivers.phantom import sequence_length, sequence_truth

pytestmark = pytest.mark.skipif(browser_available() is not None, reason=str(browser_available()))

SEQUENCE = "distractor"


class Daemon:
    """``python -m daemon run --config FILE`` (the shared ``DaemonProcess``) and its page's URL."""

    def __init__(self, config_path) -> None:
        self.process = DaemonProcess(config_path, cwd=REPO)
        self.proc = self.process.proc
        try:
            m = self.process.wait_for_line(
                re.compile(r"status page at (http://127\.0\.0\.1:\d+/)"), START_TIMEOUT_S
            )
        except AssertionError:
            self.process.close()
            raise
        self.url = m.group(1)

    @property
    def lines(self) -> list[str]:
        return self.process.lines

    def status(self) -> dict:
        with urllib.request.urlopen(self.url + "api/status", timeout=5) as r:
            return json.loads(r.read())

    def stop(self) -> int:
        try:
            return self.process.stop(timeout_s=15)
        finally:
            self.process.close()


@pytest.fixture
def daemon(tmp_path):
    cfg = tmp_path / "sonotrack.toml"
    cfg.write_text(
        f'[source.phantom]\nsequence = "{SEQUENCE}"\n'
        "[loop]\nauto_acquire = false\n"
        "[http]\nport = 0\n"
        "[modbus.tcp]\nenabled = false\n"
        f'[feature_log]\ndirectory = "{tmp_path / "features"}"\n'
        f'[record]\nformat = "png"\ndirectory = "{tmp_path / "recordings"}"\n'
    )
    d = Daemon(cfg)
    d.record_dir = tmp_path / "recordings"
    yield d
    code = d.stop()
    assert code == 0, "\n".join(d.lines[-30:])
    assert not any("Traceback" in ln for ln in d.lines), "\n".join(d.lines)


class _Page:
    def __init__(self, url: str) -> None:
        self.url = url


def _truth_now(d: Daemon) -> dict[int, object]:
    seq = d.status()["seq"]
    return {t.target_id: t for t in sequence_truth(SEQUENCE, seq % sequence_length(SEQUENCE))}


def _wait_status(d: Daemon, predicate, what: str, timeout_s: float = 30.0) -> dict:
    def matching() -> dict | None:
        st = d.status()
        return st if predicate(st) else None

    return d.process.wait_until(matching, timeout_s, f"the daemon to show {what}", 0.1)


def _target(st: dict, tid: int) -> dict | None:
    return next((t for t in st.get("targets", []) if t["target_id"] == tid), None)


def test_click_in_the_browser_acquires_and_reacquires_in_the_daemon(daemon):
    driver = start_browser(1280, 900)
    try:
        open_page(driver, _Page(daemon.url))
        seq0 = int(wait_for(driver, lambda d: text(d, "seq").isdigit() and text(d, "seq")))
        wait_for(driver, lambda d: int(text(d, "seq")) > seq0, what="the frame number to move")
        st = daemon.status()
        assert st["running"] and not st["valid"]  # nothing tracked yet
        assert not [t for t in st["targets"] if t["valid"]]
        assert text(driver, "badge") == "NOT VALID"

        # click on the still target: the daemon acquires it and the page shows its numbers
        still = _truth_now(daemon)[0]
        click_frame_pixel(driver, still.cx_px, still.cy_px)
        st = _wait_status(daemon, lambda s: any(t["valid"] for t in s["targets"]), "a target")
        tracked = next(t for t in st["targets"] if t["valid"])
        assert abs(tracked["cx_px"] - still.cx_px) < 4 and abs(tracked["cy_px"] - still.cy_px) < 4
        tid = tracked["target_id"]
        wait_for(driver, lambda d: text(d, "badge") == "VALID", what="VALID badge")
        area = float(wait_for(driver, lambda d: cell(d, tid, "area_mm2") not in (None, "-")
                              and cell(d, tid, "area_mm2")))  # fmt: skip
        assert area == pytest.approx(still.area_px * 0.01, rel=0.15)

        # re-acquire that slot on the moving balloon: the daemon's target jumps there
        from selenium.webdriver.support.ui import Select

        Select(driver.find_element("id", "slot")).select_by_value(str(tid))
        other = _truth_now(daemon)[1]
        click_frame_pixel(driver, other.cx_px, other.cy_px)
        st = _wait_status(
            daemon,
            lambda s: (t := _target(s, tid)) is not None and t["valid"]
            and abs(t["cx_px"] - other.cx_px) < 12,
            "the target re-acquired on the other balloon",
        )  # fmt: skip
        assert len([t for t in st["targets"] if t["valid"]]) == 1
        # it moves with the balloon: the page's numbers follow
        y_before = cell(driver, tid, "cy_mm")
        wait_for(driver, lambda d: cell(d, tid, "cy_mm") != y_before, timeout_s=10,
                 what="the depth to change")  # fmt: skip

        # pause and resume from the page change the daemon's state
        driver.find_element("id", "btn-pause").click()
        _wait_status(daemon, lambda s: s["paused"] and not s["valid"], "paused")
        wait_for(driver, lambda d: text(d, "badge") == "PAUSED", what="PAUSED badge")
        driver.find_element("id", "btn-resume").click()
        _wait_status(daemon, lambda s: not s["paused"] and s["valid"], "resumed")

        # record from the page into the configured directory, then stop
        driver.find_element("id", "btn-rec-start").click()
        _wait_status(
            daemon,
            lambda s: (
                (s["recording"] or {}).get("active") and s["recording"]["frames_written"] >= 5
            ),
            "a recording in progress",
        )
        wait_for(driver, lambda d: text(d, "recording").startswith("on, "), what="recording on")
        driver.find_element("id", "btn-rec-stop").click()
        st = _wait_status(daemon, lambda s: not s["recording"]["active"], "the recording stopped")
        assert st["recording"]["frames_dropped"] == 0
        assert len(list(daemon.record_dir.glob("frame_*.png"))) >= 5
    finally:
        stop_browser(driver)
    assert any("acquire at" in ln for ln in daemon.lines)
