"""Several targets end to end: ``run --seed X,Y --seed X,Y`` tracks both from the first
frames; a PLC releases one of them over Modbus and the status page's API the other, each
leaving the other target tracked; ``tracking.auto_targets = 2`` finds both balloons alone;
configured ``[[tracking.initial_targets]]`` (an ellipse and a polygon) are tracked with their
names logged; a seed outside the frame is one error line."""

from __future__ import annotations

import json
import re
import urllib.request
from pathlib import Path

import pytest
from conftest import START_TIMEOUT_S, DaemonProcess
from pymodbus.client import ModbusTcpClient

from daemon import registers as rm

pytestmark = pytest.mark.integration

A = rm.BY_NAME
#: the distractor phantom: target 0 still at (235, 235), a second balloon to its right
TARGET_XY = (235.0, 235.0)
OTHER_XY = (392.0, 235.0)
BASE_TOML = (
    '[source]\nkind = "phantom"\n[source.phantom]\nsequence = "distractor"\n'
    "[modbus.tcp]\nport = 0\n[http]\nport = 0\n[feature_log]\nenabled = false\n"
)


class Daemon:
    """The daemon with Modbus TCP and the page on free ports."""

    def __init__(self, tmp: Path, extra_toml: str = "", *args: str) -> None:
        cfg = tmp / "sonotrack.toml"
        cfg.write_text(BASE_TOML + extra_toml)
        self.process = DaemonProcess(cfg, *args, cwd=tmp)
        try:
            m = self.process.wait_for_line(re.compile(r"modbus: TCP on 127\.0\.0\.1:(\d+)"),
                                           START_TIMEOUT_S)
            h = self.process.wait_for_line(re.compile(r"status page at (http://\S+/)"),
                                           START_TIMEOUT_S)
        except AssertionError:
            self.process.close()
            raise
        self.url = h.group(1)
        self.client = ModbusTcpClient("127.0.0.1", port=int(m.group(1)), timeout=2, retries=1)
        assert self.client.connect()

    def read(self) -> dict:
        start = rm.STATUS_BASE
        count = A["t1_semi_minor_mm"].address + 2 - start
        r = self.client.read_input_registers(start, count=count)
        assert not r.isError(), r
        return rm.decode_block(r.registers, start)

    def valid(self, d: dict, n: int) -> bool:
        return bool(d[f"t{n}_flags"] & rm.TARGET_FLAG_VALID)

    def wait(self, pred, what: str, timeout_s: float = 60.0) -> dict:
        return self.process.wait_until(lambda: (lambda d: d if pred(d) else None)(self.read()),
                                       timeout_s, what)

    def close(self) -> None:
        self.client.close()
        self.process.close()


def _post(url: str, body: dict) -> int:
    req = urllib.request.Request(url, json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return r.status


def test_two_seeds_then_release_one_over_modbus_and_one_over_the_api(tmp_path: Path) -> None:
    d = Daemon(tmp_path, "[loop]\nauto_acquire = false\n", "--seed",
               f"{TARGET_XY[0]},{TARGET_XY[1]}", "--seed", f"{OTHER_XY[0]},{OTHER_XY[1]}")
    try:
        both = d.wait(lambda r: d.valid(r, 0) and d.valid(r, 1), "both seeded targets valid")
        assert abs(both["t0_cx_px"] - TARGET_XY[0]) < 5 and abs(both["t0_cy_px"] - TARGET_XY[1]) < 5
        assert both["t1_cx_px"] > both["t0_cx_px"] + 80  # the other balloon, not the same one
        log = d.process.stderr
        assert "initial target 'seed 0'" in log and "as target 1" in log

        assert not d.client.write_registers(A["cmd_code"].address,
                                            [rm.Command.RELEASE, 1]).isError()
        after = d.wait(lambda r: not d.valid(r, 1) and r["t1_state"] == 0, "target 1 released")
        assert d.valid(after, 0) and after["t0_state"] == 1
        for _ in range(5):  # and target 0 stays tracked
            assert d.valid(d.wait(lambda r: r["frame_seq"] > after["frame_seq"], "a frame"), 0)

        assert _post(d.url + "api/release", {"target_id": 0}) == 202  # accepted, queued
        d.wait(lambda r: not d.valid(r, 0) and r["t0_state"] == 0, "target 0 released")
    finally:
        d.close()


def test_auto_targets_two_finds_both_balloons(tmp_path: Path) -> None:
    d = Daemon(tmp_path, "[tracking]\nauto_targets = 2\n")
    try:
        r = d.wait(lambda r: d.valid(r, 0) and d.valid(r, 1), "two targets found", 90.0)
        xs = sorted((r["t0_cx_px"], r["t1_cx_px"]))
        assert abs(xs[0] - TARGET_XY[0]) < 8 and xs[1] > xs[0] + 80, xs
    finally:
        d.close()


def test_configured_initial_targets_ellipse_and_polygon(tmp_path: Path) -> None:
    x, y = OTHER_XY
    square = [[x - 30, y - 25], [x + 30, y - 25], [x + 30, y + 25], [x - 30, y + 25]]
    toml = (
        "[loop]\nauto_acquire = false\n"
        '[[tracking.initial_targets]]\nname = "cyst"\n'
        f"ellipse = [{TARGET_XY[0]}, {TARGET_XY[1]}, 40.0, 34.0, 0.0]\n"
        '[[tracking.initial_targets]]\nname = "vessel"\n'
        f"polygon = {json.dumps(square)}\n"
    )
    d = Daemon(tmp_path, toml)
    try:
        r = d.wait(lambda r: d.valid(r, 0) and d.valid(r, 1), "both initial targets valid")
        assert abs(r["t0_cx_px"] - TARGET_XY[0]) < 5 and abs(r["t1_cx_px"] - x) < 10
        log = d.process.stderr
        assert "initial target 'cyst': ellipse placed as target 0" in log
        assert "initial target 'vessel': polygon placed as target 1" in log
    finally:
        d.close()


def test_a_seed_outside_the_frame_is_one_error_line(tmp_path: Path) -> None:
    d = Daemon(tmp_path, "[loop]\nauto_acquire = false\n", "--seed", "5000,10")
    try:
        m = d.process.wait_for_line(re.compile(r"initial target 'seed 0' not acquired: .*"),
                                    START_TIMEOUT_S)
        assert "outside the 640x480 px frame" in m.group(0)
    finally:
        d.close()
