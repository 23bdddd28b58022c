"""Serial feature stream: one telegram per published FeatureVector on a serial port (pyserial).

Two formats (``serial.format``), both described with a worked example in docs/serial.md:

- ``binary``: sync 0xA5 0x5A, length, format version, sequence, heartbeat, status, error code,
  processing time and latency, then one record per target (id, flags, 13 feature floats, 4 error
  floats), then a CRC-16/CCITT-FALSE; every multi-byte field little-endian.
- ``ascii``: one NMEA-style line ``$SNTRK,...*CS`` with an XOR checksum, ending in CR LF.

``publish`` never blocks: it appends to a small bounded queue; when the queue is full the oldest
telegram is dropped and counted (latest wins). A writer thread owns the port: a write that times
out drops that telegram, a port that fails (a USB adapter pulled out) is closed and reopened every
``reopen_interval_s`` until it returns; telegrams published meanwhile are dropped and counted.
Values follow the same fail-safe rule as the registers: a target's values and errors are 0 and its
valid bit clear unless the frame and the target are valid.

Expiry, on the writer thread's own clock: a vector past its ``t_expiry_s`` when its telegram is
encoded goes out expired (FEATURES_VALID, SOURCE_OK and every VALID bit clear, DATA_STALE set,
values 0), and when the newest telegram sent vouched for something and its expiry comes with no
successor queued, the writer sends it once more, expired: the same seq and heartbeat (nothing
new was published), the not-valid status. So a reader never gets a valid telegram past the
expiry, and learns of the expiry even while the daemon's loop is stalled.
"""

from __future__ import annotations

import binascii
import logging
import math
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Literal

import serial  # pyserial
from pydantic import Field

from daemon.commands import CommandQueue
from daemon.config import Section
from daemon.features import FEATURE_FIELDS, SERVO_FIELDS, FeatureVector, target_publishable
from daemon.outputs import OutputBase
from daemon.registry import OutputContext, OutputDriver

log = logging.getLogger("sonotrack.serial")

SYNC = b"\xa5\x5a"
FORMAT_VERSION = 1
ASCII_TALKER = "SNTRK"
TARGET_VALID = 1 << 0
TARGET_DESIRED_SET = 1 << 1
MAX_TELEGRAM_TARGETS = 255

_HEADER = struct.Struct("<BIHHHffB")  # version, seq, heartbeat, flags, error, proc, latency, n
_TARGET = struct.Struct(f"<BB{len(FEATURE_FIELDS) + len(SERVO_FIELDS)}f")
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


def telegram_from(fv: FeatureVector) -> Telegram:
    """The telegram for one FeatureVector (fail safe: zeros where not valid)."""
    recs = []
    for t in fv.targets[:MAX_TELEGRAM_TARGETS]:
        ok = target_publishable(fv, t)
        desired = fv.desired.get(t.target_id)
        flags = (TARGET_VALID if ok else 0) | (TARGET_DESIRED_SET if desired else 0)
        values = t.values() if ok else (0.0,) * len(FEATURE_FIELDS)
        errors = t.errors(desired) if ok else (0.0,) * len(SERVO_FIELDS)
        recs.append(TargetRecord(t.target_id & 0xFF, flags, values, errors))
    return Telegram(
        seq=fv.seq & 0xFFFFFFFF,
        heartbeat=fv.heartbeat & 0xFFFF,
        flags=int(fv.flags) & 0xFFFF,
        error_code=int(fv.error_code) & 0xFFFF,
        proc_ms=float(fv.proc_ms),
        latency_ms=float(fv.latency_ms),
        targets=tuple(recs),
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
    if length != _HEADER.size + n * _TARGET.size:
        raise TelegramError(f"length {length} does not fit {n} targets")
    recs = []
    nf = len(FEATURE_FIELDS)
    for i in range(n):
        tid, tflags, *vals = _TARGET.unpack_from(data, 4 + _HEADER.size + i * _TARGET.size)
        recs.append(TargetRecord(tid, tflags, tuple(vals[:nf]), tuple(vals[nf:])))
    return Telegram(seq, hb, flags, err, proc, lat, tuple(recs))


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


def _fmt(x: float) -> str:
    return f"{x:.3f}"


def encode_ascii(tg: Telegram) -> bytes:
    parts = [ASCII_TALKER, str(tg.seq), str(tg.heartbeat), f"{tg.flags:04X}", str(tg.error_code),
             _fmt(tg.proc_ms), _fmt(tg.latency_ms), str(len(tg.targets))]
    for r in tg.targets:
        parts += [str(r.target_id), str(r.flags), *(_fmt(v) for v in (*r.values, *r.errors))]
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
        if len(f) != 8 + n * per:
            raise TelegramError(f"{len(f)} fields do not fit {n} targets")
        recs = []
        nf = len(FEATURE_FIELDS)
        for i in range(n):
            r = f[8 + i * per : 8 + (i + 1) * per]
            vals = tuple(float(x) for x in r[2:])
            recs.append(TargetRecord(int(r[0]), int(r[1]), vals[:nf], vals[nf:]))
        return Telegram(int(f[1]), int(f[2]), int(f[3], 16), int(f[4]), float(f[5]),
                        float(f[6]), tuple(recs))
    except (ValueError, IndexError) as err:
        if isinstance(err, TelegramError):
            raise
        raise TelegramError(f"bad field: {err}") from None


class SerialOutput(OutputBase):
    """Output driver: ``start(commands)``, ``publish(fv)`` (never blocks), ``stop()``."""

    name = "serial"

    def __init__(self, cfg: SerialStreamConfig) -> None:
        self.cfg = cfg
        self._encode = encode_binary if cfg.format == "binary" else encode_ascii
        self._queue: deque[FeatureVector] = deque()
        self._cond = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._port: serial.Serial | None = None
        self.sent = 0
        self.dropped = 0
        self.expired = 0  # telegrams sent expired (encoded past their vector's expiry)
        self._vouching: FeatureVector | None = None  # newest sent, while its expiry is to come
        self.opens = 0
        self.connected = False
        self._warned = False

    # ------------------------------------------------------------------ Output interface
    def start(self, commands: CommandQueue | None = None) -> None:
        """Start the writer thread (the stream takes no commands)."""
        if self._thread is not None:
            return
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="serial-stream", daemon=True)
        self._thread.start()

    def publish(self, fv: FeatureVector) -> None:
        """Queue one telegram; drop (and count) the oldest when the port is behind."""
        with self._cond:
            if len(self._queue) >= self.cfg.queue_size:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(fv)
            self._cond.notify()

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._close()

    def stats(self) -> dict[str, Any]:
        return {"sent": self.sent, "dropped": self.dropped, "opens": self.opens,
                "connected": self.connected, "queued": len(self._queue),
                "expired": self.expired}

    # ------------------------------------------------------------------ writer thread
    def _open(self) -> bool:
        try:
            self._port = serial.Serial(self.cfg.port, self.cfg.baudrate, timeout=0,
                                       write_timeout=self.cfg.write_timeout_s)
        except (serial.SerialException, OSError, ValueError) as err:
            if not self._warned:
                log.warning("serial: cannot open %s (serial.port): %s; retrying every %.1f s",
                            self.cfg.port, err, self.cfg.reopen_interval_s)
                self._warned = True
            return False
        self.opens += 1
        self.connected = True
        self._warned = False
        log.info("serial: streaming %s telegrams on %s at %d baud", self.cfg.format,
                 self.cfg.port, self.cfg.baudrate)
        return True

    def _close(self) -> None:
        port, self._port = self._port, None
        self.connected = False
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                log.debug("serial: close", exc_info=True)

    def _drop_queued(self) -> None:
        with self._cond:
            self.dropped += len(self._queue)
            self._queue.clear()

    def _run(self) -> None:
        next_open = 0.0
        while True:
            if self._port is None:
                now = time.monotonic()
                if now >= next_open and not self._open():
                    next_open = now + self.cfg.reopen_interval_s
                if self._port is None:
                    self._drop_queued()
                    with self._cond:
                        if self._stopping:
                            return
                        self._cond.wait(timeout=max(0.01, next_open - time.monotonic()))
                    continue
            fv = self._next()
            if fv is None:
                return
            self._send(fv)

    def _next(self) -> FeatureVector | None:
        """The next vector to send: the oldest queued, or the newest sent once more when its
        expiry comes first; None when stopping."""
        with self._cond:
            while not self._queue and not self._stopping:
                due_s = self._vouching.t_expiry_s if self._vouching is not None else math.inf
                left_s = due_s - time.monotonic()
                if left_s <= 0:
                    fv, self._vouching = self._vouching, None
                    return fv
                self._cond.wait(timeout=min(left_s, 0.5))
            if self._stopping:
                return None
            return self._queue.popleft()

    def _send(self, fv: FeatureVector) -> None:
        """Encode at the last moment, on this thread's clock: past its expiry, expired."""
        out = fv.live(time.monotonic())
        if out is not fv:
            self.expired += 1
        self._vouching = out if out.vouches else None
        self._write(self._encode(telegram_from(out)))

    def _write(self, data: bytes) -> None:
        port = self._port
        assert port is not None
        try:
            port.write(data)
        except serial.SerialTimeoutException:
            self.dropped += 1  # the port cannot keep up (a partial telegram fails its CRC)
        except (serial.SerialException, OSError) as err:
            self.dropped += 1
            log.warning("serial: %s failed (%s); reopening", self.cfg.port, err)
            self._close()
        else:
            self.sent += 1


# --------------------------------------------------------------------------- the driver
class SerialStreamConfig(Section):
    """``[serial]``: the telegram stream."""

    enabled: bool = False
    port: str = Field("/dev/ttyUSB1", min_length=1)
    baudrate: int = Field(115200, gt=0)
    format: Literal["binary", "ascii"] = "binary"
    queue_size: int = Field(8, ge=1, le=1024, description="telegrams waiting; more are dropped")
    write_timeout_s: float = Field(0.5, gt=0)
    reopen_interval_s: float = Field(1.0, gt=0, description="retry period while the port is gone")


def _build(cfg: SerialStreamConfig, ctx: OutputContext) -> SerialOutput | None:
    return SerialOutput(cfg) if cfg.enabled else None


DRIVER = OutputDriver("serial", SerialStreamConfig, _build, order=20)
