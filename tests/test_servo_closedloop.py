"""The phantom's closed-loop servo scene (``[source.phantom] scene = "servo"``).

In process: the source's simulated robot moves by a live command only (after its lag), and
stops for an expired, not valid or absent one. Through real processes: ``sonotrackd run`` on
the scene, the servo enabled by a pymodbus client (``cmd_code`` 9), the error registers
decaying towards 0 with the servo VALID bit; a target released while the probe moves: the
next frame's command (the feature log's next line) is zero and not valid.
"""

from __future__ import annotations

import dataclasses
import math
import time

import pytest
from conftest import DaemonProcess
from pymodbus.client import ModbusTcpClient

from daemon import registers as rm
from daemon.config import settings_from_dict
from daemon.features import FeatureVector, StatusFlags
from daemon.journal import json_lines
from daemon.servo import ServoCommand
from daemon.sources import build_source, describe_source

A = rm.BY_NAME
SCENE = {"source": {"kind": "phantom", "phantom": {"scene": "servo", "realtime": False,
                                                   "robot_noise_mm_s": 0.0,
                                                   "robot_noise_deg_s": 0.0}}}


def _fv(cmd: ServoCommand | None) -> FeatureVector:
    return FeatureVector(seq=1, heartbeat=1, t_capture_s=0.0, t_publish_s=0.0,
                         wall_time_s=0.0, flags=StatusFlags.RUNNING, servo=cmd)


def _source(lag: int = 2):
    settings = settings_from_dict({"source": {**SCENE["source"], "phantom": {
        **SCENE["source"]["phantom"], "robot_lag_frames": lag}}})
    source, _ = build_source(settings, paced=False)
    source.open()
    return source


@pytest.mark.unit
def test_the_probe_moves_by_the_live_command_after_its_lag_and_stops_without_one() -> None:
    source = _source(lag=2)
    try:
        first = source.read(1.0)
        assert first is not None and first.image.shape == (480, 640)
        start = source.pose
        cmd = ServoCommand(valid=True, vx_mm_s=5.0, t_s=0.0, t_expiry_s=math.inf, active=True)
        source.actuate(_fv(cmd))
        poses = []
        for _ in range(5):
            source.read(1.0)
            poses.append(source.pose)
        # read 1, 2: the lag (the robot executes what it read two reads ago); then 5 mm/s
        assert poses[0] == start and poses[1] == start
        assert poses[2].x_mm == pytest.approx(start.x_mm + 5.0 * 0.04 * math.cos(
            math.radians(start.phi_deg)))
        assert poses[4].x_mm > poses[3].x_mm > poses[2].x_mm
        for stop in (dataclasses.replace(cmd, t_expiry_s=time.monotonic() - 1.0),  # expired
                     dataclasses.replace(cmd, valid=False), None):
            source.actuate(_fv(stop))
            for _ in range(3):  # the lag drains what was read before
                source.read(1.0)
            still = source.pose
            for _ in range(3):
                source.read(1.0)
            assert source.pose == still, stop
            source.actuate(_fv(cmd))
            for _ in range(3):
                source.read(1.0)
            assert source.pose != still  # moving again: the stop was the command's
    finally:
        source.close()


@pytest.mark.unit
def test_the_scene_is_simulated_and_replay_plays_the_sequence() -> None:
    from daemon.sources import simulated

    settings = settings_from_dict(SCENE)
    assert simulated(settings)
    assert "closed-loop servo scene" in describe_source(settings)
    # replay (finite) plays the sequence it names: a closed loop has no end and no daemon
    source, _ = build_source(settings, "my.toml", paced=False, finite=True)
    assert source.name == "phantom:lateral"


# --------------------------------------------------------------------------- the daemon
def _read(c: ModbusTcpClient, start: int, count: int) -> dict:
    r = c.read_input_registers(start, count=count)
    assert not r.isError(), r
    return rm.decode_block(r.registers, start)


def _status(c: ModbusTcpClient) -> dict:
    return _read(c, rm.STATUS_BASE, rm.TARGET_BASE + rm.TARGET_STRIDE - rm.STATUS_BASE)


def _servo(c: ModbusTcpClient) -> dict:
    return _read(c, rm.SERVO_BASE, rm.SERVO_COUNT)


def _errors(st: dict) -> tuple[float, float, float]:
    return (st["t0_e_cx_mm"], st["t0_e_cy_mm"], st["t0_e_theta_mm_deg"])


def _command(c: ModbusTcpClient, cmd_id: int, code: int, target: int = 0) -> None:
    assert not c.write_register(A["cmd_target"].address, target).isError()
    assert not c.write_register(A["cmd_id"].address, cmd_id).isError()
    assert not c.write_register(A["cmd_code"].address, code).isError()


def _write_desired(c: ModbusTcpClient, cx_mm: float, cy_mm: float, theta_deg: float) -> None:
    regs = []
    for name, value in (("area_mm2", 0.0), ("cx_mm", cx_mm), ("cy_mm", cy_mm),
                        ("theta_mm_deg", theta_deg)):
        regs += rm.encode_value(A[f"t0_desired_{name}"], value)
    regs += [0b1110]  # cx, cy, theta set
    assert not c.write_registers(rm.DESIRED_BASE, regs).isError()


def _moving(line: dict) -> bool:
    s = line.get("servo") or {}
    return bool(s.get("valid")) and any(abs(s[k]) > 0.05 for k in
                                        ("vx_mm_s", "vy_mm_s", "wz_deg_s"))


def _target_valid(line: dict) -> bool:
    return any(t["target_id"] == 0 and t["valid"] for t in line["targets"])


@pytest.mark.integration
def test_run_closes_the_loop_and_a_released_target_stops_it(tmp_path) -> None:
    logs = tmp_path / "features"
    cfg = tmp_path / "sonotrack.toml"
    cfg.write_text(
        '[source]\nkind = "phantom"\n[source.phantom]\nscene = "servo"\n'
        "start_dx_mm = 6.0\nstart_dy_mm = -4.0\nstart_dtheta_deg = 12.0\n"
        "[modbus]\nstale_after_s = 5.0\n[modbus.tcp]\nport = 0\n[http]\nenabled = false\n"
        f'[feature_log]\ndirectory = "{logs}"\nflush = "every_frame"\n'
        '[servo]\ngain = "adaptive"\n')
    d = DaemonProcess(cfg, cwd=tmp_path)
    c = None
    try:
        c = ModbusTcpClient("127.0.0.1", port=d.modbus_port(), timeout=2, retries=1)
        assert c.connect()
        st = d.wait_until(lambda: (s := _status(c))["t0_flags"] & rm.TARGET_FLAG_VALID and s,
                          what="the target acquired")
        assert st["status_flags"] & StatusFlags.SIMULATED  # a phantom says so
        assert not st["status_flags"] & StatusFlags.SERVO_ACTIVE
        # s* = the home pose's view; the start is (6, -4, 12) away from it
        _write_desired(c, 19.2, 22.0, 15.0)
        _command(c, 41, rm.Command.SERVO_ENABLE)
        d.wait_until(lambda: _read(c, rm.HANDSHAKE_BASE, 4)["cmd_state"]
                     == rm.CommandState.DONE, what="SERVO_ENABLE done")
        # the servo block is read after the status block: wait for a status block of a frame
        # that already has s* (its error is then e = s - s*, not the 0 of "no s* yet")
        first = d.wait_until(lambda: _servo(c)["servo_flags"] & rm.SERVO_FLAG_VALID
                             and (s := _status(c))["t0_flags"] & rm.TARGET_FLAG_VALID
                             and s["t0_flags"] & rm.TARGET_FLAG_DESIRED_SET and s,
                             what="a valid servo command")
        e0 = _errors(first)
        assert max(abs(e0[0]), abs(e0[1])) > 2.0 and abs(e0[2]) > 4.0, e0
        # the loop closes: the probe moves by the command, the error goes to (about) 0
        near = d.wait_until(
            lambda: (s := _status(c))["t0_flags"] & rm.TARGET_FLAG_VALID and all(
                abs(e) < tol for e, tol in zip(_errors(s), (0.3, 0.3, 0.6), strict=True))
            and s, what="|e| below 0.3 mm and 0.6 deg")
        assert near["status_flags"] & StatusFlags.SERVO_ACTIVE
        # a new s* 3 mm to the right: the probe moves; the target released meanwhile
        _write_desired(c, 22.2, 22.0, 15.0)
        d.wait_until(lambda: abs(_servo(c)["servo_vx_mm_s"]) > 0.3, what="moving again")
        _command(c, 42, rm.Command.RELEASE)
        d.wait_until(lambda: not _servo(c)["servo_flags"] & rm.SERVO_FLAG_VALID,
                     what="the command not valid after the release")
        d.wait_until(lambda: _read(c, rm.HANDSHAKE_BASE, 4)["cmd_echo_id"] == 42,
                     what="RELEASE answered")
    finally:
        if c is not None:
            c.close()
        rc = d.stop()
        d.close()
    assert rc == 0, d.tail()
    frames = [r for _, r in json_lines(logs / "features.jsonl")
              if "seq" in r and r.get("targets") is not None]
    released = [k for k in range(1, len(frames))
                if _moving(frames[k - 1]) and not _target_valid(frames[k])]
    assert released, "no frame where the moving probe's target went not valid"
    for k in released:  # the very next line (the next tick) commands zero: within one period
        s = frames[k]["servo"]
        assert not s["valid"] and (s["vx_mm_s"], s["vy_mm_s"], s["wz_deg_s"]) == (0, 0, 0)
