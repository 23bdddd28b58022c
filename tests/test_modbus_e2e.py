"""End to end: ``sonotrackd run`` on the phantom as a real process, read by real peers.

pymodbus's client reads values that track the phantom's ground truth; mbpoll writes commands
that change the daemon's state (pause, resume, desired features) and gets exception 03 for an
out-of-range value; a pyserial reader on a socat pty pair decodes the serial stream; when the
source ends the valid bit goes down while the heartbeat keeps counting.
"""

from __future__ import annotations

import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
import serial
from conftest import START_TIMEOUT_S, DaemonProcess
from pymodbus.client import ModbusTcpClient
from test_modbus_peers import need_mbpoll, need_socat, start_socat, stop_socat

from daemon import registers as rm
from daemon.drivers.phantom import sequence_truth
from daemon.drivers.serial import read_binary
from daemon.features import StatusFlags

pytestmark = [need_mbpoll, need_socat]

A = rm.BY_NAME
VALID = StatusFlags.FEATURES_VALID


class Daemon:
    """``python -m daemon run --config FILE`` with Modbus TCP on a free port, read by a
    pymodbus client (the process itself is the shared ``DaemonProcess``)."""

    def __init__(self, tmp: Path, extra_toml: str = "", loop: bool = True) -> None:
        cfg = tmp / "sonotrack.toml"
        cfg.write_text(
            "[source]\nkind = \"phantom\"\n[source.phantom]\nsequence = \"lateral\"\n"
            f"loop = {'true' if loop else 'false'}\n"
            "[modbus]\nstale_after_s = 0.5\n[modbus.tcp]\nport = 0\n"
            "[http]\nenabled = false\n[feature_log]\nenabled = false\n" + extra_toml
        )
        self.process = DaemonProcess(cfg, cwd=tmp)
        self.proc = self.process.proc
        try:
            m = self.process.wait_for_line(re.compile(r"modbus: TCP on 127\.0\.0\.1:(\d+)"),
                                           START_TIMEOUT_S)
        except AssertionError:
            self.process.close()
            raise
        self.port = int(m.group(1))
        self.client = ModbusTcpClient("127.0.0.1", port=self.port, timeout=2, retries=1)
        assert self.client.connect()

    def log(self) -> str:
        return self.process.stderr

    def read(self, start: int = rm.STATUS_BASE, count: int = 64) -> dict:
        r = self.client.read_input_registers(start, count=count)
        assert not r.isError(), r
        return rm.decode_block(r.registers, start)

    def wait(self, pred, timeout_s: float, what: str) -> dict:
        def matching() -> dict | None:
            d = self.read()
            return d if pred(d) else None

        return self.process.wait_until(matching, timeout_s, what)

    def mbpoll(self, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            # -o 10: wait up to 10 s for an answer (1 s by default; too short on a loaded machine)
            ["mbpoll", "-m", "tcp", "-p", str(self.port), "-a", "1", "-0", "-1", "-o", "10",
             *args],
            capture_output=True, text=True, timeout=20,
        )

    def stop(self) -> int:
        self.client.close()
        try:
            return self.process.stop(timeout_s=15)
        finally:
            self.process.close()


class SerialReader(threading.Thread):
    def __init__(self, path: str) -> None:
        super().__init__(daemon=True)
        self.port = serial.Serial(path, 115200, timeout=0.02)
        self.telegrams: list = []
        self.bad = 0
        self.stop_flag = threading.Event()

    def run(self) -> None:
        buf = bytearray()
        while not self.stop_flag.is_set():
            buf += self.port.read(4096)
            good, bad = read_binary(buf)
            self.telegrams += good
            self.bad += bad
        self.port.close()


def test_daemon_values_track_truth_and_mbpoll_commands_change_its_state(tmp_path) -> None:
    a, b = tmp_path / "serA", tmp_path / "serB"
    socat = start_socat(a, b)
    reader = SerialReader(str(b))
    reader.start()
    d = Daemon(tmp_path, f"[serial]\nenabled = true\nport = \"{a}\"\n")
    try:
        d.wait(lambda x: x["status_flags"] & VALID and x["t0_flags"] & 1, START_TIMEOUT_S,
               "valid features")
        # values track the phantom's ground truth, the heartbeat counts
        checked, errors_px, offsets_mm = 0, [], []
        t0 = time.monotonic()  # 2 s of reads, longer (20 s at most) until 10 were valid
        while time.monotonic() < t0 + 2.0 or (checked < 10 and time.monotonic() < t0 + 20.0):
            x = d.read()
            if x["status_flags"] & VALID and x["t0_flags"] & 1:
                truth = sequence_truth("lateral", x["frame_seq"] % 100)[0]
                errors_px.append(max(abs(x["t0_cx_px"] - truth.cx_px),
                                     abs(x["t0_cy_px"] - truth.cy_px)))
                assert x["t0_area_px"] == pytest.approx(truth.area_px, rel=0.15)
                # mm at 0.1 mm/px from the image area's origin: a constant offset from px
                offsets_mm.append(x["t0_cx_mm"] - 0.1 * x["t0_cx_px"])
                checked += 1
            time.sleep(0.05)
        assert checked >= 10
        assert max(offsets_mm) - min(offsets_mm) < 0.01
        errors_px.sort()
        assert errors_px[len(errors_px) // 2] < 3.0, errors_px  # median centre error, px
        hb0 = d.read()["heartbeat"]
        x = d.wait(lambda x: (x["heartbeat"] - hb0) % 65536 >= 3, 20.0, "three heartbeats")
        assert (x["heartbeat"] - hb0) % 65536 >= 3
        # mbpoll: pause -> PAUSED, not valid, zeros; resume -> valid again
        r = d.mbpoll("-t", "4", "-r", "1000", "127.0.0.1", str(int(rm.Command.PAUSE)))
        assert r.returncode == 0, r.stdout + r.stderr
        x = d.wait(lambda x: x["status_flags"] & StatusFlags.PAUSED, 20.0, "PAUSED")
        x = d.wait(lambda x: not x["status_flags"] & VALID, 20.0, "valid down when paused")
        assert x["t0_cx_px"] == 0.0 and x["commands_accepted"] == 1
        r = d.mbpoll("-t", "4", "-r", "1000", "127.0.0.1", str(int(rm.Command.RESUME)))
        assert r.returncode == 0, r.stdout + r.stderr
        d.wait(lambda x: x["status_flags"] & VALID and not x["status_flags"] & StatusFlags.PAUSED,
               20.0, "valid after resume")
        # desired cx_mm for target 0 -> the error e = s - s* is published
        s_star = 28.0
        r = d.mbpoll("-t", "4:float", "-B", "-r", str(A["t0_desired_cx_mm"].address),
                     "127.0.0.1", str(s_star))
        assert r.returncode == 0, r.stdout + r.stderr
        r = d.mbpoll("-t", "4", "-r", str(A["t0_desired_mask"].address), "127.0.0.1", "2")
        assert r.returncode == 0, r.stdout + r.stderr
        x = d.wait(lambda x: x["t0_flags"] & rm.TARGET_FLAG_DESIRED_SET and x["t0_flags"] & 1,
                   20.0, "DESIRED_SET")
        assert x["t0_e_cx_mm"] == pytest.approx(x["t0_cx_mm"] - s_star, abs=1e-3)
        # out of range: exception 03, nothing changes
        before = d.read()["commands_accepted"]
        r = d.mbpoll("-t", "4", "-r", "1000", "127.0.0.1", "99")
        assert r.returncode != 0 and "Illegal data value" in r.stdout + r.stderr
        assert d.read()["commands_accepted"] == before
        # the refused write changed nothing: tracking goes on (a frame may dip under load)
        d.wait(lambda x: x["status_flags"] & VALID, 20.0, "still tracking after the refusal")
    finally:
        rc = d.stop()
        reader.stop_flag.set()
        reader.join(timeout=5)
        stop_socat(socat)
    assert rc == 0, d.log()[-2000:]
    # the serial stream: every telegram intact, no heartbeat missing while the port kept up
    # (a telegram sent again at its expiry, not valid, repeats its heartbeat: nothing new)
    tgs = reader.telegrams
    hbs = [t.heartbeat for i, t in enumerate(tgs) if i == 0 or t.heartbeat != tgs[i - 1].heartbeat]
    assert len(hbs) > 50 and reader.bad == 0
    assert all((b2 - b1) % 65536 == 1 for b1, b2 in zip(hbs, hbs[1:], strict=False)), hbs[:20]
    assert any(t.targets and t.targets[0].flags & 1 for t in reader.telegrams)


def test_valid_bit_goes_down_when_the_source_stops(tmp_path) -> None:
    d = Daemon(tmp_path, loop=False)  # the lateral sequence ends after 100 frames (4 s)
    try:
        d.wait(lambda x: x["status_flags"] & VALID, START_TIMEOUT_S, "valid features")
        # counted in the loop's own periods (heartbeats), not in the wall clock of a loaded
        # machine: valid goes down within 1.5 s of frames at 25 fps (37 periods)
        last_seq, hb_last_new = None, d.read()["heartbeat"]
        t_give_up = time.monotonic() + 60.0  # the sequence itself lasts 4 s
        while True:
            x = d.read()
            assert time.monotonic() < t_give_up, f"valid never went down at the end; last {x}"
            if x["frame_seq"] != last_seq:
                last_seq, hb_last_new = x["frame_seq"], x["heartbeat"]
            if not x["status_flags"] & VALID:
                if last_seq == 99:  # the source ended (earlier, under load, a frame can expire)
                    break
                time.sleep(0.01)
                continue
            assert (x["heartbeat"] - hb_last_new) % 65536 < 37, "valid bit stayed up without frames"
            assert time.monotonic() < t_give_up, f"valid never went down; last {x}"
            time.sleep(0.01)
        assert last_seq == 99
        assert x["t0_flags"] & 1 == 0 and x["t0_cx_px"] == 0.0
        hb = x["heartbeat"]
        x = d.wait(lambda x: (x["heartbeat"] - hb) % 65536 >= 3, 20.0, "three heartbeats")
        assert (x["heartbeat"] - hb) % 65536 >= 3, "the heartbeat stopped with the source"
        assert x["status_flags"] & StatusFlags.DATA_STALE and not x["status_flags"] & VALID
    finally:
        rc = d.stop()
    assert rc == 0, d.log()[-2000:]


def test_select_profile_over_modbus_changes_the_mm_scale(tmp_path) -> None:
    """Profiles are offered by index (sorted names); selecting one rescales mm at once."""
    d = Daemon(
        tmp_path,
        "[calibration.profiles.default]\nsx_mm_per_px = 0.1\nsy_mm_per_px = 0.1\n"
        "[calibration.profiles.deep]\nsx_mm_per_px = 0.2\nsy_mm_per_px = 0.25\n",
    )
    try:
        x = d.wait(lambda x: x["status_flags"] & VALID, START_TIMEOUT_S, "valid features")
        assert x["profile_index"] == 1  # sorted: deep, default
        r = d.client.write_register(A["cmd_profile"].address, 0)
        assert not r.isError(), r
        r = d.client.write_register(A["cmd_code"].address, int(rm.Command.SELECT_PROFILE))
        assert not r.isError(), r
        x = d.wait(lambda x: x["profile_index"] == 0 and x["status_flags"] & VALID, 20.0, "deep")
        area_ratio = x["t0_area_mm2"] / x["t0_area_px"]
        assert area_ratio == pytest.approx(0.2 * 0.25, rel=1e-4)
        # an index past the list is refused with exception 03 and nothing changes
        r = d.client.write_register(A["cmd_profile"].address, 7)
        r = d.client.write_register(A["cmd_code"].address, int(rm.Command.SELECT_PROFILE))
        assert r.isError() and r.exception_code == 3
        assert d.read()["profile_index"] == 0
    finally:
        rc = d.stop()
    assert rc == 0, d.log()[-2000:]


def test_reload_publishes_the_new_configuration_checksum(tmp_path) -> None:
    d = Daemon(tmp_path)
    try:
        x0 = d.read(0, 16)
        cfg = tmp_path / "sonotrack.toml"
        cfg.write_text(cfg.read_text() + "[calibration.profiles.default]\nsx_mm_per_px = 0.2\n")
        d.proc.send_signal(signal.SIGHUP)
        d.process.wait_until(
            lambda: d.read(0, 16)["config_checksum"] != x0["config_checksum"], 20.0,
            "the checksum to change after reload", 0.05,
        )
        assert "configuration reloaded" in d.log()
    finally:
        rc = d.stop()
    assert rc == 0, d.log()[-2000:]


def test_coils_pause_and_resume_the_daemon_and_discrete_inputs_follow(tmp_path) -> None:
    """mbpoll writes coil 0 (pause) and coil 1 (resume); pymodbus and mbpoll read the status
    bits as discrete inputs, which agree with the status register of the same read's frame."""
    from daemon.registers import bits

    paused_di = StatusFlags.PAUSED.bit_length() - 1
    valid_di = StatusFlags.FEATURES_VALID.bit_length() - 1
    d = Daemon(tmp_path)
    try:
        d.wait(lambda x: x["status_flags"] & VALID and x["t0_flags"] & 1, START_TIMEOUT_S,
               "valid features")

        def inputs() -> list[bool]:
            r = d.client.read_discrete_inputs(0, count=bits.DISCRETE_INPUT_COUNT)
            assert not r.isError(), r
            return r.bits[: bits.DISCRETE_INPUT_COUNT]

        d.process.wait_until(lambda: inputs()[valid_di] and inputs()[bits.DI_VALID_BASE], 20.0,
                             "VALID as discrete inputs")
        r = d.mbpoll("-t", "0", "-r", "0", "127.0.0.1", "1")  # coil 0 ON: pause
        assert r.returncode == 0, r.stdout + r.stderr
        di = d.process.wait_until(lambda: (x := inputs())[paused_di] and not x[valid_di] and x,
                                  20.0, "PAUSED up, VALID down as discrete inputs")
        assert not di[bits.DI_VALID_BASE]
        r = d.mbpoll("-t", "1", "-r", str(paused_di), "127.0.0.1")
        assert r.returncode == 0 and f"[{paused_di}]: \t1" in r.stdout, r.stdout + r.stderr
        assert d.read()["commands_accepted"] == 1
        assert d.read()["last_command"] == rm.Command.PAUSE
        r = d.mbpoll("-t", "0", "-r", "1", "127.0.0.1", "1")  # coil 1 ON: resume
        assert r.returncode == 0, r.stdout + r.stderr
        d.process.wait_until(lambda: (x := inputs())[valid_di] and not x[paused_di], 20.0,
                             "valid again after resume")
    finally:
        rc = d.stop()
    assert rc == 0, d.log()[-2000:]
