"""The page's servo buttons in headless Chromium: "Servo on" sends SetServo(True), the row
shows the command the server publishes, "Servo off" sends SetServo(False)."""

from __future__ import annotations

import dataclasses
import threading

import pytest
from conftest import wait_until
from http_support import (
    browser_available,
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
from daemon.features import StatusFlags
from daemon.frames import Frame
from daemon.servo import ServoCommand

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(browser_available() is not None,
                                 reason=str(browser_available()))]


class Publisher:
    """One target at 25 fps; with the servo ``on``, a valid command (1.5, -0.5, 2) rides on
    every vector and SERVO_ACTIVE is set."""

    def __init__(self, srv: StatusServer) -> None:
        self.srv, self.on = srv, False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        i, image = 0, scene_image(1)
        while not self._stop.is_set():
            fv = make_fv(i, (scene_target(0),))
            if self.on:
                c = ServoCommand(valid=True, vx_mm_s=1.5, vy_mm_s=-0.5, wz_deg_s=2.0,
                                 t_s=fv.t_capture_s, t_expiry_s=fv.t_capture_s + 60.0,
                                 active=True)
                fv = dataclasses.replace(fv, servo=c,
                                         flags=fv.flags | StatusFlags.SERVO_ACTIVE)
            self.srv.publish_frame(Frame(image=image, seq=i, t_capture_s=fv.t_capture_s), fv)
            i += 1
            self._stop.wait(0.04)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def _enabled(driver, element_id: str) -> bool:
    return driver.execute_script(f"return !document.getElementById('{element_id}').disabled")


def test_the_servo_buttons_send_the_command_and_the_row_shows_it() -> None:
    driver = start_browser(1280, 800)
    srv = StatusServer(HttpConfig(port=0))
    q = cmd.CommandQueue()
    srv.start(q)
    pub = Publisher(srv)
    try:
        open_page(driver, srv)
        wait_for(driver, lambda d: text(d, "servo") == "off", what="servo off")
        assert _enabled(driver, "btn-servo-on") and not _enabled(driver, "btn-servo-off")
        driver.find_element("id", "btn-servo-on").click()
        assert wait_until(q.drain, 20.0, 0.02, "the page's command") == [cmd.SetServo(True)]
        pub.on = True  # the loop would now attach its command
        wait_for(driver, lambda d: text(d, "servo").startswith("on, 1.50, -0.50 mm/s, 2.00"),
                 what="the command shown")
        assert _enabled(driver, "btn-servo-off") and not _enabled(driver, "btn-servo-on")
        driver.find_element("id", "btn-servo-off").click()
        assert wait_until(q.drain, 20.0, 0.02, "the page's command") == [cmd.SetServo(False)]
    finally:
        pub.stop()
        srv.stop()
        stop_browser(driver)
