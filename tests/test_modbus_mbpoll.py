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
