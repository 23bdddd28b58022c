"""A seeded generator of hostile Modbus TCP traffic, and the client that sends it and checks it.

``generate(seed, frames)`` gives ``Session``s, each one connection's traffic: good reads of
registers and bits, requests the server must refuse (bad addresses, counts, function codes,
units, bodies, writes to read-only or unmapped registers, out-of-range values, two coils at
once), all with the answer they must get; sent pipelined (several requests in one segment),
split (one request over several segments), truncated (the connection dropped inside a
request), or ended by a lying MBAP header or garbage (the server must answer what came before
and close). No frame carries a command the server would accept: a fuzzed daemon keeps its
state. ``run_sessions(host, port, sessions, concurrency)`` sends them and compares every
answer with its expectation (``FuzzResult``). Used by ``tests/test_modbus_fuzz.py`` (10^4
frames) and ``bench/modbus_fuzz.py`` (10^5).
"""

from __future__ import annotations

import asyncio
import contextlib
import random
import struct
from collections import Counter
from dataclasses import dataclass, field

from daemon import registers as rm
from daemon.registers import bits

UNIT = 1
_MBAP = struct.Struct(">HHHB")
_UNSERVED = [7, 8, 11, 12, 17, 20, 21, 22, 23, 24, 43] + list(range(0x41, 0x80))


@dataclass
class Session:
    """One connection: ``segments`` sent in order; ``expect`` the (transaction id, answer)
    pairs due, in order ("ok" or an exception code "01".."0B"); ``ending``: "close" (the client
    closes), "truncated" (the client closes inside a request), "lying" (the server closes)."""

    segments: list[bytes] = field(default_factory=list)
    expect: list[tuple[int, str, int]] = field(default_factory=list)  # + reply PDU length
    kinds: list[str] = field(default_factory=list)
    ending: str = "close"


@dataclass
class FuzzResult:
    frames_by_kind: Counter[str] = field(default_factory=Counter)
    answers_by_code: Counter[str] = field(default_factory=Counter)
    sessions: int = 0
    pipelined_segments: int = 0
    closed_by_server: int = 0
    mismatches: list[str] = field(default_factory=list)  #: the first 20
    mismatch_count: int = 0
    missing: int = 0

    def bad(self, text: str) -> None:
        self.mismatch_count += 1
        if len(self.mismatches) < 20:
            self.mismatches.append(text)


def _adu(tid: int, pdu: bytes, unit: int = UNIT, proto: int = 0) -> bytes:
    return _MBAP.pack(tid, proto, len(pdu) + 1, unit) + pdu


def _unmapped_holding(rng: random.Random) -> int:
    while True:
        a = rng.randint(rm.READ_BLOCK_COUNT, 0xFFF0)
        if not any(lo <= a < hi for lo, hi in rm.holding_ranges()):
            return a


def _frame(rng: random.Random) -> tuple[str, bytes, int, str, int]:
    """(kind, pdu, unit, expected answer, reply PDU length; -1: an exception, 2)."""
    r = rng.random()
    if r < 0.30:
        fc = rng.choice((3, 4))
        count = rng.randint(1, min(rm.MAX_READ_COUNT, rm.READ_BLOCK_COUNT))
        address = rng.randint(0, rm.READ_BLOCK_COUNT - count)
        return "good read", struct.pack(">BHH", fc, address, count), UNIT, "ok", 2 + 2 * count
    if r < 0.40:
        fc, size = rng.choice(((1, bits.COIL_COUNT), (2, bits.DISCRETE_INPUT_COUNT)))
        count = rng.randint(1, size)
        address = rng.randint(0, size - count)
        return "good bit read", struct.pack(">BHH", fc, address, count), UNIT, "ok", \
            2 + (count + 7) // 8
    if r < 0.47:
        address = rng.randint(rm.READ_BLOCK_COUNT, 0xFFFF)
        return "bad address", struct.pack(">BHH", 4, address, rng.randint(1, 125)), UNIT, \
            "02", -1
    if r < 0.54:
        fc = rng.choice((1, 2, 3, 4))
        limit = 2000 if fc < 3 else rm.MAX_READ_COUNT
        count = rng.choice((0, rng.randint(limit + 1, 0xFFFF)))
        return "bad count", struct.pack(">BHH", fc, 0, count), UNIT, "03", -1
    if r < 0.61:
        fc = rng.choice(_UNSERVED + [rng.randint(0x80, 0xFF)])
        return "bad function", bytes([fc]) + rng.randbytes(rng.randint(0, 8)), UNIT, "01", -1
    if r < 0.68:
        return "malformed body", _malformed(rng), UNIT, "03", -1
    if r < 0.74:
        unit = rng.choice([u for u in range(256) if u != UNIT])
        return "other unit", struct.pack(">BHH", 4, 0, 10), unit, "0B", -1
    if r < 0.90:
        return _refused_write(rng)
    coil = rng.randint(0, len(bits.COILS) - 1)
    return "coil off", struct.pack(">BHH", 5, coil, 0), UNIT, "ok", 5


def _malformed(rng: random.Random) -> bytes:
    choice = rng.randrange(3)
    if choice == 0:
        n = rng.choice((0, 1, 2, 3, 5, 6, 9))
        return bytes([rng.choice((1, 2, 3, 4, 6))]) + rng.randbytes(n)
    if choice == 1:
        return struct.pack(">BHH", 5, 0, rng.choice((1, 0x00FF, 0xFF01, 0x1234)))
    count = rng.randint(1, 10)
    nbytes = 2 * count + rng.choice((-1, 1, 2))
    return struct.pack(">BHHB", 16, rm.COMMAND_BASE, count, nbytes & 0xFF) + bytes(2 * count)


def _refused_write(rng: random.Random) -> tuple[str, bytes, int, str, int]:
    choice = rng.randrange(5)
    if choice == 0:  # the read-only mirror
        pdu = struct.pack(">BHH", 6, rng.randrange(rm.READ_BLOCK_COUNT), rng.randrange(65536))
        return "write read-only", pdu, UNIT, "02", -1
    if choice == 1:
        pdu = struct.pack(">BHH", 6, _unmapped_holding(rng), rng.randrange(65536))
        return "write unmapped", pdu, UNIT, "02", -1
    if choice == 2:  # no such command
        pdu = struct.pack(">BHH", 6, rm.COMMAND_BASE, rng.randint(1000, 0xFFFF))
        return "write out of range", pdu, UNIT, "03", -1
    if choice == 3:  # a coordinate that is not finite
        nan = struct.unpack(">2H", struct.pack(">f", float("nan")))
        pdu = struct.pack(">BHHB2H", 16, rm.BY_NAME["cmd_x_px"].address, 2, 4, *nan)
        return "write out of range", pdu, UNIT, "03", -1
    pdu = struct.pack(">BHHBB", 15, 0, 2, 1, 0b11)  # two commands at once
    return "two coils on", pdu, UNIT, "03", -1


def generate(seed: int, frames: int) -> list[Session]:
    """Sessions holding ``frames`` frames in all (seeded: the same seed, the same traffic)."""
    rng = random.Random(seed)
    out: list[Session] = []
    tid, sent = 0, 0
    while sent < frames:
        s = Session()
        for _ in range(rng.randint(1, 12)):
            batch = []
            for _ in range(rng.choice((1, 1, 1, 2, 4, 8))):
                tid = (tid + 1) & 0xFFFF
                kind, pdu, unit, answer, size = _frame(rng)
                batch.append(_adu(tid, pdu, unit))
                s.kinds.append(kind)
                s.expect.append((tid, answer, size))
            data = b"".join(batch)
            if len(batch) == 1 and rng.random() < 0.15:
                cut = sorted(rng.sample(range(1, len(data)), min(2, len(data) - 1)))
                s.segments += [data[: cut[0]], data[cut[0] : cut[-1]], data[cut[-1] :]]
                s.kinds[-1] += " (split)"
            else:
                s.segments.append(data)
        _ending(rng, s)
        sent += len(s.kinds)
        out.append(s)
    return out


def _ending(rng: random.Random, s: Session) -> None:
    r = rng.random()
    if r < 0.08:
        whole = _adu(0, struct.pack(">BHH", 4, 0, 10))
        s.segments.append(whole[: rng.randint(1, len(whole) - 1)])
        s.kinds.append("truncated")
        s.ending = "truncated"
    elif r < 0.16:
        proto, length = rng.choice(((rng.randint(1, 0xFFFF), 6), (0, 0), (0, 1),
                                    (0, rng.randint(255, 0xFFFF))))
        s.segments.append(_MBAP.pack(7, proto, length, UNIT) + rng.randbytes(rng.randint(0, 20)))
        s.kinds.append("lying header")
        s.ending = "lying"
    elif r < 0.20:
        junk = bytearray(rng.randbytes(rng.randint(8, 300)))
        junk[2] |= 0x80  # a protocol id that is not 0: garbage reads as a lying header
        s.segments.append(bytes(junk))
        s.kinds.append("garbage")
        s.ending = "lying"


# --------------------------------------------------------------------------- the client
async def _read_replies(reader: asyncio.StreamReader, n: int, timeout_s: float
                        ) -> tuple[list[tuple[int, bytes]], bool]:
    """Up to ``n`` replies (transaction id, PDU); True when the server closed first."""
    out: list[tuple[int, bytes]] = []
    try:
        async with asyncio.timeout(timeout_s):
            while len(out) < n:
                head = await reader.readexactly(7)
                tid, _proto, length, _unit = _MBAP.unpack(head)
                out.append((tid, await reader.readexactly(length - 1)))
    except asyncio.IncompleteReadError:
        return out, True
    except TimeoutError:
        return out, False
    return out, False


def _check(s: Session, replies: list[tuple[int, bytes]], res: FuzzResult) -> None:
    for (tid, want, size), (got_tid, pdu) in zip(s.expect, replies, strict=False):
        code = "ok" if pdu and pdu[0] < 0x80 else (f"{pdu[1]:02X}" if len(pdu) > 1 else "?")
        res.answers_by_code[code] += 1
        want_len = 2 if want != "ok" else size
        if got_tid != tid or code != want or len(pdu) != want_len:
            res.bad(f"tid {tid}: want {want} ({want_len} bytes), got tid {got_tid} {pdu.hex()}")
    res.missing += max(0, len(s.expect) - len(replies))


async def _session(host: str, port: int, s: Session, res: FuzzResult, timeout_s: float) -> None:
    reader, writer = await asyncio.open_connection(host, port)
    try:
        tail = s.segments[-1:] if s.ending != "close" else []
        for seg in s.segments[: len(s.segments) - len(tail)]:
            writer.write(seg)
            await writer.drain()
        replies, closed = await _read_replies(reader, len(s.expect), timeout_s)
        _check(s, replies, res)
        for seg in tail:
            writer.write(seg)
            await writer.drain()
        if s.ending == "lying":
            try:
                async with asyncio.timeout(timeout_s):
                    closed = closed or await reader.read(1) == b""
            except (TimeoutError, ConnectionError):
                closed = False
            if closed:
                res.closed_by_server += 1
            else:
                res.bad(f"a lying header left the connection open ({s.kinds[-1]})")
    finally:
        writer.close()
        with contextlib.suppress(ConnectionError, OSError):
            await writer.wait_closed()


async def run_sessions(host: str, port: int, sessions: list[Session], concurrency: int = 16,
                       timeout_s: float = 20.0) -> FuzzResult:
    """Send every session (``concurrency`` connections at a time) and check every answer."""
    res = FuzzResult(sessions=len(sessions))
    for s in sessions:
        res.frames_by_kind.update(s.kinds)
        res.pipelined_segments += sum(1 for seg in s.segments if _frames_in(seg) > 1)
    queue: asyncio.Queue[Session] = asyncio.Queue()
    for s in sessions:
        queue.put_nowait(s)

    async def worker() -> None:
        while not queue.empty():
            s = queue.get_nowait()
            try:
                await _session(host, port, s, res, timeout_s)
            except OSError as err:
                res.missing += len(s.expect)
                res.bad(f"connection failed: {err}")

    await asyncio.gather(*(worker() for _ in range(concurrency)))
    return res


def _frames_in(seg: bytes) -> int:
    """Whole MBAP frames at the start of a segment (for counting pipelined segments)."""
    n, pos = 0, 0
    while len(seg) - pos >= 7:
        _tid, proto, length, _unit = _MBAP.unpack_from(seg, pos)
        if proto or not 2 <= length <= 254 or pos + 6 + length > len(seg):
            break
        n, pos = n + 1, pos + 6 + length
    return n
