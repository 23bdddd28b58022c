"""The servo command end to end: ``sonotrackd run`` on the phantom, read by pymodbus's client.

The servo is off in the file; a Modbus command (``cmd_code`` 9) enables it, with s* written
into the desired registers: the velocity and its VALID bit appear in the float and the
integer blocks, SERVO_ACTIVE in the status, SERVO_VALID among the discrete inputs, the
metrics. Frozen (SIGSTOP of the daemon's main process, not of the Modbus server's), the
server zeroes the velocity at the command's own expiry (``servo.timeout_s``, sooner than the
features'); a coil disables it again. The in-process server does the same at its own clock.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import time

import pytest
from conftest import START_TIMEOUT_S, DaemonProcess, wait_until
from daemon_support import get_text, metric
from pymodbus.client import ModbusTcpClient
from test_modbus_peers import publish_and_wait, running_modbus, truth_fv

from daemon import registers as rm
from daemon.features import StatusFlags
from daemon.registers import bits
from daemon.servo import ServoCommand

pytestmark = pytest.mark.integration

A = rm.BY_NAME
SERVO_TIMEOUT_S = 0.08  # the command's own expiry, before the features' (120 ms)
INT_COUNT = rm.INT_BLOCK_END - rm.INT_STATUS_BASE


def _read(c: ModbusTcpClient, start: int, count: int) -> dict:
    r = c.read_input_registers(start, count=count)
    assert not r.isError(), r
    return rm.decode_block(r.registers, start)


def _servo(c: ModbusTcpClient) -> dict:
    return _read(c, rm.SERVO_BASE, rm.SERVO_COUNT)


def _when(read, pred):
    """A poll for ``wait_until``: what ``read()`` gave when ``pred`` holds for it, else None."""
    def poll():
        d = read()
        return d if pred(d) else None

    return poll


def _velocity(d: dict, prefix: str = "servo") -> tuple[float, float, float]:
    return tuple(d[f"{prefix}_{name}"] for name, _, _ in rm.SERVO_AXES)


def test_the_server_zeroes_the_command_at_its_own_expiry() -> None:
    with running_modbus() as (out, _q):
        host, port = out.tcp_address
        c = ModbusTcpClient(host, port=port, timeout=2, retries=0)
        assert c.connect()
        try:
            fv = truth_fv(5)
            now = time.monotonic()
            cmd = ServoCommand(valid=True, vx_mm_s=2.0, vy_mm_s=-1.0, wz_deg_s=0.5,
                               t_s=fv.t_capture_s, t_expiry_s=now + 0.3, active=True)
            fv = dataclasses.replace(fv, t_expiry_s=now + 60.0, servo=cmd,
                                     flags=fv.flags | StatusFlags.SERVO_ACTIVE)
            publish_and_wait(out, fv)
            d = _servo(c)
            if time.monotonic() < now + 0.3:  # a starved client may read after the expiry
                assert d["servo_flags"] & rm.SERVO_FLAG_VALID and _velocity(d) == (2.0, -1.0, 0.5)
            d = wait_until(_when(lambda: _servo(c), lambda x: not x["servo_flags"] & 1),
                           10.0, 0.005, "the server to zero the command")
            assert _velocity(d) == (0.0, 0.0, 0.0) and d["servo_flags"] & rm.SERVO_FLAG_ACTIVE
            ints = _read(c, rm.INT_STATUS_BASE, INT_COUNT)
            assert ints["int_status_flags"] & StatusFlags.FEATURES_VALID  # the features live on
            assert not ints["int_servo_flags"] & 1 and _velocity(ints, "int_servo") == (0, 0, 0)
            assert not c.read_discrete_inputs(bits.DI_SERVO_VALID, count=1).bits[0]
        finally:
            c.close()


class ServoDaemon:
    """The daemon on the phantom with Modbus TCP and the page on free ports, servo off. The
    phantom's "tilt": the target's centre stays put (its axis turns, not servoed on here),
    and the probe may only translate: V = -e for the centre's error e, exactly."""

    def __init__(self, tmp) -> None:
        cfg = tmp / "sonotrack.toml"
        cfg.write_text(
            "[source]\nkind = \"phantom\"\n[source.phantom]\nsequence = \"tilt\"\n"
            "[modbus]\nstale_after_s = 5.0\n[modbus.tcp]\nport = 0\n"
            "[http]\nport = 0\n[feature_log]\nenabled = false\n"
            f"[servo]\ntimeout_s = {SERVO_TIMEOUT_S}\naxes = [\"vx\", \"vy\"]\n")
        self.process = DaemonProcess(cfg, cwd=tmp)
        try:
            self.port = self.process.modbus_port()
            self.http = self.process.http_port()
        except AssertionError:
            self.process.close()
            raise
        self.client = ModbusTcpClient("127.0.0.1", port=self.port, timeout=2, retries=1)
        assert self.client.connect()

    def wait(self, read, pred, what: str, timeout_s: float = START_TIMEOUT_S) -> dict:
        return self.process.wait_until(_when(read, pred), timeout_s, what)

    def stop(self) -> int:
        self.client.close()
        try:
            return self.process.stop(timeout_s=15)
        finally:
            self.process.close()


def _status(c: ModbusTcpClient) -> dict:
    return _read(c, rm.STATUS_BASE, rm.TARGET_BASE + rm.TARGET_STRIDE - rm.STATUS_BASE)


def _write_desired(c: ModbusTcpClient, cx_mm: float, cy_mm: float) -> None:
    regs = []
    for name in ("area_mm2", "cx_mm", "cy_mm", "theta_mm_deg"):
        value = {"cx_mm": cx_mm, "cy_mm": cy_mm}.get(name, 0.0)
        regs += rm.encode_value(A[f"t0_desired_{name}"], value)
    regs += [0b0110]  # cx_mm and cy_mm set
    assert not c.write_registers(rm.DESIRED_BASE, regs).isError()


def test_enabled_by_a_command_read_by_pymodbus_zero_when_frozen_disabled_by_a_coil(
        tmp_path) -> None:
    d = ServoDaemon(tmp_path)
    c = d.client
    try:
        st = d.wait(lambda: _status(c), lambda x: x["t0_flags"] & rm.TARGET_FLAG_VALID,
                    "a valid target")
        assert not st["status_flags"] & StatusFlags.SERVO_ACTIVE  # off in the file
        _write_desired(c, st["t0_cx_mm"] + 2.0, st["t0_cy_mm"] - 1.5)
        assert _servo(c)["servo_flags"] == 0
        # enable: cmd_id, then cmd_code 9; the handshake says DONE
        assert not c.write_register(A["cmd_id"].address, 901).isError()
        assert not c.write_register(A["cmd_code"].address, rm.Command.SERVO_ENABLE).isError()
        d.wait(lambda: _read(c, rm.HANDSHAKE_BASE, 4),
               lambda x: (x["cmd_echo_id"], x["cmd_state"]) == (901, rm.CommandState.DONE),
               "the command DONE")
        # e = s - s* = (-2, +1.5) mm (probe frame, no flip); L = -I on (vx, vy), lambda = 1/s:
        # V = -L+ e = (-2, +1.5) mm/s once the acceleration limit has ramped it up
        on = d.wait(lambda: _servo(c), lambda x: x["servo_flags"] & rm.SERVO_FLAG_VALID
                    and abs(x["servo_vx_mm_s"] + 2.0) < 0.3
                    and abs(x["servo_vy_mm_s"] - 1.5) < 0.3, "V = (-2, 1.5, 0)")
        assert on["servo_flags"] & rm.SERVO_FLAG_ACTIVE and on["servo_wz_deg_s"] == 0.0
        assert _status(c)["status_flags"] & StatusFlags.SERVO_ACTIVE
        ints = d.wait(lambda: _read(c, rm.INT_STATUS_BASE, INT_COUNT),
                      lambda x: x["int_servo_flags"] & rm.SERVO_FLAG_VALID, "the integer block")
        assert ints["int_servo_vx_mm_s"] < 0 < ints["int_servo_vy_mm_s"]
        d.wait(lambda: {"di": c.read_discrete_inputs(0, count=bits.DISCRETE_INPUT_COUNT).bits},
               lambda x: x["di"][bits.DI_SERVO_VALID] and x["di"][12], "SERVO_VALID, ACTIVE")
        m = d.wait(lambda: {"m": get_text(d.http, "/metrics")},
                   lambda x: metric(x["m"], "sonotrack_servo_valid") == 1.0, "the metric")["m"]
        assert metric(m, "sonotrack_servo_velocity_mm_per_second", 'axis="vx"') < 0

        # frozen: the server zeroes the command at its own expiry, on its own clock
        os.kill(d.process.proc.pid, signal.SIGSTOP)
        t_stopped = time.monotonic()  # every command it holds was captured before this
        try:
            reads = []
            while time.monotonic() < t_stopped + 0.5:
                t_sent = time.monotonic()
                reads.append((t_sent, _read(c, rm.INT_STATUS_BASE, INT_COUNT), _servo(c)))
        finally:
            os.kill(d.process.proc.pid, signal.SIGCONT)
        late = [r for r in reads if r[0] >= t_stopped + SERVO_TIMEOUT_S + 0.002]
        assert late, "no read during the freeze"
        for _t, ints, floats in late:
            assert not ints["int_servo_flags"] & 1 and _velocity(ints, "int_servo") == (0, 0, 0)
            assert not floats["servo_flags"] & 1 and _velocity(floats) == (0.0, 0.0, 0.0)
            assert floats["servo_flags"] & rm.SERVO_FLAG_ACTIVE  # still enabled, not valid
        d.wait(lambda: _servo(c), lambda x: x["servo_flags"] & 1, "valid again after SIGCONT")

        # a coil disables it
        coil = {k.name: k.address for k in bits.COILS}["SERVO_DISABLE"]
        assert not c.write_coil(coil, True).isError()
        off = d.wait(lambda: _servo(c), lambda x: not x["servo_flags"] & rm.SERVO_FLAG_ACTIVE,
                     "the servo disabled")
        assert off["servo_flags"] == 0 and _velocity(off) == (0.0, 0.0, 0.0)
        assert not _status(c)["status_flags"] & StatusFlags.SERVO_ACTIVE
    finally:
        rc = d.stop()
    assert rc == 0, d.process.tail()
