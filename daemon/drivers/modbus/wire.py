"""Modbus PDUs of the function codes the server answers: requests decoded, replies encoded.

Pure functions of bytes, the same for TCP and RTU. What a request means (counts, addresses,
values, commands) is decided in ``server.py`` with ``daemon.registers``; here only the layout
of the application protocol (Modbus Application Protocol v1.1b3, section 6):

- FC01/FC02 read coils / discrete inputs, FC03/FC04 read holding / input registers: address,
  count; FC05 write single coil (0xFF00 on, 0x0000 off), FC06 write single register: address,
  value; FC15/FC16 write multiple coils / registers: address, count, byte count, data.
- ``decode_request`` never raises: a body that does not match its function code's layout
  (short, long, a byte count that disagrees with the count, a coil value other than
  0xFF00/0x0000) comes back ``malformed`` (exception 03, as the protocol says).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum


class Fc(IntEnum):
    READ_COILS = 1
    READ_DISCRETE_INPUTS = 2
    READ_HOLDING = 3
    READ_INPUT = 4
    WRITE_COIL = 5
    WRITE_REGISTER = 6
    WRITE_COILS = 15
    WRITE_REGISTERS = 16


#: exception codes of the protocol the server uses
ILLEGAL_FUNCTION = 0x01
ILLEGAL_ADDRESS = 0x02
ILLEGAL_VALUE = 0x03
DEVICE_BUSY = 0x06
GATEWAY_NO_RESPONSE = 0x0B

#: the largest FC01/FC02 read (2000 bits) and FC15 write (1968 bits)
MAX_READ_BITS = 2000
MAX_WRITE_BITS = 1968
#: the largest FC16 write (123 registers)
MAX_WRITE_REGISTERS = 123

_AC = struct.Struct(">HH")
_COIL_ON, _COIL_OFF = 0xFF00, 0x0000


@dataclass(frozen=True, slots=True)
class Request:
    """One decoded request. ``values``: the registers (FC06, FC16) or bits 0/1 (FC05, FC15)."""

    function: int
    address: int = 0
    count: int = 0
    values: tuple[int, ...] = ()
    malformed: bool = False


def decode_request(pdu: bytes) -> Request:
    """The request in ``pdu`` (function code first). Unknown codes: function and nothing else."""
    if not pdu:
        return Request(0, malformed=True)
    fc, body = pdu[0], pdu[1:]
    if fc in (Fc.READ_COILS, Fc.READ_DISCRETE_INPUTS, Fc.READ_HOLDING, Fc.READ_INPUT):
        if len(body) != 4:
            return Request(fc, malformed=True)
        address, count = _AC.unpack(body)
        return Request(fc, address, count)
    if fc in (Fc.WRITE_COIL, Fc.WRITE_REGISTER):
        if len(body) != 4:
            return Request(fc, malformed=True)
        address, value = _AC.unpack(body)
        if fc == Fc.WRITE_COIL:
            if value not in (_COIL_ON, _COIL_OFF):
                return Request(fc, address, 1, malformed=True)
            return Request(fc, address, 1, (1 if value == _COIL_ON else 0,))
        return Request(fc, address, 1, (value,))
    if fc in (Fc.WRITE_COILS, Fc.WRITE_REGISTERS):
        return _decode_multiple(fc, body)
    return Request(fc)


def _decode_multiple(fc: int, body: bytes) -> Request:
    if len(body) < 5:
        return Request(fc, malformed=True)
    address, count = _AC.unpack_from(body)
    nbytes, data = body[4], body[5:]
    if fc == Fc.WRITE_REGISTERS:
        ok = 1 <= count <= MAX_WRITE_REGISTERS and nbytes == 2 * count == len(data)
        if not ok:
            return Request(fc, address, count, malformed=True)
        return Request(fc, address, count, struct.unpack(f">{count}H", data))
    ok = 1 <= count <= MAX_WRITE_BITS and nbytes == (count + 7) // 8 == len(data)
    if not ok:
        return Request(fc, address, count, malformed=True)
    bits = tuple((data[i // 8] >> (i % 8)) & 1 for i in range(count))
    return Request(fc, address, count, bits)


def exception_reply(fc: int, code: int) -> bytes:
    return bytes([(fc & 0x7F) | 0x80, code])


def registers_reply(fc: int, regs: list[int]) -> bytes:
    """FC03/FC04: byte count, then the registers big-endian."""
    return struct.pack(f">BB{len(regs)}H", fc, 2 * len(regs), *regs)


def bits_reply(fc: int, bits: list[bool] | list[int]) -> bytes:
    """FC01/FC02: byte count, then the bits, the first in the lowest bit of the first byte."""
    packed = bytearray((len(bits) + 7) // 8)
    for i, b in enumerate(bits):
        if b:
            packed[i // 8] |= 1 << (i % 8)
    return bytes([fc, len(packed)]) + bytes(packed)


def write_reply(req: Request) -> bytes:
    """FC05/FC06 echo address and value; FC15/FC16 answer address and count."""
    if req.function == Fc.WRITE_COIL:
        value = _COIL_ON if req.values[0] else _COIL_OFF
        return bytes([req.function]) + _AC.pack(req.address, value)
    if req.function == Fc.WRITE_REGISTER:
        return bytes([req.function]) + _AC.pack(req.address, req.values[0])
    return bytes([req.function]) + _AC.pack(req.address, req.count)
