"""mbpoll (a third-party Modbus master, Debian package) against ModbusOutput: float reads over
TCP and over RTU through a socat pty pair, command writes, refused writes."""

from __future__ import annotations

import re
import subprocess

import pytest
from conftest import wait_until
from test_modbus_peers import (
    expected_values,
    need_mbpoll,
    need_socat,
    pty_pair,
    publish_and_wait,
    running_modbus,
    truth_fv,
)

from daemon import commands as cmds
from daemon import registers as rm
from daemon.features import StatusFlags

pytestmark = need_mbpoll
A = rm.BY_NAME


def mbpoll(*args: str, timeout_s: float = 20) -> subprocess.CompletedProcess:
    return subprocess.run(["mbpoll", *args], capture_output=True, text=True, timeout=timeout_s)


def tcp_args(out, *args: str) -> list[str]:
    host, port = out.tcp_address
    # -o 10: wait up to 10 s for an answer (1 s by default; too short on a loaded machine)
    return ["-m", "tcp", "-p", str(port), "-a", "1", "-0", "-1", "-o", "10", *args, host]


def floats(stdout: str) -> dict[int, float]:
    """mbpoll's '[46]: 	123.4' lines -> {46: 123.4}."""
    return {int(a): float(v) for a, v in re.findall(r"^\[(\d+)\]:\s+(\S+)", stdout, re.M)}


def test_mbpoll_reads_feature_floats_over_tcp_big_endian() -> None:
    with running_modbus() as (out, _q):
        publish_and_wait(out, truth_fv(321))
        base = A["t1_area_px"].address
        r = mbpoll(*tcp_args(out, "-t", "3:float", "-B", "-r", str(base), "-c", "13"))
        assert r.returncode == 0, r.stdout + r.stderr
        got = floats(r.stdout)
        want = expected_values(321, 1)
        for i, v in enumerate(want):
            assert got[base + 2 * i] == pytest.approx(v, rel=1e-5, abs=1e-4)
        # the holding mirror (FC03) gives the same floats
        r = mbpoll(*tcp_args(out, "-t", "4:float", "-B", "-r", str(base), "-c", "13"))
        assert floats(r.stdout) == got
        r = mbpoll(*tcp_args(out, "-t", "3:int", "-B", "-r", str(A["frame_seq"].address)))
        assert list(floats(r.stdout).values()) == [321]


def test_mbpoll_default_word_swap_matches_cdab() -> None:
    with running_modbus({"word_order": "CDAB"}) as (out, _q):
        publish_and_wait(out, truth_fv(7))
        r = mbpoll(*tcp_args(out, "-t", "3:float", "-r", str(A["float_check"].address)))
        assert list(floats(r.stdout).values()) == [rm.FLOAT_CHECK_VALUE]


def test_mbpoll_writes_a_command_and_an_out_of_range_value_is_refused() -> None:
    with running_modbus() as (out, q):
        x = A["cmd_x_px"].address
        r = mbpoll(*tcp_args(out, "-t", "4:float", "-B", "-r", str(x)), "210.5", "99.25")
        assert r.returncode == 0, r.stdout + r.stderr
        r = mbpoll(*tcp_args(out, "-t", "4", "-r", "1000"), str(int(rm.Command.ACQUIRE_SEED)))
        assert r.returncode == 0, r.stdout + r.stderr
        assert q.drain() == [cmds.AcquireSeed(x_px=210.5, y_px=99.25, target_id=None)]
        # out of range: exception 03, nothing changes, nothing queued
        r = mbpoll(*tcp_args(out, "-t", "4:float", "-B", "-r", str(x)), "--", "-5")
        assert r.returncode != 0 and "Illegal data value" in r.stdout + r.stderr
        r = mbpoll(*tcp_args(out, "-t", "4", "-r", "1000"), "77")
        assert r.returncode != 0 and "Illegal data value" in r.stdout + r.stderr
        r = mbpoll(*tcp_args(out, "-t", "4:float", "-B", "-r", str(x), "-c", "2"))
        assert list(floats(r.stdout).values()) == [210.5, 99.25]
        assert q.drain() == []
        # the read-only mirror: exception 02
        r = mbpoll(*tcp_args(out, "-t", "4", "-r", str(A["heartbeat"].address)), "1")
        assert r.returncode != 0 and "Illegal data address" in r.stdout + r.stderr
        r = mbpoll(*tcp_args(out, "-t", "3", "-r", "500"))
        assert r.returncode != 0 and "Illegal data address" in r.stdout + r.stderr


@need_socat
def test_mbpoll_over_rtu_through_a_socat_pty_pair(tmp_path) -> None:
    with pty_pair(tmp_path) as (server_end, client_end, _p):
        overrides = {"tcp": {"enabled": False},
                     "rtu": {"enabled": True, "port": server_end, "parity": "N"}}
        with running_modbus(overrides) as (out, q):
            publish_and_wait(out, truth_fv(55))
            rtu = ["-m", "rtu", "-b", "19200", "-P", "none", "-a", "1", "-0", "-1", "-o", "10"]
            base = A["t0_cx_px"].address
            r = mbpoll(*rtu, "-t", "3:float", "-B", "-r", str(base), "-c", "2", client_end)
            assert r.returncode == 0, r.stdout + r.stderr
            got = list(floats(r.stdout).values())
            assert got == pytest.approx(list(expected_values(55, 0)[1:3]), rel=1e-5)
            publish_and_wait(out, truth_fv(56))
            r = mbpoll(*rtu, "-t", "3:int", "-B", "-r", str(A["frame_seq"].address), client_end)
            assert list(floats(r.stdout).values()) == [56]
            r = mbpoll(*rtu, "-t", "4", "-r", "1000", client_end, str(int(rm.Command.PAUSE)))
            assert r.returncode == 0, r.stdout + r.stderr
            assert q.drain() == [cmds.Pause()]
            r = mbpoll(*rtu, "-t", "4", "-r", "1000", client_end, "500")
            assert "Illegal data value" in r.stdout + r.stderr and q.drain() == []
            # another unit id on the line: no answer (a timeout), and we still serve ours
            r = mbpoll("-m", "rtu", "-b", "19200", "-P", "none", "-a", "7", "-0", "-1", "-o",
                       "0.3", "-t", "3", "-r", "0", client_end)
            assert r.returncode != 0
            r = mbpoll(*rtu, "-t", "3", "-r", str(A["map_version"].address), client_end)
            assert list(floats(r.stdout).values()) == [rm.MAP_VERSION]


@need_socat
def test_rtu_adapter_that_disappears_is_reopened(tmp_path) -> None:
    import time

    from test_modbus_peers import start_socat, stop_socat

    a, b = tmp_path / "rtuA", tmp_path / "rtuB"
    proc = start_socat(a, b)
    overrides = {"tcp": {"enabled": False},
                 "rtu": {"enabled": True, "port": str(a), "parity": "N"}}
    rtu = ["-m", "rtu", "-b", "19200", "-P", "none", "-a", "1", "-0", "-1", "-o", "3",
           "-t", "3", "-r", str(A["map_version"].address), str(b)]
    try:
        with running_modbus(overrides) as (out, _q):
            assert mbpoll(*rtu).returncode == 0
            stop_socat(proc)  # the USB adapter is pulled out
            time.sleep(0.5)
            proc = start_socat(a, b)  # and plugged in again
            tries: list = []

            def served_again():
                tries.append(mbpoll(*rtu))
                return tries[-1].returncode == 0

            wait_until(served_again, 30.0, 0.2, "an answer after the adapter came back")
            r = tries[-1]
            assert r.returncode == 0, "not served again after the adapter came back"
            assert list(floats(r.stdout).values()) == [rm.MAP_VERSION]
    finally:
        stop_socat(proc)


# --------------------------------------------------------------------------- PLC conventions
def ints16(stdout: str, signed: bool = True) -> dict[int, int]:
    """mbpoll's 16-bit lines, '[241]: 	65036 (-500)' or '[234]: 	3975' -> the values as
    int16 (mbpoll's number in brackets) or, ``signed`` False, as uint16."""
    out = {}
    for a, raw, neg in re.findall(r"^\[(\d+)\]:\s+(\d+)(?: \((-?\d+)\))?", stdout, re.M):
        out[int(a)] = int(neg) if neg and signed else int(raw)
    return out


def test_mbpoll_reads_the_integer_block_as_signed_16_bit_values() -> None:
    from test_modbus_peers import truth_target

    t0 = truth_target(321, 0)
    with running_modbus() as (out, _q):
        publish_and_wait(out, truth_fv(321, desired={0: {"cx_mm": t0.cx_mm + 5.0}}))
        base = rm.INT_TARGET_BASE
        r = mbpoll(*tcp_args(out, "-t", "3", "-r", str(base), "-c", str(rm.INT_TARGET_STRIDE)))
        assert r.returncode == 0, r.stdout + r.stderr
        got = ints16(r.stdout)
        assert got[A["int_t0_frame_seq"].address] == 321
        assert got[A["int_t0_flags"].address] & rm.TARGET_FLAG_VALID
        for name in ("cx_px", "cy_px", "theta_deg", "cx_mm", "cy_mm", "theta_mm_deg",
                     "semi_major_mm", "eccentricity"):
            f = A[f"int_t0_{name}"]
            assert got[f.address] * f.scale == pytest.approx(getattr(t0, name), abs=f.scale)
        f = A["int_t0_e_cx_mm"]
        assert got[f.address] == -500  # -5.00 mm, a negative int16
        # the int32 area with mbpoll's 32-bit integer type (big endian: ABCD)
        f = A["int_t0_area_mm2"]
        r = mbpoll(*tcp_args(out, "-t", "3:int", "-B", "-r", str(f.address)))
        assert list(floats(r.stdout).values()) == [round(t0.area_mm2 / f.scale)]
        # the same through the holding mirror (FC03), as controllers that only read those
        r = mbpoll(*tcp_args(out, "-t", "4", "-r", str(base), "-c", str(rm.INT_TARGET_STRIDE)))
        assert ints16(r.stdout) == got


def _tilt_daemon(tmp_path, extra: str = ""):
    """sonotrackd on the phantom's 'tilt' sequence (the target stays at (304, 245) px), no
    automatic acquisition, Modbus on a free port: (process, port)."""
    from conftest import START_TIMEOUT_S, DaemonProcess

    cfg = tmp_path / "sonotrack.toml"
    cfg.write_text(
        "[source]\nkind = \"phantom\"\n[source.phantom]\nsequence = \"tilt\"\n"
        "[loop]\nauto_acquire = false\n[modbus.tcp]\nport = 0\n"
        "[http]\nenabled = false\n[feature_log]\nenabled = false\n" + extra)
    d = DaemonProcess(cfg, cwd=tmp_path)
    try:
        m = d.wait_for_line(re.compile(r"modbus: TCP on 127\.0\.0\.1:(\d+)"), START_TIMEOUT_S)
    except AssertionError:
        d.close()
        raise
    return d, int(m.group(1))


def _mb(port: int, *args: str, write: tuple[int, ...] = ()) -> subprocess.CompletedProcess:
    """mbpoll against the daemon: a read (``args``), or a write of ``write`` from ``-r``."""
    return mbpoll("-m", "tcp", "-p", str(port), "-a", "1", "-0", "-1", "-o", "10", *args,
                  "127.0.0.1", *map(str, write))


def _command(port: int, cmd_id: int, code: int) -> None:
    """The id first (FC06 at 1013), then the code alone (FC06 at 1000), as a PLC may."""
    for address, value in ((A["cmd_id"].address, cmd_id), (A["cmd_code"].address, code)):
        r = _mb(port, "-t", "4", "-r", str(address), write=(int(value),))
        assert r.returncode == 0, r.stdout + r.stderr


def _wait_state(d, port: int, cmd_id: int, timeout_s: float = 20.0) -> tuple[int, ...]:
    """Poll the handshake with mbpoll until cmd_id is DONE or FAILED: (id, code, state,
    reason)."""
    S = rm.CommandState

    def ended():
        r = _mb(port, "-t", "3", "-r", str(rm.HANDSHAKE_BASE), "-c", "4", "-1")
        v = tuple(ints16(r.stdout, signed=False).values())
        return v if len(v) == 4 and v[0] == cmd_id and v[2] in (S.DONE, S.FAILED) else None

    return d.wait_until(ended, timeout_s, f"command {cmd_id} to end")


def test_mbpoll_drives_the_command_handshake_of_a_running_daemon(tmp_path) -> None:
    S, F = rm.CommandState, cmds.Failure
    d, port = _tilt_daemon(tmp_path)
    try:
        # before the first frame an acquisition fails with NO_FRAME: wait for frames
        def frames() -> bool:
            r = _mb(port, "-t", "3", "-r", str(A["int_status_flags"].address), "-1")
            v = list(ints16(r.stdout, signed=False).values())
            return bool(v) and bool(v[0] & StatusFlags.SOURCE_OK)

        d.wait_until(frames, 30.0, "frames (SOURCE_OK)")
        seed = rm.encode_value(A["cmd_x_px"], 304.0) + rm.encode_value(A["cmd_y_px"], 245.0)
        # one FC16 1000..1013: ACQUIRE_SEED into slot 0 at the target, id 11 (a PLC retries
        # with a new id when it fails: on a loaded machine the worker may drop a job over its
        # 1 s budget)
        for cmd_id in (11, 111, 211):
            values = [int(rm.Command.ACQUIRE_SEED), 0, *seed] + [0] * 7 + [cmd_id]
            r = _mb(port, "-t", "4", "-r", "1000", write=tuple(values))
            assert r.returncode == 0, r.stdout + r.stderr
            state = _wait_state(d, port, cmd_id)
            if state[2] == S.DONE:
                break
            assert state == (cmd_id, rm.Command.ACQUIRE_SEED, S.FAILED, F.NOT_FOUND)
        assert state == (cmd_id, rm.Command.ACQUIRE_SEED, S.DONE, 0)
        # the target is tracked: its integer block becomes valid near the seed
        def tracked():
            r = _mb(port, "-t", "3", "-r", str(rm.INT_TARGET_BASE), "-c", "8", "-1")
            v = ints16(r.stdout)
            return v if v and v[A["int_t0_flags"].address] & rm.TARGET_FLAG_VALID else None

        v = d.wait_until(tracked, 20.0, "target 0 valid in the integer block")
        assert abs(v[A["int_t0_cx_px"].address] * 0.1 - 304.0) < 10.0
        assert abs(v[A["int_t0_cy_px"].address] * 0.1 - 245.0) < 10.0
        # a seed where there is nothing to acquire: FAILED, NOT_FOUND (id written first)
        empty = rm.encode_value(A["cmd_x_px"], 5.0) + rm.encode_value(A["cmd_y_px"], 5.0)
        assert _mb(port, "-t", "4", "-r", "1001", write=(1, *empty)).returncode == 0
        _command(port, 12, rm.Command.ACQUIRE_SEED)
        assert _wait_state(d, port, 12) == (12, rm.Command.ACQUIRE_SEED, S.FAILED,
                                            F.NOT_FOUND)
        # stopping a recording that is not running: FAILED, WRONG_STATE; the next clears it
        _command(port, 13, rm.Command.STOP_RECORDING)
        assert _wait_state(d, port, 13) == (13, rm.Command.STOP_RECORDING, S.FAILED,
                                            F.WRONG_STATE)
        _command(port, 14, rm.Command.PAUSE)
        assert _wait_state(d, port, 14) == (14, rm.Command.PAUSE, S.DONE, 0)
    finally:
        rc = d.stop()
    assert rc == 0, d.tail()


def test_mbpoll_selects_profiles_by_their_stable_ids(tmp_path) -> None:
    S = rm.CommandState
    d, port = _tilt_daemon(tmp_path, "[calibration]\nactive = \"shallow\"\n"
                           "[calibration.profiles.shallow]\nid = 7\n"
                           "[calibration.profiles.deep]\nid = 3\nsx_mm_per_px = 0.2\n"
                           "sy_mm_per_px = 0.2\n")
    try:
        idx = A["profile_index"].address

        def profile() -> int | None:
            r = _mb(port, "-t", "3", "-r", str(idx), "-1")
            v = list(ints16(r.stdout, signed=False).values())
            return v[0] if v and v[0] != rm.NO_PROFILE else None

        assert d.wait_until(profile, 20.0, "a profile number") == 7
        # select id 3 ("deep"; sorted names would have made it 0)
        values = [int(rm.Command.SELECT_PROFILE), rm.ANY_TARGET] + [0] * 10 + [3, 21]
        assert _mb(port, "-t", "4", "-r", "1000", write=tuple(values)).returncode == 0
        assert _wait_state(d, port, 21) == (21, rm.Command.SELECT_PROFILE, S.DONE, 0)
        d.wait_until(lambda: profile() == 3, 20.0, "profile 3 active")
        r = _mb(port, "-t", "3", "-r", str(A["int_profile_index"].address), "-1")
        assert list(ints16(r.stdout, signed=False).values()) == [3]
        # 0 and 1 (indices of sorted names) are no ids: refused with exception 03
        values[12] = 1
        r = _mb(port, "-t", "4", "-r", "1000", write=tuple(values))
        assert r.returncode != 0 and "Illegal data value" in r.stdout + r.stderr
    finally:
        rc = d.stop()
    assert rc == 0, d.tail()
