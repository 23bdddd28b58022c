"""Discrete inputs (FC02) and coils (FC01/FC05/FC15) of ``daemon.registers.bits`` served by a
real ModbusOutput: pymodbus's client and mbpoll over TCP, and mbpoll over RTU through a socat
pty pair. Discrete inputs agree with the status and target registers of the same frame; coils
submit their command once, refuse two at once, and read back OFF."""

from __future__ import annotations

import re
import subprocess

import pytest
from pymodbus.client import ModbusTcpClient
from test_modbus_peers import (
    need_mbpoll,
    need_socat,
    pty_pair,
    publish_and_wait,
    running_modbus,
    truth_fv,
)

from daemon import commands as cmds
from daemon import registers as rm
from daemon.commands import CommandQueue
from daemon.features import StatusFlags
from daemon.registers import bits

pytestmark = pytest.mark.integration


def _client(out) -> ModbusTcpClient:
    c = ModbusTcpClient(out.tcp_address[0], port=out.tcp_address[1], timeout=5, retries=1)
    assert c.connect()
    return c


def _exc(r) -> int:
    assert r.isError(), f"expected an exception, got {r}"
    return r.exception_code


def test_discrete_inputs_mirror_status_and_target_bits_of_the_same_frame() -> None:
    with running_modbus() as (out, _q):
        c = _client(out)
        try:
            fv = truth_fv(31, invalid_slots=(1,), desired={3: {"cx_mm": 2.0}})
            publish_and_wait(out, fv)
            r = c.read_discrete_inputs(0, count=bits.DISCRETE_INPUT_COUNT)
            assert not r.isError(), r
            di = r.bits[: bits.DISCRETE_INPUT_COUNT]
            regs = rm.decode_block(c.read_input_registers(rm.STATUS_BASE, count=1).registers,
                                   rm.STATUS_BASE)
            for flag in StatusFlags:
                assert di[flag.bit_length() - 1] == bool(regs["status_flags"] & flag), flag
            assert di[StatusFlags.FEATURES_VALID.bit_length() - 1]
            assert di[bits.DI_VALID_BASE:bits.DI_VALID_BASE + 4] == [True, False, True, True]
            assert di[bits.DI_DESIRED_BASE:bits.DI_DESIRED_BASE + 4] == [False] * 3 + [True]
            # a part of the map, and a read past its end
            r = c.read_discrete_inputs(bits.DI_VALID_BASE + 1, count=2)
            assert r.bits[:2] == [False, True]
            assert _exc(c.read_discrete_inputs(bits.DISCRETE_INPUT_COUNT - 1, count=2)) == 2
            # not valid any more: the VALID inputs go down with the registers
            publish_and_wait(out, truth_fv(32, valid=False, invalid_slots=(0, 1, 2, 3)))
            di = c.read_discrete_inputs(0, count=bits.DISCRETE_INPUT_COUNT).bits
            assert not di[StatusFlags.FEATURES_VALID.bit_length() - 1]
            assert di[bits.DI_VALID_BASE:bits.DI_VALID_BASE + 4] == [False] * 4
        finally:
            c.close()


def test_coils_submit_their_command_once_and_read_back_off() -> None:
    with running_modbus() as (out, q):
        c = _client(out)
        try:
            assert not c.write_coil(0, True).isError()
            assert q.drain() == [cmds.Pause()]
            assert not c.write_coils(0, [False, False, True, False]).isError()
            assert q.drain() == [cmds.Release(None)]
            assert not c.write_coil(1, False).isError()  # OFF: nothing to do
            assert q.drain() == []
            for addr, want in ((1, cmds.Resume()), (3, cmds.StartRecording()),
                               (4, cmds.StopRecording())):
                assert not c.write_coil(addr, True).isError()
                assert q.drain() == [want]
            assert _exc(c.write_coils(0, [True, True])) == 3  # two commands at once
            assert _exc(c.write_coil(bits.COIL_COUNT - 1, True)) == 2  # no such coil
            assert q.drain() == []
            r = c.read_coils(0, count=bits.COIL_COUNT)
            assert r.bits[: bits.COIL_COUNT] == [False] * bits.COIL_COUNT
            d = rm.decode_block(c.read_input_registers(rm.STATUS_BASE, count=24).registers,
                                rm.STATUS_BASE)
            assert d["commands_accepted"] == 5 and d["last_command"] == rm.Command.STOP_RECORDING
        finally:
            c.close()


def test_coils_busy_and_read_only() -> None:
    with running_modbus(queue=CommandQueue(maxsize=1)) as (out, q):
        c = _client(out)
        try:
            assert not c.write_coil(0, True).isError()
            assert _exc(c.write_coil(1, True)) == 6  # the queue is full
            assert q.drain() == [cmds.Pause()]
        finally:
            c.close()
    with running_modbus({"read_only": True}) as (out, q):
        c = _client(out)
        try:
            assert _exc(c.write_coil(0, True)) == 2
            assert not c.read_coils(0, count=4).isError()
            assert q.drain() == []
        finally:
            c.close()


def _bits(stdout: str) -> dict[int, int]:
    return {int(a): int(v) for a, v in re.findall(r"^\[(\d+)\]:\s+(\d)", stdout, re.M)}


def _mbpoll(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["mbpoll", *args], capture_output=True, text=True, timeout=30)


@need_mbpoll
def test_mbpoll_reads_discrete_inputs_and_writes_a_coil_over_tcp() -> None:
    with running_modbus() as (out, q):
        publish_and_wait(out, truth_fv(8, invalid_slots=(2,)))
        host, port = out.tcp_address
        tcp = ["-m", "tcp", "-p", str(port), "-a", "1", "-0", "-1", "-o", "10"]
        r = _mbpoll(*tcp, "-t", "1", "-r", str(bits.DI_VALID_BASE), "-c", "4", host)
        assert r.returncode == 0, r.stdout + r.stderr
        assert _bits(r.stdout) == {16: 1, 17: 1, 18: 0, 19: 1}
        r = _mbpoll(*tcp, "-t", "0", "-r", "0", host, "1")  # coil 0 ON: pause
        assert r.returncode == 0, r.stdout + r.stderr
        assert q.drain() == [cmds.Pause()]


@need_socat
@need_mbpoll
def test_mbpoll_reads_discrete_inputs_and_writes_a_coil_over_rtu(tmp_path) -> None:
    with pty_pair(tmp_path) as (server_end, client_end, _p):
        overrides = {"tcp": {"enabled": False},
                     "rtu": {"enabled": True, "port": server_end, "parity": "N"}}
        with running_modbus(overrides) as (out, q):
            publish_and_wait(out, truth_fv(9, invalid_slots=(0,)))
            rtu = ["-m", "rtu", "-b", "19200", "-P", "none", "-a", "1", "-0", "-1", "-o", "5"]
            r = _mbpoll(*rtu, "-t", "1", "-r", str(bits.DI_VALID_BASE), "-c", "4", client_end)
            assert r.returncode == 0, r.stdout + r.stderr
            assert _bits(r.stdout) == {16: 0, 17: 1, 18: 1, 19: 1}
            r = _mbpoll(*rtu, "-t", "0", "-r", "2", client_end, "1")  # release all
            assert r.returncode == 0, r.stdout + r.stderr
            assert q.drain() == [cmds.Release(None)]
            r = _mbpoll(*rtu, "-t", "0", "-r", "0", client_end, "1", "1")  # FC15, two ON
            assert r.returncode != 0 and "Illegal data value" in r.stdout + r.stderr
