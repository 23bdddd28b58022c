"""Fuzz: 10^4 seeded hostile frames (``bench/fuzz_frames.py``: malformed, truncated, pipelined,
split, lying headers, garbage, refused writes) against a running ``sonotrackd``; every request
gets the answer it must get, every lying header closes its connection, no command is accepted,
and afterwards identity, the float check and 25 frames cross-checked against ``/api/features``
hold, with no traceback in the log. And a property-based test (hypothesis) of pipelined reads
split anywhere against a running server. (``make bench`` sends 10^5 and measures the loop.)"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import struct
import time
import urllib.request
from collections import Counter
from pathlib import Path

import pytest
from conftest import DaemonProcess
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymodbus.client import ModbusTcpClient
from test_modbus_peers import publish_and_wait, running_modbus, truth_fv

from bench.fuzz_frames import generate, run_sessions
from daemon import registers as rm
from daemon.features import FEATURE_FIELDS, StatusFlags

pytestmark = pytest.mark.integration

FRAMES = 10_000
SEED = 12


def _f32(x: float) -> float:
    return struct.unpack(">f", struct.pack(">f", x))[0]


def _config(tmp: Path) -> Path:
    cfg = tmp / "fuzz.toml"
    cfg.write_text(
        '[source]\nkind = "phantom"\n[source.phantom]\nsequence = "lateral"\nloop = true\n'
        "[modbus]\nstale_after_s = 2.0\n[modbus.tcp]\nport = 0\n[http]\nport = 0\n"
        "[feature_log]\nenabled = false\n"
    )
    return cfg


def _valid(c: ModbusTcpClient) -> bool:
    m = rm.decode_block(c.read_input_registers(rm.STATUS_BASE, count=60).registers,
                        rm.STATUS_BASE)
    return bool(m["status_flags"] & StatusFlags.FEATURES_VALID and m["t0_flags"] & 1)


def _cross_check(c: ModbusTcpClient, http_port: int, frames: int, timeout_s: float
                 ) -> tuple[int, Counter[str]]:
    """Frames whose Modbus block (frame counters; target 0's values when it is valid) equals
    /api/features of the same frame, and what the attempts saw."""
    url = f"http://127.0.0.1:{http_port}/api/features"
    seen: set[int] = set()
    tries: Counter[str] = Counter()
    t_end = time.monotonic() + timeout_s
    count = rm.TARGET_BASE + rm.TARGET_STRIDE - rm.STATUS_BASE
    while len(seen) < frames and time.monotonic() < t_end:
        with urllib.request.urlopen(url, timeout=5) as resp:
            j = json.loads(resp.read())
        r = c.read_input_registers(rm.STATUS_BASE, count=count)
        assert not r.isError(), r
        m = rm.decode_block(r.registers, rm.STATUS_BASE)
        if j["seq"] != m["frame_seq"] or m["frame_seq"] in seen:
            tries["another frame"] += 1  # a new frame between the two reads
            continue
        assert m["heartbeat"] == j["heartbeat"] & 0xFFFF
        assert m["dropped_frames"] == j["dropped_frames"]
        assert m["deadline_misses"] == j["deadline_misses"]
        if m["status_flags"] & StatusFlags.FEATURES_VALID and m["t0_flags"] & 1:
            t0 = next(t for t in j["targets"] if t["target_id"] == 0)
            for name in FEATURE_FIELDS:
                assert m[f"t0_{name}"] == _f32(t0[name]), (m["frame_seq"], name)
            tries["values compared"] += 1
        else:  # not valid (a starved machine): zeros in Modbus, whatever the page shows
            assert all(m[f"t0_{name}"] == 0.0 for name in FEATURE_FIELDS)
            tries["not valid"] += 1
        seen.add(m["frame_seq"])
    return len(seen), tries


def test_ten_thousand_fuzzed_frames_and_the_daemon_still_serves_the_truth(tmp_path) -> None:
    d = DaemonProcess(_config(tmp_path), cwd=tmp_path)
    try:
        mb, http = d.modbus_port(), d.http_port()
        c = ModbusTcpClient("127.0.0.1", port=mb, timeout=5, retries=1)
        assert c.connect()
        sessions = generate(SEED, FRAMES)
        res = asyncio.run(run_sessions("127.0.0.1", mb, sessions, concurrency=16))
        assert res.mismatch_count == 0 and res.missing == 0, res.mismatches
        assert sum(res.frames_by_kind.values()) >= FRAMES
        assert res.pipelined_segments > 100 and res.frames_by_kind["truncated"] > 0
        assert res.closed_by_server == sum(s.ending == "lying" for s in sessions) > 0
        expected = sum(len(s.expect) for s in sessions)
        assert sum(res.answers_by_code.values()) == expected
        assert {"ok", "01", "02", "03", "0B"} <= set(res.answers_by_code)
        # identity and the float check, and no command was taken
        ident = rm.decode_block(c.read_input_registers(0, count=16).registers, 0)
        assert ident["product"] == rm.PRODUCT and ident["map_version"] == rm.MAP_VERSION
        assert ident["float_check"] == rm.FLOAT_CHECK_VALUE
        status = rm.decode_block(c.read_input_registers(rm.STATUS_BASE, count=24).registers,
                                 rm.STATUS_BASE)
        assert status["commands_accepted"] == 0
        assert not status["status_flags"] & StatusFlags.PAUSED
        # the phantom's target tracked again if the fuzz came before its acquisition
        with contextlib.suppress(AssertionError):  # (a starved machine may not track it)
            d.wait_until(lambda: _valid(c), 20.0, "valid features after the fuzz")
        same, tries = _cross_check(c, http, 25, 120.0)
        assert same == 25, tries
        c.close()
    finally:
        rc = d.stop(timeout_s=15)
        d.close()
    assert rc == 0, d.stderr[-2000:]
    assert "Traceback" not in d.stderr, d.stderr[-3000:]
    assert d.count("MBAP header") <= 3 + d.count("lines suppressed")  # rate-limited


# --------------------------------------------------------------------------- property-based
@pytest.fixture(scope="module")
def served():
    """A server showing one frame that never expires (nothing else is published), and its
    whole block as read by plain one-at-a-time requests."""
    with running_modbus({"stale_after_s": 600.0}) as (out, _q):
        publish_and_wait(out, truth_fv(77))
        c = ModbusTcpClient(*out.tcp_address[:1], port=out.tcp_address[1], timeout=5)
        assert c.connect()
        block: list[int] = []
        while len(block) < rm.READ_BLOCK_COUNT:  # in reads the protocol allows
            n = min(rm.MAX_READ_COUNT, rm.READ_BLOCK_COUNT - len(block))
            block += c.read_input_registers(len(block), count=n).registers
        c.close()
        yield out, block


reads = st.lists(st.tuples(st.sampled_from([3, 4]), st.integers(0, rm.READ_BLOCK_COUNT - 1),
                           st.integers(1, rm.MAX_READ_COUNT)), min_size=1, max_size=10)
_AGE = rm.BY_NAME["data_age_ms"].address


def _recv_at_least(s: socket.socket, buf: bytes, n: int) -> bytes:
    while len(buf) < n:
        chunk = s.recv(4096)
        assert chunk, "the server closed the connection"
        buf += chunk
    return buf


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(reads, st.lists(st.integers(0, 2000), max_size=6))
def test_pipelined_reads_split_anywhere_are_answered_in_order(served, batch, cuts) -> None:
    out, block = served
    data = b"".join(struct.pack(">HHHBBHH", i + 1, 0, 6, 1, fc, a, n)
                    for i, (fc, a, n) in enumerate(batch))
    points = sorted({c % (len(data) + 1) for c in cuts}) + [len(data)]
    with socket.create_connection(out.tcp_address, timeout=10) as s:
        prev = 0
        for p in points:  # one segment per piece (TCP_NODELAY-like: small sends go out alone)
            s.sendall(data[prev:p])
            prev = p
        buf = b""
        for i, (fc, a, n) in enumerate(batch):
            ok = a + n <= rm.READ_BLOCK_COUNT
            want_len = 9 + 2 * n if ok else 9
            buf = _recv_at_least(s, buf, want_len)
            assert struct.unpack(">H", buf[:2])[0] == i + 1  # in order
            if ok:
                assert buf[7] == fc
                regs = list(struct.unpack(f">{n}H", buf[9:want_len]))
                want = list(block[a : a + n])
                if a <= _AGE < a + n:  # computed at each read
                    regs[_AGE - a] = want[_AGE - a] = 0
                assert regs == want
            else:
                assert buf[7:9] == bytes([fc | 0x80, 2])
            buf = buf[want_len:]
