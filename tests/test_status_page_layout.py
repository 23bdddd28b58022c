"""The page in headless Chromium: a fixed layout, exact clicks, the token, foreign Origins.

A synthetic scene (dark ellipses, no shared data) is published at 25 fps with status text that
changes at every frame (reasons, flags, counters of growing width, targets coming and going):
the image must not move, and a click on a frame pixel must reach the daemon as that pixel,
with one, two and four targets. Beyond loopback the page asks for the token once per tab
(sessionStorage) and another site's page cannot write.
"""

from __future__ import annotations

import dataclasses
import http.server
import threading

import pytest
from conftest import wait_until
from http_support import (
    SCENE_CENTRES,
    browser_available,
    click_frame_pixel_exact,
    frame_rect,
    make_fv,
    open_page,
    scene_image,
    scene_target,
    start_browser,
    stop_browser,
    text,
    wait_for,
)

from daemon import commands as cmd
from daemon.drivers.http import HttpConfig, StatusServer
from daemon.features import StatusFlags, TargetStatus
from daemon.frames import Frame

pytestmark = pytest.mark.skipif(browser_available() is not None, reason=str(browser_available()))

TOKEN = "cart7-0123456789abcdef"
LONG_REASON = "lost: quality 0.12 below tracking.min_quality 0.30 after 40 iterations, re-seeding"


class ChurningPublisher:
    """``n`` targets at 25 fps; every frame changes what the page writes around the image."""

    def __init__(self, srv: StatusServer, n: int) -> None:
        self.srv, self.n = srv, n
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def vector(self, i: int):
        targets = []
        for k in range(self.n):
            phase = (i // 5 + k) % 3
            if phase == 0:
                targets.append(scene_target(k))
            elif phase == 1:
                targets.append(scene_target(k, TargetStatus.LOST, LONG_REASON[: 10 + i % 60]))
            else:
                targets.append(scene_target(k, TargetStatus.ACQUIRING, "acquired"))
        fv = make_fv(i, tuple(targets), dropped=i ** 3, misses=i * 977, latency_ms=i % 1000)
        extra = StatusFlags.SIMULATED if i % 10 < 5 else StatusFlags(0)
        extra |= StatusFlags.CALIBRATION_LOADED if i % 14 < 7 else StatusFlags(0)
        return dataclasses.replace(fv, flags=fv.flags | extra, error_code=i % 7)

    def _run(self) -> None:
        i, image = 0, scene_image(4)
        while not self._stop.is_set():
            fv = self.vector(i)
            self.srv.publish_frame(Frame(image=image, seq=i, t_capture_s=fv.t_capture_s), fv)
            i += 1
            self._stop.wait(0.04)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


@pytest.fixture(scope="module")
def browser():
    driver = start_browser(1280, 800)
    yield driver
    stop_browser(driver)


@pytest.fixture
def served():
    made: list[tuple[StatusServer, ChurningPublisher]] = []

    def make(n: int = 1, **cfg):
        srv = StatusServer(HttpConfig(port=0, **cfg))
        q = cmd.CommandQueue()
        srv.start(q)
        pub = ChurningPublisher(srv, n)
        made.append((srv, pub))
        return srv, q, pub

    yield make
    for srv, pub in made:
        pub.stop()
        srv.stop()


def one_command(q: cmd.CommandQueue) -> cmd.Command:
    got = wait_until(q.drain, 20.0, 0.02, "a command from the page")
    assert len(got) == 1, got
    return got[0]


def _columns(driver) -> int:
    return driver.execute_script("return document.querySelectorAll('#targets-head th').length") - 1


def test_the_image_never_moves_and_clicks_land_on_the_frame_pixel(browser, served):
    srv, q, pub = served(1)
    open_page(browser, srv)
    rect0 = frame_rect(browser)
    for n in (1, 2, 4):
        pub.n = n
        wait_for(browser, lambda d, n=n: _columns(d) == n, what=f"{n} target columns")
        seq0 = int(wait_for(browser, lambda d: text(d, "seq").isdigit() and text(d, "seq")))
        rects = []

        def renders(d, seq0=seq0, rects=rects) -> bool:  # sampled while the text churns
            rects.append(frame_rect(d))
            return int(text(d, "seq")) > seq0 + 40

        wait_for(browser, renders, what="40 frames of changing status")
        assert all(r == rect0 for r in rects), (n, rect0, [r for r in rects if r != rect0][:3])
        pixels = [(0, 0), (639, 479), (320, 240), (101, 377)]
        pixels += [(int(x), int(y)) for x, y in SCENE_CENTRES[:n]]
        for x_px, y_px in pixels:
            s = click_frame_pixel_exact(browser, x_px, y_px)
            got = one_command(q)
            assert isinstance(got, cmd.AcquireSeed) and got.target_id is None
            assert round(got.x_px) == x_px and round(got.y_px) == y_px, (n, x_px, y_px, got)
            assert abs(got.x_px - x_px) <= 0.5 / s + 0.01 and abs(got.y_px - y_px) <= 0.5 / s + 0.01
        assert abs(s - 1.0) > 0.1  # displayed scaled: the mapping mattered
    assert frame_rect(browser) == rect0


def test_each_target_has_its_own_release_button(browser, served):
    srv, q, pub = served(4)
    open_page(browser, srv)
    wait_for(browser, lambda d: _columns(d) == 4, what="4 target columns")
    for tid in (2, 0, 3):
        browser.find_element("id", f"btn-release-{tid}").click()
        assert one_command(q) == cmd.Release(tid)


def test_states_uncalibrated_and_recording_off_are_shown(browser, served):
    srv, q, pub = served(2)
    open_page(browser, srv)
    on = "return document.getElementById('%s').className.includes('on')"
    wait_for(browser, lambda d: d.execute_script(on % "uncalibrated"), what="UNCALIBRATED")
    wait_for(browser, lambda d: not d.execute_script(on % "uncalibrated"), what="calibrated")
    wait_for(browser, lambda d: d.execute_script(on % "simulated"), what="SIMULATED")
    assert text(browser, "recording") == "off"
    pub.stop()  # no new data: STALE, not SOURCE LOST
    wait_for(browser, lambda d: text(d, "badge") == "STALE", what="STALE")
    assert browser.find_element("id", "badge").get_attribute("class") == "stale"


# ---------------------------------------------------------------------- the token, Origins
def _dialog_open(d) -> bool:
    return d.execute_script("return document.getElementById('token-dialog').className") == "open"


def _enter_token(d, value: str) -> None:
    wait_for(d, _dialog_open, what="the token dialog")
    field = d.find_element("id", "token-input")
    field.clear()
    field.send_keys(value)
    d.find_element("id", "token-ok").click()


def test_beyond_loopback_the_page_asks_for_the_token_once_per_tab(browser, served):
    srv, q, _ = served(1, host="0.0.0.0", token=TOKEN)
    open_page(browser, srv)
    browser.execute_script("sessionStorage.clear()")
    assert not _dialog_open(browser)  # reading needs no token here
    browser.find_element("id", "btn-pause").click()
    _enter_token(browser, "not-the-token-at-all")  # wrong: refused, asked again
    wait_for(browser, lambda d: "wrong token" in text(d, "token-why"), what="wrong token")
    assert q.drain() == []
    _enter_token(browser, TOKEN)
    assert one_command(q) == cmd.Pause()
    browser.find_element("id", "btn-release").click()  # kept: no second question
    assert one_command(q) == cmd.Release(None)
    assert not _dialog_open(browser)
    open_page(browser, srv)  # the same tab, reloaded: still kept
    browser.find_element("id", "btn-rec-start").click()
    assert one_command(q) == cmd.StartRecording(None)
    assert not _dialog_open(browser)
    assert browser.execute_script("return sessionStorage.getItem('sonotrack.token')") == TOKEN
    assert browser.execute_script("return localStorage.length") == 0


def test_reads_behind_the_token_are_asked_for_before_anything_shows(browser, served):
    srv, q, _ = served(1, host="0.0.0.0", token=TOKEN, read_token_required=True)
    browser.get("about:blank")
    browser.get(srv.url)
    browser.execute_script("sessionStorage.clear()")
    browser.get(srv.url)
    _enter_token(browser, TOKEN)
    wait_for(browser, lambda d: d.execute_script(
        "return document.getElementById('frame').naturalWidth") == 640, what="the image")
    wait_for(browser, lambda d: text(d, "seq").isdigit(), what="the numbers")


class _ForeignSite:
    """Another web site (another origin) whose page tries to pause the tracker."""

    def __init__(self, target_url: str) -> None:
        page = (
            f'<form id="f" method="POST" action="{target_url}api/pause" enctype="text/plain">'
            '<input name=\'{"a":"\' value=\'"}\'></form>'
            "<script>document.getElementById('f').submit();</script>"
        ).encode()

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802
                self.send_response(200)
                self.send_header("Content-Type", "text/html")
                self.send_header("Content-Length", str(len(page)))
                self.end_headers()
                self.wfile.write(page)

            def log_message(self, *args) -> None:
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.mark.parametrize("host", ["127.0.0.1", "0.0.0.0"])
def test_a_foreign_sites_page_cannot_write(browser, served, host):
    cfg = {"host": host, "token": TOKEN} if host != "127.0.0.1" else {}
    srv, q, _ = served(1, **cfg)
    site = _ForeignSite(f"http://127.0.0.1:{srv.port}/")
    try:
        browser.get(site.url)
        wait_for(browser, lambda d: "not allowed" in d.find_element("tag name", "body").text,
                 what="the daemon's refusal")
        body = browser.find_element("tag name", "body").text
        assert "origin" in body and site.url.rstrip("/") in body
        assert q.drain() == []  # a command is queued before the reply, never after it
    finally:
        site.close()


def _orange_in_status_strip(driver) -> int:
    """Orange (STALE) pixels in the image's bottom-left status strip, as the browser shows it."""
    return driver.execute_script(
        "const img = document.getElementById('frame'), c = document.createElement('canvas');"
        "c.width = 640; c.height = 480; const g = c.getContext('2d'); g.drawImage(img, 0, 0);"
        "const d = g.getImageData(0, 450, 320, 30).data; let n = 0;"
        "for (let i = 0; i < d.length; i += 4)"
        "  if (d[i] > 150 && d[i + 1] > 50 && d[i + 1] < 0.8 * d[i] && d[i + 2] < 100) n++;"
        "return n;"
    )


def test_the_image_itself_turns_stale_when_the_data_expires(browser, served):
    srv, q, pub = served(2)
    pub.stop()
    image = scene_image(2)
    for i in range(10):  # vectors that expire 0.2 s after capture, then nothing more
        fv = make_fv(i, (scene_target(0), scene_target(1)))
        fv = dataclasses.replace(fv, t_expiry_s=fv.t_capture_s + 0.2)
        srv.publish_frame(Frame(image=image, seq=i, t_capture_s=fv.t_capture_s), fv)
    open_page(browser, srv)
    wait_for(browser, lambda d: text(d, "badge") == "STALE", what="STALE badge")
    # the last image must show too (a browser shows a stream's part once the next one comes)
    wait_for(browser, lambda d: _orange_in_status_strip(d) > 100, what="STALE drawn on the image")
