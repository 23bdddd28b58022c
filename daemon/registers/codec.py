"""Registers <-> values: the codec of the register map (``table.FIELDS``).

Big-endian bytes in every register; 32-bit values in the configured word order (ABCD, or CDAB
with the words swapped); signed integers in two's complement. ``encode_read_block`` writes one
frame's whole read block at once (floats and the integer block from one ``Context``).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from typing import Any

from daemon.features import finite32
from daemon.registers.table import (
    FIELDS,
    READ_BLOCK_COUNT,
    READ_FIELDS,
    Context,
    Field,
    RegType,
    Table,
)


def _swap_words(b: bytes) -> bytes:
    return b[2:4] + b[0:2]


def encode_value(f: Field, value: Any, word_order: str = "ABCD") -> list[int]:
    """Registers of one field's value (big-endian bytes; 32-bit values in word_order)."""
    if f.type == RegType.STRING:
        raw = str(value).encode("ascii", "replace")[: f.chars].ljust(2 * f.count, b"\0")
    elif f.type == RegType.UINT16:
        raw = struct.pack(">H", int(value) & 0xFFFF)
    elif f.type == RegType.UINT32:
        raw = struct.pack(">I", int(value) & 0xFFFFFFFF)
    elif f.type == RegType.INT16:
        raw = struct.pack(">H", int(value) & 0xFFFF)
    elif f.type == RegType.INT32:
        raw = struct.pack(">I", int(value) & 0xFFFFFFFF)
    else:
        x = float(value)
        raw = struct.pack(">f", x if finite32(x) or math.isnan(x) else math.nan)
    if f.count == 2 and f.type != RegType.STRING and word_order == "CDAB":
        raw = _swap_words(raw)
    return list(struct.unpack(f">{len(raw) // 2}H", raw))


def decode_value(f: Field, regs: Sequence[int], word_order: str = "ABCD") -> Any:
    """The value of one field from its registers (the inverse of ``encode_value``)."""
    raw = struct.pack(f">{f.count}H", *regs[: f.count])
    if f.count == 2 and f.type != RegType.STRING and word_order == "CDAB":
        raw = _swap_words(raw)
    if f.type == RegType.STRING:
        return raw.rstrip(b"\0").decode("ascii", "replace")
    if f.type == RegType.UINT16:
        return struct.unpack(">H", raw)[0]
    if f.type == RegType.UINT32:
        return struct.unpack(">I", raw)[0]
    if f.type == RegType.INT16:
        return struct.unpack(">h", raw)[0]
    if f.type == RegType.INT32:
        return struct.unpack(">i", raw)[0]
    return struct.unpack(">f", raw)[0]


def decode_scaled(f: Field, regs: Sequence[int], word_order: str = "ABCD") -> float:
    """A scaled integer field's value in its unit (register value times ``f.scale``)."""
    if f.scale is None:
        raise ValueError(f"{f.name} is not a scaled integer")
    return decode_value(f, regs, word_order) * f.scale


def decode_field(f: Field, regs: Sequence[int], start: int, word_order: str = "ABCD") -> Any:
    """Decode field ``f`` from registers read starting at address ``start``."""
    off = f.address - start
    if off < 0 or off + f.count > len(regs):
        raise ValueError(f"{f.name} ({f.address}..{f.end - 1}) is outside the registers read")
    return decode_value(f, regs[off : off + f.count], word_order)


def decode_block(
    regs: Sequence[int], start: int, table: Table = Table.INPUT, word_order: str = "ABCD"
) -> dict[str, Any]:
    """Every field of ``table`` lying wholly inside registers read from ``start``."""
    out = {}
    end = start + len(regs)
    for f in FIELDS:
        if f.table == table and f.address >= start and f.end <= end:
            out[f.name] = decode_field(f, regs, start, word_order)
    return out


_U16 = struct.Struct(">H")
_U32 = struct.Struct(">I")
_F32 = struct.Struct(">f")
_BLOCK = struct.Struct(f">{READ_BLOCK_COUNT}H")


def _plan(types: tuple[RegType, ...]) -> list[tuple[int, Any]]:
    return [(2 * f.address, f.get) for f in READ_FIELDS if f.type in types]


# the read block's fields by encoding, laid out once (byte offset, getter)
_P16 = _plan((RegType.UINT16, RegType.INT16))
_P32 = _plan((RegType.UINT32, RegType.INT32))
_PF32 = _plan((RegType.FLOAT32,))
_PSTR = [(2 * f.address, f.get, f.chars) for f in READ_FIELDS if f.type == RegType.STRING]
_WIDE = sorted(off for off, _ in _P32 + _PF32)  # swapped with CDAB


def encode_read_block(ctx: Context) -> list[int]:
    """The whole read-only block (registers 0..READ_BLOCK_COUNT-1) for one frame."""
    buf = bytearray(2 * READ_BLOCK_COUNT)
    for off, get in _P16:
        _U16.pack_into(buf, off, int(get(ctx)) & 0xFFFF)
    for off, get in _P32:
        _U32.pack_into(buf, off, int(get(ctx)) & 0xFFFFFFFF)
    for off, get in _PF32:
        x = float(get(ctx))
        _F32.pack_into(buf, off, x if finite32(x) or math.isnan(x) else math.nan)
    for off, get, chars in _PSTR:
        raw = str(get(ctx)).encode("ascii", "replace")[:chars]
        buf[off : off + len(raw)] = raw
    if ctx.word_order == "CDAB":
        for off in _WIDE:
            buf[off : off + 4] = buf[off + 2 : off + 4] + buf[off : off + 2]
    return list(_BLOCK.unpack(buf))
