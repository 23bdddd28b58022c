"""The serial stream's telegrams: the two formats, and how a reader takes them off the line.

``serial.format`` chooses one (both described with a worked example in docs/serial.md):

- ``binary``: sync 0xA5 0x5A, length, format version, sequence, heartbeat, status, error code,
  processing time and latency, then one record per target (id, flags, 13 feature floats, 4 error
  floats), then the servo record (flags, vx, vy, wz float32), then a CRC-16/CCITT-FALSE;
  every multi-byte field little-endian. Format version 2 (1 had no servo record).
- ``ascii``: one NMEA-style line ``$SNTRK,...*CS`` with an XOR checksum, ending in CR LF; the
  servo fields (flags, vx, vy, wz) come last.

Values follow the same fail-safe rule as the registers: a target's values and errors are 0 and
its valid bit clear unless the frame and the target are valid (``telegram_from``); the servo
velocity is 0 and its VALID bit clear unless the frame is valid and the command is valid and
not expired (``servo_record``: the rule and bits of the registers' ``servo_flags``).
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass

from daemon.features import (
    FEATURE_FIELDS,
    SERVO_FIELDS,
    FeatureVector,
    finite32,
    target_publishable,
)

SYNC = b"\xa5\x5a"
FORMAT_VERSION = 2
ASCII_TALKER = "SNTRK"
TARGET_VALID = 1 << 0
TARGET_DESIRED_SET = 1 << 1
MAX_TELEGRAM_TARGETS = 255
#: the servo record's flags: the bits of Modbus ``servo_flags`` (tests check they agree)
SERVO_VALID = 1 << 0
SERVO_ACTIVE = 1 << 1
SERVO_LIMITED = 1 << 2

_HEADER = struct.Struct("<BIHHHffB")  # version, seq, heartbeat, flags, error, proc, latency, n
_TARGET = struct.Struct(f"<BB{len(FEATURE_FIELDS) + len(SERVO_FIELDS)}f")
_SERVO = struct.Struct("<B3f")  # servo flags, vx mm/s, vy mm/s, wz deg/s
_LEN = struct.Struct("<H")
_CRC = struct.Struct("<H")


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final XOR."""
    return binascii.crc_hqx(data, 0xFFFF)


def nmea_checksum(body: str) -> int:
    """XOR of every character between '$' and '*'."""
    cs = 0
    for b in body.encode("ascii"):
        cs ^= b
    return cs


@dataclass(frozen=True, slots=True)
class TargetRecord:
    target_id: int
    flags: int
    values: tuple[float, ...]  # FEATURE_FIELDS order
    errors: tuple[float, ...]  # SERVO_FIELDS order


@dataclass(frozen=True, slots=True)
class Telegram:
    """One telegram's content (what a reader decodes)."""

    seq: int
    heartbeat: int
    flags: int
    error_code: int
    proc_ms: float
    latency_ms: float
    targets: tuple[TargetRecord, ...]
    #: SERVO_VALID | SERVO_ACTIVE | SERVO_LIMITED (0: no command)
    servo_flags: int = 0
    #: (vx mm/s, vy mm/s, wz deg/s) in the probe frame; zeros unless SERVO_VALID
    servo: tuple[float, float, float] = (0.0, 0.0, 0.0)


def servo_record(fv: FeatureVector, now_s: float = 0.0
                 ) -> tuple[tuple[float, float, float], int]:
    """The servo velocity as sent and its flags: zero and VALID clear unless the vector is
    valid and its command valid, not expired at ``now_s`` (0: no clock) and finite."""
    cmd = fv.servo
    if cmd is None:
        return (0.0, 0.0, 0.0), 0
    live = cmd.live(now_s) if now_s > 0.0 else cmd
    bits = SERVO_ACTIVE if cmd.active else 0
    v = live.velocity
    if not (fv.valid and live.valid and all(finite32(x) for x in v)):
        return (0.0, 0.0, 0.0), bits
    return v, bits | SERVO_VALID | (SERVO_LIMITED if live.limited else 0)


def telegram_from(fv: FeatureVector, now_s: float = 0.0) -> Telegram:
    """The telegram for one FeatureVector (fail safe: zeros where not valid); the servo
    command as live at ``now_s`` (0: as it is; the writer has already made it live)."""
    recs = []
    for t in fv.targets[:MAX_TELEGRAM_TARGETS]:
        ok = target_publishable(fv, t)
        desired = fv.desired.get(t.target_id)
        flags = (TARGET_VALID if ok else 0) | (TARGET_DESIRED_SET if desired else 0)
        values = t.values() if ok else (0.0,) * len(FEATURE_FIELDS)
        errors = t.errors(desired) if ok else (0.0,) * len(SERVO_FIELDS)
        recs.append(TargetRecord(t.target_id & 0xFF, flags, values, errors))
    servo, servo_bits = servo_record(fv, now_s)
    return Telegram(
        seq=fv.seq & 0xFFFFFFFF,
        heartbeat=fv.heartbeat & 0xFFFF,
        flags=int(fv.flags) & 0xFFFF,
        error_code=int(fv.error_code) & 0xFFFF,
        proc_ms=float(fv.proc_ms),
        latency_ms=float(fv.latency_ms),
        targets=tuple(recs),
        servo_flags=servo_bits & 0xFF,
        servo=servo,
    )


def _f32(x: float) -> float:
    return x if abs(x) <= 3.4e38 else float("nan")


def encode_binary(tg: Telegram) -> bytes:
    body = _HEADER.pack(FORMAT_VERSION, tg.seq, tg.heartbeat, tg.flags, tg.error_code,
                        _f32(tg.proc_ms), _f32(tg.latency_ms), len(tg.targets))
    body += b"".join(
        _TARGET.pack(r.target_id, r.flags, *(_f32(v) for v in (*r.values, *r.errors)))
        for r in tg.targets
    )
    body += _SERVO.pack(tg.servo_flags, *(_f32(v) for v in tg.servo))
    head = SYNC + _LEN.pack(len(body))
    return head + body + _CRC.pack(crc16(head + body))


class TelegramError(ValueError):
    """A telegram that does not decode (bad sync, length, CRC or checksum)."""


def decode_binary(data: bytes) -> Telegram:
    """Decode exactly one binary telegram (raises TelegramError)."""
    if len(data) < 4 + _HEADER.size + 2 or data[:2] != SYNC:
        raise TelegramError("no sync or too short")
    (length,) = _LEN.unpack_from(data, 2)
    if len(data) != 4 + length + 2:
        raise TelegramError(f"length field {length} does not match {len(data) - 6} bytes")
    (crc,) = _CRC.unpack_from(data, 4 + length)
    if crc != crc16(data[: 4 + length]):
        raise TelegramError("CRC mismatch")
    version, seq, hb, flags, err, proc, lat, n = _HEADER.unpack_from(data, 4)
    if version != FORMAT_VERSION:
        raise TelegramError(f"format version {version}")
    if length != _HEADER.size + n * _TARGET.size + _SERVO.size:
        raise TelegramError(f"length {length} does not fit {n} targets and the servo record")
    recs = []
    nf = len(FEATURE_FIELDS)
    for i in range(n):
        tid, tflags, *vals = _TARGET.unpack_from(data, 4 + _HEADER.size + i * _TARGET.size)
        recs.append(TargetRecord(tid, tflags, tuple(vals[:nf]), tuple(vals[nf:])))
    sflags, vx, vy, wz = _SERVO.unpack_from(data, 4 + _HEADER.size + n * _TARGET.size)
    return Telegram(seq, hb, flags, err, proc, lat, tuple(recs), sflags, (vx, vy, wz))


def read_binary(buf: bytearray) -> tuple[list[Telegram], int]:
    """Take every complete telegram off the front of ``buf``, as a reader should.

    Find the sync, wait for the whole telegram, check it; on a bad one skip one byte and look
    for the next sync (a truncated telegram must not hide the good one inside it). Returns the
    telegrams and the number of bad ones skipped; incomplete data stays in ``buf``.
    """
    good: list[Telegram] = []
    bad = 0
    while True:
        i = buf.find(SYNC)
        if i < 0:
            del buf[: max(0, len(buf) - 1)]
            return good, bad
        del buf[:i]
        if len(buf) < 4:
            return good, bad
        (length,) = _LEN.unpack_from(buf, 2)
        total = 4 + length + 2
        if len(buf) < total:
            return good, bad
        try:
            good.append(decode_binary(bytes(buf[:total])))
        except TelegramError:
            bad += 1
            del buf[:1]
            continue
        del buf[:total]


_ASCII_SERVO_FIELDS = 4  # flags, vx, vy, wz


def _fmt(x: float) -> str:
    return f"{x:.3f}"


def encode_ascii(tg: Telegram) -> bytes:
    parts = [ASCII_TALKER, str(tg.seq), str(tg.heartbeat), f"{tg.flags:04X}", str(tg.error_code),
             _fmt(tg.proc_ms), _fmt(tg.latency_ms), str(len(tg.targets))]
    for r in tg.targets:
        parts += [str(r.target_id), str(r.flags), *(_fmt(v) for v in (*r.values, *r.errors))]
    parts += [str(tg.servo_flags), *(_fmt(v) for v in tg.servo)]
    body = ",".join(parts)
    return f"${body}*{nmea_checksum(body):02X}\r\n".encode("ascii")


def decode_ascii(line: bytes | str) -> Telegram:
    """Decode one ASCII line (with or without CR LF; raises TelegramError)."""
    s = line.decode("ascii", "replace") if isinstance(line, bytes) else line
    s = s.strip()
    if not s.startswith("$") or "*" not in s:
        raise TelegramError("no '$' or '*'")
    body, cs = s[1:].rsplit("*", 1)
    try:
        if int(cs, 16) != nmea_checksum(body):
            raise TelegramError("checksum mismatch")
        f = body.split(",")
        if f[0] != ASCII_TALKER:
            raise TelegramError(f"talker {f[0]!r}")
        n = int(f[7])
        per = 2 + len(FEATURE_FIELDS) + len(SERVO_FIELDS)
        if len(f) != 8 + n * per + _ASCII_SERVO_FIELDS:
            raise TelegramError(f"{len(f)} fields do not fit {n} targets and the servo")
        recs = []
        nf = len(FEATURE_FIELDS)
        for i in range(n):
            r = f[8 + i * per : 8 + (i + 1) * per]
            vals = tuple(float(x) for x in r[2:])
            recs.append(TargetRecord(int(r[0]), int(r[1]), vals[:nf], vals[nf:]))
        sv = f[8 + n * per :]
        vx, vy, wz = (float(x) for x in sv[1:])
        return Telegram(int(f[1]), int(f[2]), int(f[3], 16), int(f[4]), float(f[5]),
                        float(f[6]), tuple(recs), int(sv[0]), (vx, vy, wz))
    except (ValueError, IndexError) as err:
        if isinstance(err, TelegramError):
            raise
        raise TelegramError(f"bad field: {err}") from None
