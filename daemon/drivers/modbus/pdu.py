"""PDU shims for pymodbus: what the protocol stack answers before the data store is asked.

- every function code the map does not serve (``registers.SUPPORTED_FUNCTION_CODES``) is
  answered with exception 01, also the ones pymodbus does not know (over TCP);
- FC03/FC04 with a bad count reach the data store (which answers 03, as the protocol says)
  instead of pymodbus's decoder answering 01;
- ``Answer`` stands in for a request that gets a fixed exception (another unit id over TCP).
"""

from __future__ import annotations

import contextlib
import struct
from typing import Any

from pymodbus.constants import ExcCodes
from pymodbus.pdu import DecodePDU, ExceptionResponse, ModbusPDU
from pymodbus.pdu.register_message import (
    ReadHoldingRegistersRequest,
    ReadInputRegistersRequest,
)

from daemon import registers as rm


async def _refuse(self: ModbusPDU, _context: Any, _device_id: int) -> ModbusPDU:
    return ExceptionResponse(self.function_code, ExcCodes.ILLEGAL_FUNCTION)


def _refusing_decode(self: ModbusPDU, data: bytes) -> None:
    # a malformed body of a refused function: refuse anyway
    with contextlib.suppress(Exception):
        type(self).__mro__[1].decode(self, data)
    self.sub_function_code = -1  # keep the decoder from swapping in the real sub-function


def _lenient_read_decode(self: ModbusPDU, data: bytes) -> None:
    # pymodbus rejects a bad count while decoding, which answers "0x80 01"; let the request
    # through so the data store answers 03 (illegal data value) as the protocol says
    self.address, self.count = struct.unpack(">HH", data[:4])


_READS: list[type[ModbusPDU]] = [
    type(f"Lenient{base.__name__}", (base,), {"decode": _lenient_read_decode})
    for base in (ReadHoldingRegistersRequest, ReadInputRegistersRequest)
]


def refusal_pdus(known_only: bool) -> list[type[ModbusPDU]]:
    """PDU classes answering exception 01 for every function code we do not serve.

    Known function codes keep pymodbus's own frame-size rules (RTU needs them to find frame
    ends); with ``known_only`` False (TCP, where the MBAP header gives the length) every other
    code 1..127 is answered too instead of being dropped.
    """
    out: list[type[ModbusPDU]] = []
    table = DecodePDU(True).pdu_table
    for fc in range(1, 0x80):
        if fc in rm.SUPPORTED_FUNCTION_CODES:
            continue
        known = table.get(fc, (None, None))[0]
        if known is not None:
            base: type[ModbusPDU] = known
        elif known_only:
            continue
        else:
            base = ModbusPDU
        ns = {
            "function_code": fc,
            "datastore_update": _refuse,
            "decode": _refusing_decode,
            "decode_sub_function_code": classmethod(lambda cls, data: -1),
        }
        out.append(type(f"Refused{fc}", (base,), ns))
    return out + _READS


class Answer(ModbusPDU):
    """Stands in for a request that gets a fixed exception without touching the data store."""

    def __init__(self, request: ModbusPDU, code: ExcCodes) -> None:
        super().__init__(dev_id=request.dev_id, transaction_id=request.transaction_id)
        self.function_code = request.function_code & 0x7F
        self.code = code

    async def datastore_update(self, _context: Any, _device_id: int) -> ModbusPDU:
        return ExceptionResponse(self.function_code, self.code)
