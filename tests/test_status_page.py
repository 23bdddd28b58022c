"""The status page in a real headless Chromium, served by a StatusServer fed real frames.

The publisher plays the shared pymust sample (two dark balloons moving left) at 25 fps with its
ground truth as features, so the image, the overlay and the numbers all move. The end-to-end
test against the running daemon is in test_status_page_e2e.py.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import threading
import time
import urllib.request

import cv2
import pytest
from conftest import wait_until
from http_support import (
    browser_available,
    cell,
    click_frame_pixel,
    frame_rect,
    make_fv,
    open_page,
    sample_video_frames,
    start_browser,
    stop_browser,
    text,
    truth_targets,
    wait_for,
)

from daemon import commands as cmd
from daemon.drivers.http import HttpConfig, StatusServer
from daemon.features import StatusFlags
from daemon.frames import Frame

pytestmark = pytest.mark.skipif(browser_available() is not None, reason=str(browser_available()))


class Publisher:
    """Plays the sample video into a server at 25 fps (capture times exactly 40 ms apart)."""

    def __init__(self, srv: StatusServer) -> None:
        self.srv = srv
        self.frames = sample_video_frames()
        self.paused_flag = False
        self.seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> Publisher:
        self._thread.start()
        return self

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.is_set():
            i = self.seq
            k = i % len(self.frames)
            fv = make_fv(i, truth_targets(k), t_capture_s=t0 + 0.04 * i)
            if self.paused_flag:
                fv = dataclasses.replace(fv, flags=fv.flags | StatusFlags.PAUSED)
            frame = Frame(image=self.frames[k], seq=i, t_capture_s=fv.t_capture_s)
            self.srv.publish_frame(frame, fv)
            self.srv.publish(fv)
            self.seq += 1
            self._stop.wait(max(t0 + 0.04 * self.seq - time.monotonic(), 0.0))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


@pytest.fixture(scope="module")
def browser():
    driver = start_browser(1280, 900)
    yield driver
    stop_browser(driver)


@pytest.fixture
def served():
    made = []

    def make(queue: cmd.CommandQueue | None = None, **cfg):
        srv = StatusServer(HttpConfig(port=0, **cfg))
        q = queue if queue is not None else cmd.CommandQueue()
        srv.start(q)
        pub = Publisher(srv).start()
        made.append((srv, pub))
        return srv, q, pub

    yield make
    for srv, pub in made:
        pub.stop()
        srv.stop()


def wait_command(q: cmd.CommandQueue, timeout_s: float = 20.0) -> list:
    """The commands of the first non-empty drain of ``q``."""
    return wait_until(q.drain, timeout_s, 0.05, "a command from the page")


def _status(srv) -> dict:
    with urllib.request.urlopen(srv.url + "api/status", timeout=5) as r:
        return json.loads(r.read())


def test_page_shows_the_live_image_the_overlay_and_moving_numbers(browser, served, tmp_path):
    srv, _, pub = served()
    open_page(browser, srv)
    wait_for(browser, lambda d: text(d, "badge") == "VALID", what="VALID badge")
    wait_for(browser, lambda d: cell(d, 1, "area_mm2") not in (None, "-"), what="target table")
    assert text(browser, "fps") == "25.0"  # from capture times exactly 40 ms apart
    truth_area = {t.target_id: t.area_mm2 for t in truth_targets(0)}
    assert float(cell(browser, 0, "area_mm2")) == pytest.approx(truth_area[0], abs=0.06)
    assert float(cell(browser, 1, "area_mm2")) == pytest.approx(truth_area[1], abs=0.06)
    assert cell(browser, 1, "theta_deg") == "30.0"
    # the balloons move left through the clip: x and the sequence number change on screen
    # the number first: the x read after it is from the same update or a newer one
    seq_before = int(text(browser, "seq"))
    x_before = cell(browser, 0, "cx_mm")
    wait_for(browser, lambda d: cell(d, 0, "cx_mm") != x_before, what="x to change")
    assert int(text(browser, "seq")) > seq_before

    shot = tmp_path / "status_page.png"
    browser.save_screenshot(str(shot))
    if os.environ.get("SONOTRACK_SCREENSHOT"):
        shutil.copy(shot, os.environ["SONOTRACK_SCREENSHOT"])
    page = cv2.imread(str(shot), cv2.IMREAD_COLOR)
    r = frame_rect(browser)
    dpr = page.shape[1] / browser.execute_script("return window.innerWidth")
    view = page[
        int(r["y"] * dpr) : int((r["y"] + r["h"]) * dpr),
        int(r["x"] * dpr) : int((r["x"] + r["w"]) * dpr),
    ]
    b, g, rr = (view[:, :, i].astype(int) for i in range(3))
    green = (g > 150) & (g > rr + 60) & (g > b + 60)  # the contours, as displayed
    speckle = (abs(b - g) < 12) & (abs(g - rr) < 12) & (g > 60)  # the gray B-mode image
    assert green.sum() > 300 and speckle.mean() > 0.2


def test_click_on_the_image_asks_for_acquisition_at_that_frame_pixel(browser, served):
    srv, q, _ = served()
    open_page(browser, srv)
    wait_for(browser, lambda d: text(d, "badge") == "VALID", what="data")
    scale = frame_rect(browser)["w"] / 640.0
    assert abs(scale - 1.0) > 0.1  # displayed scaled: the mapping matters
    click_frame_pixel(browser, 397.0, 274.0)
    got = wait_command(q)
    assert len(got) == 1 and isinstance(got[0], cmd.AcquireSeed), got
    tol = 1.0 / scale + 0.1  # integer CSS offsets from a possibly fractional centre
    assert got[0].x_px == pytest.approx(397.0, abs=tol)
    assert got[0].y_px == pytest.approx(274.0, abs=tol)
    assert got[0].target_id is None
    # the slot selector re-acquires a given target
    from selenium.webdriver.support.ui import Select

    Select(browser.find_element("id", "slot")).select_by_value("1")
    click_frame_pixel(browser, 150.0, 100.0)
    got = wait_command(q)
    assert got and got[0].target_id == 1
    assert got[0].x_px == pytest.approx(150.0, abs=tol)
    wait_for(browser, lambda d: "acquire: sent" in text(d, "msg"), what="feedback")


def test_buttons_send_commands_and_follow_the_paused_state(browser, served):
    srv, q, pub = served()
    open_page(browser, srv)
    wait_for(browser, lambda d: text(d, "badge") == "VALID", what="data")
    assert browser.find_element("id", "btn-resume").get_attribute("disabled")
    browser.find_element("id", "btn-pause").click()
    assert wait_command(q) == [cmd.Pause()]
    pub.paused_flag = True  # the loop reports PAUSED: the page follows
    wait_for(browser, lambda d: text(d, "badge") == "PAUSED", what="PAUSED badge")
    wait_for(
        browser,
        lambda d: not d.find_element("id", "btn-resume").get_attribute("disabled"),
        what="resume enabled",
    )
    assert browser.find_element("id", "btn-pause").get_attribute("disabled")
    browser.find_element("id", "btn-resume").click()
    assert wait_command(q) == [cmd.Resume()]
    browser.find_element("id", "btn-release").click()
    assert wait_command(q) == [cmd.Release(None)]
    browser.find_element("id", "btn-rec-start").click()
    assert wait_command(q) == [cmd.StartRecording(None)]
    browser.find_element("id", "btn-rec-stop").click()
    assert wait_command(q) == [cmd.StopRecording()]


def test_refused_command_is_shown_as_an_error(browser, served):
    full = cmd.CommandQueue(maxsize=1)
    full.submit(cmd.Pause())
    srv, _, _ = served(queue=full)
    open_page(browser, srv)
    browser.find_element("id", "btn-release").click()
    wait_for(browser, lambda d: "queue full" in text(d, "msg"), what="error message")
    assert browser.find_element("id", "msg").get_attribute("class") == "err"


def test_read_only_page_offers_no_writes(browser, served):
    srv, q, _ = served(allow_writes=False)
    open_page(browser, srv)
    wait_for(
        browser,
        lambda d: d.find_element("id", "btn-pause").get_attribute("disabled"),
        what="disabled buttons",
    )
    for bid in ("btn-resume", "btn-release", "btn-rec-start", "slot"):
        assert browser.find_element("id", bid).get_attribute("disabled")
    click_frame_pixel(browser, 300.0, 200.0)
    wait_for(browser, lambda d: "read-only" in text(d, "msg"), what="read-only message")
    time.sleep(0.3)
    assert q.drain() == []


def test_stale_data_and_a_lost_server_are_shown(browser, served):
    srv, _, pub = served()
    open_page(browser, srv)
    wait_for(browser, lambda d: text(d, "badge") == "VALID", what="data")
    pub.stop()  # no more vectors: after a second the page says STALE
    wait_for(browser, lambda d: text(d, "badge") == "STALE", what="STALE badge")
    srv.stop()
    wait_for(browser, lambda d: text(d, "badge") == "NO CONNECTION", what="no connection")


def test_the_stream_runs_only_while_the_page_is_open(browser, served):
    srv, _, _ = served()
    open_page(browser, srv)
    assert _status(srv)["viewers"] == 1
    browser.get("about:blank")
    wait_until(lambda: _status(srv)["viewers"] == 0, 20.0, 0.05, "no viewers")
    assert _status(srv)["viewers"] == 0


def test_page_has_no_external_assets():
    from daemon.drivers.http.page import PAGE_HTML

    lowered = PAGE_HTML.lower()
    assert "http://" not in lowered and "https://" not in lowered and "//cdn" not in lowered
