"""The Modbus framing, PDU codec and bit map as pure functions (property-based with hypothesis):
however the wire splits or joins requests, the same requests come out, in order; a lying MBAP
header is an error after the requests before it; RTU resynchronises after noise; the bits of the
map agree with the registers they mirror."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_modbus_peers import IDENTITY, truth_fv

from daemon import commands as cmds
from daemon import registers as rm
from daemon.drivers.modbus import wire
from daemon.drivers.modbus.framing import (
    Adu,
    FramingError,
    MbapFramer,
    RtuFramer,
    crc16,
    mbap,
    rtu,
    rtu_request_len,
)
from daemon.features import StatusFlags
from daemon.registers import bits

pytestmark = pytest.mark.unit

adus = st.builds(Adu, st.integers(0, 0xFFFF), st.integers(0, 255),
                 st.binary(min_size=1, max_size=253))


def _split(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    out, prev = [], 0
    for p in [*points, len(data)]:
        out.append(data[prev:p])
        prev = p
    return out


@settings(max_examples=200, deadline=None)
@given(st.lists(adus, min_size=1, max_size=8), st.lists(st.integers(0, 4000), max_size=12))
def test_mbap_any_split_gives_every_adu_in_order(frames: list[Adu], cuts: list[int]) -> None:
    stream = b"".join(mbap(a) for a in frames)
    framer, got = MbapFramer(), []
    for chunk in _split(stream, cuts):
        out, err = framer.feed(chunk)
        assert err is None
        got += out
    assert got == frames and framer.pending == 0


@settings(max_examples=100, deadline=None)
@given(st.lists(adus, max_size=4),
       st.sampled_from([(1, 6), (0, 0), (0, 1), (0, 255), (0, 0xFFFF), (0xFFFF, 6)]))
def test_a_lying_header_ends_the_stream_after_the_frames_before_it(
        frames: list[Adu], lie: tuple[int, int]) -> None:
    proto, length = lie
    bad = struct.pack(">HHHB", 9, proto, length, 1) + b"\x03\x00\x00\x00\x01"
    out, err = MbapFramer().feed(b"".join(mbap(a) for a in frames) + bad + mbap(Adu(1, 1, b"\x04")))
    assert out == frames
    assert isinstance(err, FramingError)


def test_a_truncated_frame_waits_for_the_rest() -> None:
    framer = MbapFramer()
    data = mbap(Adu(5, 1, b"\x04\x00\x10\x00\x02"))
    assert framer.feed(data[:9]) == ([], None) and framer.pending == 9
    assert framer.feed(data[9:]) == ([Adu(5, 1, b"\x04\x00\x10\x00\x02")], None)


def test_crc16_known_vector() -> None:
    # the specification's example: 01 03 00 00 00 0A -> CRC C5 CD (low byte first)
    assert rtu(1, bytes.fromhex("030000000a")).hex() == "01030000000ac5cd"
    assert crc16(bytes.fromhex("01030000000ac5cd")) == 0  # a frame with its CRC checks to 0


rtu_pdus = st.one_of(
    st.tuples(st.sampled_from([1, 2, 3, 4, 5, 6]), st.binary(min_size=4, max_size=4)).map(
        lambda t: bytes([t[0]]) + t[1]),
    st.lists(st.integers(0, 0xFFFF), min_size=1, max_size=20).map(
        lambda v: struct.pack(f">BHHB{len(v)}H", 16, 1000, len(v), 2 * len(v), *v)),
    st.just(b"\x07"),  # read exception status (fixed length 4)
)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 247), rtu_pdus), min_size=1, max_size=6),
       st.lists(st.integers(0, 3000), max_size=10))
def test_rtu_any_split_gives_every_frame(frames, cuts) -> None:
    stream = b"".join(rtu(u, p) for u, p in frames)
    framer, got = RtuFramer(), []
    for chunk in _split(stream, cuts):
        got += framer.feed(chunk)
    assert [(a.unit, a.pdu) for a in got] == frames
    assert framer.skipped_bytes == 0


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=1, max_size=40), st.integers(1, 247), rtu_pdus)
def test_rtu_resynchronises_after_noise_and_a_gap(noise: bytes, unit: int, pdu: bytes) -> None:
    framer = RtuFramer()
    framer.feed(noise)  # noise may look like the start of a frame: the line's silence ends it
    framer.gap()
    assert [(a.unit, a.pdu) for a in framer.feed(rtu(unit, pdu))] == [(unit, pdu)]


def test_rtu_noise_before_a_frame_without_a_gap_is_skipped() -> None:
    framer = RtuFramer()
    good = rtu(1, b"\x04\x00\x14\x00\x02")
    got = framer.feed(b"\x01\x04\x00\x14" + good)  # half a request, then a whole one
    assert [(a.unit, a.pdu) for a in got] == [(1, b"\x04\x00\x14\x00\x02")]
    assert framer.skipped_bytes == 4
    assert rtu_request_len(b"\x01\x10\x03\xe8\x00\x02\x04") == 7 + 4 + 2


# --------------------------------------------------------------------------- the PDU codec
@pytest.mark.parametrize(("pdu", "want"), [
    (b"\x03\x00\x10\x00\x02", wire.Request(3, 16, 2)),
    (b"\x01\x00\x00\x00\x10", wire.Request(1, 0, 16)),
    (b"\x05\x00\x02\xff\x00", wire.Request(5, 2, 1, (1,))),
    (b"\x05\x00\x02\x00\x00", wire.Request(5, 2, 1, (0,))),
    (b"\x06\x03\xe8\x00\x04", wire.Request(6, 1000, 1, (4,))),
    (b"\x0f\x00\x00\x00\x0a\x02\x05\x02", wire.Request(15, 0, 10,
                                                       (1, 0, 1, 0, 0, 0, 0, 0, 0, 1))),
    (b"\x10\x03\xe8\x00\x02\x04\x00\x04\x00\x01", wire.Request(16, 1000, 2, (4, 1))),
    (b"\x2b\x0e\x01\x00", wire.Request(0x2B)),
])
def test_requests_decode(pdu: bytes, want: wire.Request) -> None:
    assert wire.decode_request(pdu) == want


@pytest.mark.parametrize("pdu", [
    b"", b"\x03\x00\x10\x00", b"\x04\x00\x10\x00\x02\x00", b"\x05\x00\x02\x00\x01",
    b"\x06\x00", b"\x10\x03\xe8\x00\x02\x03\x00\x04\x00", b"\x10\x03\xe8\x00\x00\x00",
    b"\x10\x03\xe8\x00\x7c\xf8" + bytes(248), b"\x0f\x00\x00\x00\x0a\x01\x05",
])
def test_bodies_that_do_not_fit_their_function_code_are_malformed(pdu: bytes) -> None:
    assert wire.decode_request(pdu).malformed


def test_replies_encode_as_the_protocol_says() -> None:
    assert wire.registers_reply(4, [1, 0xABCD]) == b"\x04\x04\x00\x01\xab\xcd"
    assert wire.bits_reply(2, [True, False, True] + [False] * 6 + [True]) == b"\x02\x02\x05\x02"
    assert wire.exception_reply(0x83, 2) == b"\x83\x02"
    assert wire.write_reply(wire.Request(5, 3, 1, (1,))) == b"\x05\x00\x03\xff\x00"
    assert wire.write_reply(wire.Request(16, 1000, 2, (4, 1))) == b"\x10\x03\xe8\x00\x02"


# --------------------------------------------------------------------------- the bit map
@pytest.mark.parametrize("invalid_slots", [(), (1,), (0, 2, 3)])
def test_discrete_inputs_mirror_the_flags_of_the_same_block(invalid_slots) -> None:
    fv = truth_fv(12, invalid_slots=invalid_slots, desired={2: {"cx_mm": 1.0}})
    block = rm.encode_read_block(rm.Context(fv, IDENTITY, "ABCD"))
    di = bits.discrete_inputs(block)
    regs = rm.decode_block(block, 0)
    for flag in StatusFlags:
        assert di[flag.bit_length() - 1] == bool(regs["status_flags"] & flag), flag
    for n in range(rm.MAX_TARGETS):
        assert di[bits.DI_VALID_BASE + n] == bool(regs[f"t{n}_flags"] & rm.TARGET_FLAG_VALID)
        assert di[bits.DI_VALID_BASE + n] == (n not in invalid_slots)
        assert di[bits.DI_DESIRED_BASE + n] == (n == 2)


def test_coil_writes_decide_one_command() -> None:
    d = bits.decide_coil_write(0, [1])
    assert d.refusal is None and d.command == cmds.Pause() and d.command_code == rm.Command.PAUSE
    d = bits.decide_coil_write(0, [0, 0, 1, 0])
    assert d.command == cmds.Release(None) and d.command_code == rm.Command.RELEASE
    assert bits.decide_coil_write(0, [0, 0]) == rm.WriteDecision()  # nothing ON: nothing
    assert bits.decide_coil_write(0, [1, 1]).refusal == rm.Refusal.ILLEGAL_VALUE
    assert bits.decide_coil_write(len(bits.COILS) - 1, [0, 0]).refusal == rm.Refusal.ILLEGAL_ADDRESS
    assert bits.decide_coil_write(0, [1], read_only=True).refusal == rm.Refusal.ILLEGAL_ADDRESS
    assert bits.check_bit_read(0, 0, 16) == rm.Refusal.ILLEGAL_VALUE
    assert bits.check_bit_read(10, 7, 16) == rm.Refusal.ILLEGAL_ADDRESS
    assert bits.check_bit_read(0, 16, 16) is None
    assert "| 16 | T0_VALID |" in bits.markdown()
