"""ModbusOutput over real loopback TCP with pymodbus's clients: values, valid bit, staleness,
exceptions, commands, read-only mode, allow-list, word order."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import wait_until
from pymodbus.client import AsyncModbusTcpClient, ModbusTcpClient
from test_modbus_peers import (
    IDENTITY,
    expected_values,
    publish_and_wait,
    running_modbus,
    truth_fv,
)

from daemon import commands as cmds
from daemon import registers as rm
from daemon.commands import CommandQueue
from daemon.drivers.modbus import ModbusConfig, ModbusOutput
from daemon.errors import OutputError
from daemon.features import FEATURE_FIELDS, StatusFlags
from daemon.registers import bits

DT = ModbusTcpClient.DATATYPE
A = rm.BY_NAME  # name -> field


def _client(out: ModbusOutput) -> ModbusTcpClient:
    host, port = out.tcp_address
    c = ModbusTcpClient(host, port=port, timeout=2, retries=0)
    assert c.connect()
    return c


def _read(c: ModbusTcpClient, start: int, count: int, holding: bool = False) -> dict:
    r = (c.read_holding_registers if holding else c.read_input_registers)(start, count=count)
    assert not r.isError(), r
    return rm.decode_block(r.registers, start)


def _f32_regs(x: float) -> list[int]:
    return list(struct.unpack(">HH", struct.pack(">f", x)))


def _exc(r) -> int:
    assert r.isError(), f"expected an exception, got {r}"
    return r.exception_code


def test_values_track_the_published_truth_and_heartbeat_increments() -> None:
    with running_modbus() as (out, _q):
        c = _client(out)
        try:
            last_hb = None
            for seq in range(100, 130):
                publish_and_wait(out, truth_fv(seq))
                d = _read(c, rm.STATUS_BASE, 104)
                d.update(_read(c, 120, 80))
                assert d["frame_seq"] == seq
                for n in range(4):
                    assert d[f"t{n}_frame_seq"] == seq
                    got = tuple(d[f"t{n}_{f}"] for f in FEATURE_FIELDS)
                    assert got == expected_values(seq, n)
                    assert d[f"t{n}_flags"] & rm.TARGET_FLAG_VALID
                assert d["status_flags"] & StatusFlags.FEATURES_VALID
                if last_hb is not None:
                    assert d["heartbeat"] == (last_hb + 1) & 0xFFFF
                last_hb = d["heartbeat"]
            # FC03 sees the same block (the mirror); the age is the age at each read
            held, inputs = _read(c, 0, 120, holding=True), _read(c, 0, 120)
            assert abs(held.pop("data_age_ms") - inputs.pop("data_age_ms")) < 1000
            assert held == inputs
            ident = _read(c, 0, 16)
            assert ident["product"] == "sonotrack" and ident["map_version"] == rm.MAP_VERSION
            assert ident["config_checksum"] == IDENTITY["config_checksum"]
            assert ident["float_check"] == rm.FLOAT_CHECK_VALUE
        finally:
            c.close()


def test_heartbeat_wraps_at_16_bits_frame_seq_at_32() -> None:
    with running_modbus() as (out, _q):
        c = _client(out)
        try:
            publish_and_wait(out, truth_fv(2**32 - 1, heartbeat=65535))
            d = _read(c, rm.STATUS_BASE, 24)
            assert (d["heartbeat"], d["frame_seq"]) == (65535, 2**32 - 1)
            publish_and_wait(out, truth_fv(2**32, heartbeat=65536))
            d = _read(c, rm.STATUS_BASE, 24)
            assert (d["heartbeat"], d["frame_seq"]) == (0, 0)
        finally:
            c.close()


def test_invalid_frame_reads_zeros_and_clear_valid_bits() -> None:
    with running_modbus() as (out, _q):
        c = _client(out)
        try:
            publish_and_wait(out, truth_fv(5))
            assert _read(c, 40, 40)["t0_cx_px"] != 0.0
            publish_and_wait(out, truth_fv(6, valid=False))
            d = _read(c, rm.STATUS_BASE, 104)
            assert d["frame_seq"] == 6
            assert not d["status_flags"] & StatusFlags.FEATURES_VALID
            for n in range(2):
                assert d[f"t{n}_flags"] & rm.TARGET_FLAG_VALID == 0
                assert all(d[f"t{n}_{f}"] == 0.0 for f in FEATURE_FIELDS)
        finally:
            c.close()


def test_valid_bit_goes_down_when_publishing_stops() -> None:
    with running_modbus({"stale_after_s": 0.2}) as (out, _q):
        c = _client(out)
        try:
            for seq in range(3):
                publish_and_wait(out, truth_fv(seq))
            d = _read(c, rm.STATUS_BASE, 104)
            assert d["status_flags"] & StatusFlags.FEATURES_VALID
            t_stop = time.monotonic()
            while d["status_flags"] & StatusFlags.FEATURES_VALID:
                assert time.monotonic() - t_stop < 3.0, "valid bit never went down"
                time.sleep(0.02)
                d = _read(c, rm.STATUS_BASE, 104)
            assert time.monotonic() - t_stop >= 0.15  # not before the stale window
            assert d["status_flags"] & StatusFlags.DATA_STALE
            assert not d["status_flags"] & StatusFlags.RUNNING
            assert d["t0_flags"] & rm.TARGET_FLAG_VALID == 0 and d["t0_cx_px"] == 0.0
            assert d["heartbeat"] == 2  # frozen: nothing was published
            publish_and_wait(out, truth_fv(3))  # publishing again: valid at once
            d = _read(c, rm.STATUS_BASE, 104)
            assert d["status_flags"] & StatusFlags.FEATURES_VALID and d["t0_cx_px"] != 0.0
        finally:
            c.close()


def test_before_any_frame_nothing_is_valid() -> None:
    with running_modbus() as (out, _q):
        c = _client(out)
        try:
            d = _read(c, 0, 120)
            assert d["status_flags"] == 0 and d["targets_valid"] == 0
            assert d["product"] == "sonotrack"
        finally:
            c.close()


def test_illegal_function_address_and_value_exceptions() -> None:
    with running_modbus() as (out, q):
        c = _client(out)
        try:
            publish_and_wait(out, truth_fv(1))
            before_hold = c.read_holding_registers(1000, count=14).registers
            # 01: function codes we do not serve
            # (coils and discrete inputs are served since issue 12: outside the bit map -> 02)
            assert _exc(c.read_coils(16, count=1)) == 2
            assert _exc(c.read_discrete_inputs(bits.DISCRETE_INPUT_COUNT, count=1)) == 2
            assert _exc(c.write_coil(15, True)) == 2
            assert _exc(c.readwrite_registers(read_address=0, read_count=1, write_address=1000,
                                              values=[4])) == 1
            assert _exc(c.mask_write_register(address=1000, and_mask=0, or_mask=4)) == 1
            assert _exc(c.diag_read_diagnostic_register()) == 1
            assert _exc(c.read_device_information()) == 1
            # 02: unmapped or read-only addresses
            assert _exc(c.read_input_registers(rm.READ_BLOCK_COUNT, count=1)) == 2
            assert _exc(c.read_input_registers(rm.READ_BLOCK_COUNT - 10, count=20)) == 2
            assert _exc(c.read_holding_registers(500, count=1)) == 2
            assert _exc(c.write_register(A["heartbeat"].address, 7)) == 2  # the mirror
            assert _exc(c.write_registers(1011, [0, 0, 0, 0])) == 2  # runs past 1013
            assert _exc(c.write_register(1014, 0)) == 2
            # 03: values out of range, unknown command, no such profile
            assert _exc(c.write_register(A["cmd_code"].address, 99)) == 3
            assert _exc(c.write_registers(A["cmd_x_px"].address, _f32_regs(-1.0))) == 3
            assert _exc(c.write_registers(A["cmd_theta_deg"].address, _f32_regs(200.0))) == 3
            assert _exc(c.write_registers(A["cmd_y_px"].address, _f32_regs(float("nan")))) == 3
            assert _exc(c.write_register(A["cmd_target"].address, 4)) == 3
            assert _exc(c.write_registers(1000, [6, 0xFFFF] + [0] * 10 + [3])) == 3  # profile 3
            assert _exc(c.write_registers(A["t0_desired_cx_mm"].address, _f32_regs(2e4))) == 3
            assert _exc(c.write_register(A["t0_desired_mask"].address, 16)) == 3
            # nothing changed, nothing was queued
            assert c.read_holding_registers(1000, count=14).registers == before_hold
            assert q.drain() == []
            assert _read(c, rm.STATUS_BASE, 24)["commands_accepted"] == 0
            # the mirror is intact and the server still serves
            assert _read(c, rm.STATUS_BASE, 24)["frame_seq"] == 1
        finally:
            c.close()


def test_read_of_more_than_125_registers_is_refused_with_03() -> None:
    with running_modbus() as (out, _q):
        host, port = out.tcp_address
        with socket.create_connection((host, port), timeout=2) as s:
            # MBAP: tid 1, proto 0, len 6, unit 1 | FC04 address 0 count 126
            s.sendall(struct.pack(">HHHBBHH", 1, 0, 6, 1, 4, 0, 126))
            resp = s.recv(64)
            assert resp[7] == 0x84 and resp[8] == 3
            s.sendall(struct.pack(">HHHBBHH", 2, 0, 6, 1, 0x41, 0, 1))  # unknown FC 0x41
            resp = s.recv(64)
            assert resp[7] == 0xC1 and resp[8] == 1
            s.sendall(struct.pack(">HHHBBHH", 3, 0, 6, 9, 4, 0, 1))  # unit 9: not us
            resp = s.recv(64)
            assert resp[7] == 0x84 and resp[8] == 0x0B


def test_commands_become_queue_objects_and_are_acknowledged() -> None:
    with running_modbus() as (out, q):
        c = _client(out)
        try:
            # one FC16 write of arguments and command: acquire at (123.5, 77.25) into slot 2
            regs = [rm.Command.ACQUIRE_SEED, 2, *_f32_regs(123.5), *_f32_regs(77.25)]
            assert not c.write_registers(1000, regs).isError()
            assert q.drain() == [cmds.AcquireSeed(x_px=123.5, y_px=77.25, target_id=2)]
            d = _read(c, rm.STATUS_BASE, 24)
            assert d["commands_accepted"] == 1 and d["last_command"] == rm.Command.ACQUIRE_SEED
            # arguments first, the command word last (FC06)
            assert not c.write_registers(A["cmd_a_px"].address,
                                         _f32_regs(30.0) + _f32_regs(20.0) + _f32_regs(-15.0)
                                         ).isError()
            assert q.drain() == []  # arguments alone do nothing
            assert not c.write_register(1000, rm.Command.ACQUIRE_ELLIPSE).isError()
            assert q.drain() == [cmds.AcquireEllipse(123.5, 77.25, 30.0, 20.0, -15.0, 2)]
            # select profile by index in the sorted names
            assert not c.write_registers(A["cmd_profile"].address, [2]).isError()
            assert not c.write_register(1000, rm.Command.SELECT_PROFILE).isError()
            assert q.drain() == [cmds.SelectProfile("shallow")]
            assert not c.write_registers(1000, [rm.Command.RELEASE, rm.ANY_TARGET]).isError()
            assert q.drain() == [cmds.Release(None)]
            for code, want in ((rm.Command.PAUSE, cmds.Pause()),
                               (rm.Command.RESUME, cmds.Resume()),
                               (rm.Command.START_RECORDING, cmds.StartRecording()),
                               (rm.Command.STOP_RECORDING, cmds.StopRecording())):
                assert not c.write_register(1000, code).isError()
                assert q.drain() == [want]
            assert not c.write_register(1000, rm.Command.NONE).isError()
            assert q.drain() == []
            assert _read(c, rm.STATUS_BASE, 24)["commands_accepted"] == 9
            # the holding registers read back what was written
            h = rm.decode_block(c.read_holding_registers(1000, count=13).registers, 1000,
                                rm.Table.HOLDING)
            assert h["cmd_x_px"] == 123.5 and h["cmd_theta_deg"] == -15.0
        finally:
            c.close()


def test_desired_features_per_target() -> None:
    with running_modbus() as (out, q):
        c = _client(out)
        try:
            base = A["t1_desired_area_mm2"].address
            regs = [*_f32_regs(50.0), *_f32_regs(32.0), *_f32_regs(24.0), *_f32_regs(0.0),
                    0b0110]
            assert not c.write_registers(base, regs).isError()
            assert q.drain() == [cmds.SetDesired(1, (("cx_mm", 32.0), ("cy_mm", 24.0)))]
            assert not c.write_register(A["t1_desired_mask"].address, 0).isError()
            assert q.drain() == [cmds.SetDesired(1, ())]
        finally:
            c.close()


def test_full_command_queue_answers_busy_and_changes_nothing() -> None:
    with running_modbus(queue=CommandQueue(maxsize=1)) as (out, q):
        c = _client(out)
        try:
            assert not c.write_register(1000, rm.Command.PAUSE).isError()
            assert _exc(c.write_registers(1000, [rm.Command.RELEASE, 1])) == 6
            assert c.read_holding_registers(1000, count=2).registers == [
                rm.Command.PAUSE, rm.ANY_TARGET]
            assert q.drain() == [cmds.Pause()]
        finally:
            c.close()


def test_read_only_mode_refuses_every_write_with_02() -> None:
    with running_modbus({"read_only": True}) as (out, q):
        c = _client(out)
        try:
            assert _exc(c.write_register(1000, rm.Command.PAUSE)) == 2
            assert _exc(c.write_registers(A["t0_desired_mask"].address, [1])) == 2
            assert q.drain() == []
            assert not c.read_holding_registers(1000, count=13).isError()  # still readable
        finally:
            c.close()


def test_allow_list_refuses_other_clients() -> None:
    with running_modbus({"allow": ["10.1.0.0/16"]}) as (out, _q):
        host, port = out.tcp_address
        with socket.create_connection((host, port), timeout=2) as s:
            s.sendall(struct.pack(">HHHBBHH", 1, 0, 6, 1, 4, 0, 1))
            try:
                data = s.recv(64)
            except ConnectionResetError:
                data = b""
            assert data == b""  # closed without an answer
        wait_until(lambda: out.stats().get("refused_connections") == 1, 20.0,
                   what="the refusal to be counted")
        assert out.stats()["refused_connections"] == 1
    with running_modbus({"allow": ["127.0.0.1"]}) as (out, _q):
        c = _client(out)
        try:
            assert not c.read_input_registers(0, count=1).isError()
        finally:
            c.close()


def test_bad_allow_entry_is_a_config_error() -> None:
    from daemon.config import settings_from_dict
    from daemon.errors import ConfigError

    with pytest.raises(ConfigError, match=r"modbus.allow\[1\] = 'plc.local'"):
        settings_from_dict({"modbus": {"allow": ["10.0.0.1", "plc.local"]}})


def test_cdab_word_order_decodes_with_pymodbus_little_word_order() -> None:
    with running_modbus({"word_order": "CDAB"}) as (out, q):
        c = _client(out)
        try:
            publish_and_wait(out, truth_fv(42))
            r = c.read_input_registers(A["t0_cx_px"].address, count=2)
            got = c.convert_from_registers(r.registers, DT.FLOAT32, word_order="little")
            assert got == pytest.approx(expected_values(42, 0)[1])
            r = c.read_input_registers(A["frame_seq"].address, count=2)
            assert c.convert_from_registers(r.registers, DT.UINT32, word_order="little") == 42
            # writes are decoded in the same word order
            regs = c.convert_to_registers(55.5, DT.FLOAT32, word_order="little")
            assert not c.write_registers(A["cmd_x_px"].address, regs).isError()
            assert not c.write_register(1000, rm.Command.ACQUIRE_SEED).isError()
            assert q.drain()[0].x_px == 55.5
        finally:
            c.close()


def test_port_in_use_is_one_clear_output_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        out = ModbusOutput(ModbusConfig.model_validate({"tcp": {"port": port}}), IDENTITY)
        with pytest.raises(OutputError, match=rf"127\.0\.0\.1:{port} \(modbus\.tcp\)"):
            out.start(CommandQueue())


def test_map_version_mismatch_is_refused() -> None:
    with pytest.raises(OutputError, match="map_version"):
        ModbusOutput(ModbusConfig(), {**IDENTITY, "map_version": 99})


def test_async_client_and_publish_never_blocks_on_a_stopped_server() -> None:
    async def main(out: ModbusOutput) -> list[int]:
        host, port = out.tcp_address
        client = AsyncModbusTcpClient(host, port=port, timeout=2, retries=0)
        await client.connect()
        try:
            seqs = []
            for seq in range(5):
                out.publish(truth_fv(seq))
                await asyncio.sleep(0.02)
                r = await client.read_input_registers(A["frame_seq"].address, count=2)
                seqs.append(client.convert_from_registers(r.registers, DT.UINT32))
            return seqs
        finally:
            client.close()

    with running_modbus() as (out, _q):
        seqs = asyncio.run(main(out))
        assert seqs == sorted(seqs) and seqs[-1] == 4
    t0 = time.monotonic()
    for seq in range(1000):  # after stop: publish must still return at once
        out.publish(truth_fv(seq))
    assert time.monotonic() - t0 < 5.0


_DAEMON_SCRIPT = """
import sys, time
sys.path[:0] = {paths!r}
from test_modbus_peers import IDENTITY
from daemon.commands import CommandQueue
from daemon.drivers.modbus import ModbusConfig
from daemon.drivers.modbus import ModbusOutput
out = ModbusOutput(ModbusConfig.model_validate({{"tcp": {{"port": 0}}}}), IDENTITY)
out.start(CommandQueue())
print(out.tcp_address[1], out.server_pid, flush=True)
time.sleep(60)
"""


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:  # a zombie of ours does not count
        return open(f"/proc/{pid}/stat").read().split()[2] == "Z"
    except OSError:
        return True


def test_a_killed_daemon_takes_its_server_with_it() -> None:
    here = Path(__file__).resolve().parent
    script = _DAEMON_SCRIPT.format(paths=[str(here.parent), str(here)])
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        port, pid = (int(x) for x in proc.stdout.readline().split())
        c = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
        assert c.connect() and not c.read_input_registers(0, count=1).isError()
        c.close()
        proc.kill()  # SIGKILL: no clean-up code runs in the daemon
        proc.wait(5)
        wait_until(lambda: _gone(pid), 20.0, 0.05, "the server process to end")
        assert _gone(pid), "the server process outlived the daemon"
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_dead_server_is_reported_and_restarted() -> None:
    with running_modbus() as (out, _q):
        pid = out.server_pid
        os.kill(pid, signal.SIGKILL)

        def publish_reports_down() -> bool:
            try:
                out.publish(truth_fv(1))
            except OutputError as err:
                return "down" in str(err)
            return False

        raised = wait_until(publish_reports_down, 20.0, what="publish to report the dead server")
        assert raised, "publish did not report the dead server"
        wait_until(lambda: out.restarts != 0, 30.0, 0.05, "the server to be restarted")
        assert out.restarts == 1 and out.server_pid != pid
        publish_and_wait(out, truth_fv(2))
        c = _client(out)
        try:
            assert _read(c, rm.STATUS_BASE, 24)["frame_seq"] == 2
        finally:
            c.close()


def test_server_process_runs_on_the_configured_cpus() -> None:
    """modbus.server_cpus keeps the request handling off the real-time loop's core."""
    cpus = sorted(os.sched_getaffinity(0))
    want = {cpus[-1]}
    out = ModbusOutput(
        ModbusConfig.model_validate({"tcp": {"port": 0}, "server_cpus": sorted(want)}), IDENTITY
    )
    out.start(CommandQueue())
    try:
        assert os.sched_getaffinity(out.server_pid) == want
        assert os.sched_getaffinity(0) == set(cpus)  # the daemon itself is not moved
    finally:
        out.stop()


# --------------------------------------------------------------------------- PLC conventions
def _handshake(c: ModbusTcpClient) -> tuple[int, int, int, int]:
    d = _read(c, rm.HANDSHAKE_BASE, 4)
    return d["cmd_echo_id"], d["cmd_echo_code"], d["cmd_state"], d["cmd_reason"]


def _take_one(q: CommandQueue) -> cmds.Submitted:
    got: list[cmds.Submitted] = []
    wait_until(lambda: got.extend(q.take()) or got, 5.0, 0.005, "the command in the queue")
    assert len(got) == 1, got
    return got[0]


def test_command_handshake_echoes_the_id_and_shows_the_daemons_outcome() -> None:
    """The test stands in for the daemon's loop: it takes the command from the queue and
    reports its outcome through the callback, as ``Control.handle`` does."""
    S, F = rm.CommandState, cmds.Failure
    with running_modbus() as (out, q):
        c = _client(out)
        try:
            assert _handshake(c) == (0, 0, S.IDLE, 0)
            # arguments, id and code in one FC16 (1000..1013)
            x, y = _f32_regs(210.0), _f32_regs(99.5)
            assert not c.write_registers(1000, [rm.Command.ACQUIRE_SEED, 1, *x, *y] + [0] * 7
                                         + [501]).isError()
            assert _handshake(c) == (501, rm.Command.ACQUIRE_SEED, S.EXECUTING, 0)
            item = _take_one(q)
            assert item.command == cmds.AcquireSeed(210.0, 99.5, target_id=1)
            item.report(cmds.Outcome(False, F.NOT_FOUND, "no region there"))
            wait_until(lambda: _handshake(c)[2] == S.FAILED, 5.0, 0.005, "FAILED")
            assert _handshake(c) == (501, rm.Command.ACQUIRE_SEED, S.FAILED, F.NOT_FOUND)
            # the next command (id first, then the code alone) clears state and reason
            assert not c.write_register(A["cmd_id"].address, 502).isError()
            assert _handshake(c)[0] == 501  # the id alone is no command
            assert not c.write_register(A["cmd_code"].address, rm.Command.PAUSE).isError()
            assert _handshake(c) == (502, rm.Command.PAUSE, S.EXECUTING, 0)
            # frames written meanwhile carry the handshake as it is
            publish_and_wait(out, truth_fv(9))
            assert _handshake(c) == (502, rm.Command.PAUSE, S.EXECUTING, 0)
            _take_one(q).report(cmds.DONE)
            wait_until(lambda: _handshake(c)[2] == S.DONE, 5.0, 0.005, "DONE")
            assert _handshake(c) == (502, rm.Command.PAUSE, S.DONE, 0)
            # the holding mirror shows the same; a refused write changes nothing
            r = c.read_holding_registers(rm.HANDSHAKE_BASE, count=4)
            assert tuple(r.registers) == (502, rm.Command.PAUSE, S.DONE, 0)
            assert _exc(c.write_registers(1000, [99] + [0] * 12 + [503])) == 3
            assert _handshake(c) == (502, rm.Command.PAUSE, S.DONE, 0)
            # NONE: DONE at once, nothing queued
            assert not c.write_registers(1000, [0] * 13 + [504]).isError()
            assert _handshake(c) == (504, 0, S.DONE, 0) and q.drain() == []
        finally:
            c.close()


def test_integer_block_over_tcp_matches_the_floats_and_goes_down_with_them() -> None:
    with running_modbus({"stale_after_s": 0.2}) as (out, _q):
        c = _client(out)
        try:
            publish_and_wait(out, truth_fv(77))
            n_int = rm.INT_BLOCK_END - rm.INT_STATUS_BASE
            ints = _read(c, rm.INT_STATUS_BASE, n_int)  # the whole integer block, one read
            held = rm.decode_block(c.read_holding_registers(rm.INT_STATUS_BASE, count=n_int)
                                   .registers, rm.INT_STATUS_BASE)
            assert held == ints  # mirrored
            floats = _read(c, 40, 80) | _read(c, 120, 80)
            assert ints["int_frame_seq"] == 77
            assert ints["int_status_flags"] & StatusFlags.FEATURES_VALID
            for n in range(4):
                assert ints[f"int_t{n}_flags"] & rm.TARGET_FLAG_VALID
                for name in (*FEATURE_FIELDS, "e_cx_mm"):
                    f = A[f"int_t{n}_{name}"]
                    x = floats[f"t{n}_{name}"]
                    assert abs(ints[f.name] * f.scale - x) <= f.scale / 2 + 1e-6 * abs(x)
            # publishing stops: the integer block goes not valid and 0 with the floats
            wait_until(lambda: not _read(c, rm.INT_STATUS_BASE, n_int)["int_status_flags"]
                       & StatusFlags.FEATURES_VALID, 5.0, 0.02, "the integer block to expire")
            ints = _read(c, rm.INT_STATUS_BASE, n_int)
            assert ints["int_status_flags"] & StatusFlags.DATA_STALE
            for n in range(4):
                assert ints[f"int_t{n}_flags"] & rm.TARGET_FLAG_VALID == 0
                assert ints[f"int_t{n}_cx_mm"] == 0 and ints[f"int_t{n}_area_mm2"] == 0
        finally:
            c.close()


def test_profiles_are_selected_and_read_by_their_stable_ids() -> None:
    ident = dict(IDENTITY, profile_ids={"deep": 3, "default": 7, "shallow": 12})
    with running_modbus(identity=ident) as (out, q):
        c = _client(out)
        try:
            publish_and_wait(out, truth_fv(5))  # its profile is "default"
            assert _read(c, rm.STATUS_BASE, 24)["profile_index"] == 7
            assert _read(c, rm.INT_STATUS_BASE, 8)["int_profile_index"] == 7
            assert not c.write_registers(1000, [rm.Command.SELECT_PROFILE, rm.ANY_TARGET]
                                         + [0] * 10 + [12]).isError()
            assert q.drain() == [cmds.SelectProfile("shallow")]
            # an index of the sorted names that is no id is refused
            assert _exc(c.write_registers(1000, [rm.Command.SELECT_PROFILE, rm.ANY_TARGET]
                                          + [0] * 10 + [1])) == 3
            assert q.drain() == []
            # a reload adds a profile with its own id: the others keep theirs
            out.set_identity(dict(ident, profile_ids={"deep": 3, "default": 7, "shallow": 12,
                                                      "extra": 1}))
            wait_until(lambda: not c.write_registers(
                1000, [rm.Command.SELECT_PROFILE, rm.ANY_TARGET] + [0] * 10 + [1]).isError(),
                5.0, 0.02, "the new identity")
            assert q.drain() == [cmds.SelectProfile("extra")]
        finally:
            c.close()
