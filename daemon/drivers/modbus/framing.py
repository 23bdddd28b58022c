"""Modbus framing: where one request ends on the wire, apart from any socket or serial port.

Pure and incremental, so they are tested byte by byte (``tests/test_modbus_framing.py``):

- ``MbapFramer`` (Modbus TCP): bytes in, every complete ADU out, in order, however the wire
  splits or joins them (several requests in one segment, one request over many); a header
  that cannot be true (protocol id not 0, a length below 2 or above 254) is a
  ``FramingError``: nothing after it can be trusted, so the connection is closed;
- ``RtuFramer`` (Modbus RTU): bytes in, every frame with a good CRC out; the length of a request
  follows from its function code (and byte count); bytes that are no frame are skipped one at a
  time until a frame lines up (resynchronisation), and a silence on the line (``gap``) drops a
  partial frame.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

#: MBAP header: transaction id, protocol id, length (unit id + PDU), unit id
MBAP_HEADER = struct.Struct(">HHHB")
MBAP_HEADER_LEN = 7
#: the longest PDU (Modbus application protocol: 253 bytes), so length <= 254
MAX_PDU_LEN = 253
#: the longest RTU frame: address + PDU + CRC
MAX_RTU_LEN = 256


class FramingError(ValueError):
    """A header no honest client sends; ``reason`` says which field lied."""


@dataclass(frozen=True, slots=True)
class Adu:
    """One request as framed: its transaction id (TCP; 0 over RTU), unit id and PDU."""

    transaction: int
    unit: int
    pdu: bytes


class MbapFramer:
    """Modbus TCP framing of one connection's byte stream."""

    def __init__(self) -> None:
        self._buf = bytearray()

    @property
    def pending(self) -> int:
        """Bytes of an incomplete ADU held back."""
        return len(self._buf)

    def feed(self, data: bytes) -> tuple[list[Adu], FramingError | None]:
        """Every complete ADU in the stream so far, and the header error that ends it (the
        ADUs before a lying header are still returned, so they are answered)."""
        buf = self._buf
        buf += data
        out: list[Adu] = []
        pos = 0
        error: FramingError | None = None
        while len(buf) - pos >= MBAP_HEADER_LEN:
            tid, proto, length, unit = MBAP_HEADER.unpack_from(buf, pos)
            if proto != 0:
                error = FramingError(f"protocol id {proto} (not 0)")
            elif length < 2 or length > MAX_PDU_LEN + 1:
                error = FramingError(f"length {length} (2..{MAX_PDU_LEN + 1})")
            if error is not None:
                break
            end = pos + 6 + length
            if end > len(buf):
                break
            out.append(Adu(tid, unit, bytes(buf[pos + MBAP_HEADER_LEN : end])))
            pos = end
        del buf[:pos]
        if error is not None:
            buf.clear()
        return out, error


def mbap(adu: Adu) -> bytes:
    """An ADU as Modbus TCP bytes (header + PDU)."""
    return MBAP_HEADER.pack(adu.transaction, 0, len(adu.pdu) + 1, adu.unit) + adu.pdu


# --------------------------------------------------------------------------- RTU
def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview) -> int:
    """Modbus CRC-16 (polynomial 0xA001 reflected, initial 0xFFFF)."""
    crc = 0xFFFF
    table = _CRC_TABLE
    for b in data:
        crc = (crc >> 8) ^ table[(crc ^ b) & 0xFF]
    return crc


def rtu(unit: int, pdu: bytes) -> bytes:
    """An RTU frame: address, PDU, CRC (low byte first)."""
    body = bytes([unit]) + pdu
    return body + struct.pack("<H", crc16(body))


#: request length (address .. CRC) by function code, where fixed
_FIXED_LEN = {1: 8, 2: 8, 3: 8, 4: 8, 5: 8, 6: 8, 7: 4, 8: 8, 11: 4, 12: 4, 17: 4, 22: 10,
              24: 6}
#: function codes whose request carries a byte count: (offset of the count, bytes before data)
_COUNTED = {15: (6, 7), 16: (6, 7), 20: (2, 3), 21: (2, 3), 23: (10, 11)}


def rtu_request_len(buf: bytes | bytearray) -> int | None:
    """The length of the request at the start of ``buf``, or None when it cannot be told
    (yet: too few bytes; or ever: a function code without a known layout)."""
    if len(buf) < 2:
        return None
    fc = buf[1]
    if fc in _FIXED_LEN:
        return _FIXED_LEN[fc]
    if fc in _COUNTED:
        at, head = _COUNTED[fc]
        return head + buf[at] + 2 if len(buf) > at else None
    return None


class RtuFramer:
    """Modbus RTU framing of one serial line's byte stream (requests, as a server sees them)."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.skipped_bytes = 0  #: bytes dropped as no part of a frame (noise, partial frames)

    @property
    def pending(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[Adu]:
        """Every frame with a good CRC found so far (in order)."""
        buf = self._buf
        buf += data
        out: list[Adu] = []
        while len(buf) >= 4:
            if not 0 < buf[1] < 0x80:  # no request has this function code
                self._skip(1)
                continue
            n = rtu_request_len(buf)
            if n is None and buf[1] in _COUNTED:
                break  # the byte count has not arrived yet
            if n is None:
                n = self._crc_match(buf)
                if n is None:
                    later = self._later_frame(buf)
                    if later is None and len(buf) < MAX_RTU_LEN:
                        break  # may still complete; a gap drops it
                    self._skip(later or 1)
                    continue
            if n > len(buf):
                break
            if crc16(memoryview(buf)[: n - 2]) == buf[n - 2] | buf[n - 1] << 8:
                out.append(Adu(0, buf[0], bytes(buf[1 : n - 2])))
                del buf[:n]
            else:
                self._skip(1)
        return out

    @staticmethod
    def _crc_match(buf: bytearray) -> int | None:
        """The shortest prefix (4.. bytes) ending in its own CRC: a request of a function code
        whose layout is not known here (answered 01 when it is for us)."""
        crc = 0xFFFF
        table = _CRC_TABLE
        for i in range(min(len(buf), MAX_RTU_LEN) - 2):
            crc = (crc >> 8) ^ table[(crc ^ buf[i]) & 0xFF]
            if i >= 1 and crc == buf[i + 1] | buf[i + 2] << 8:
                return i + 3
        return None

    @staticmethod
    def _later_frame(buf: bytearray) -> int | None:
        """The offset of the first whole request of a known layout with a good CRC after the
        start (the start being noise that no CRC ends yet)."""
        for k in range(1, len(buf) - 3):
            n = rtu_request_len(buf[k : k + 11])
            if n is None or k + n > len(buf):
                continue
            if crc16(memoryview(buf)[k : k + n - 2]) == buf[k + n - 2] | buf[k + n - 1] << 8:
                return k
        return None

    def _skip(self, n: int) -> None:
        del self._buf[:n]
        self.skipped_bytes += n

    def gap(self) -> int:
        """The line fell silent: drop a partial frame (RTU frames are sent without a pause);
        returns the bytes dropped."""
        n = len(self._buf)
        self._skip(n)
        return n
