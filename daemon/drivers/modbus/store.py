"""The server's data store: the read block of the frame shown, and the writable holding registers.

One Python list holds the read block (input registers 0..READ_BLOCK_COUNT-1, mirrored as
holding registers at the same addresses); a frame replaces it whole (``set_block``), so a read,
which copies a slice without yielding to the event loop, sees one frame and never half of two.
The writable holding registers (``registers.holding_ranges``) keep what clients wrote, from
their initial values. Addresses outside both are not served (02).
"""

from __future__ import annotations

from daemon import registers as rm


class Store:
    def __init__(self, word_order: str) -> None:
        self.block: list[int] = [0] * rm.READ_BLOCK_COUNT
        self.holding: dict[int, int] = {}
        self.runs = rm.holding_ranges()
        for f in rm.WRITE_FIELDS:
            for i, reg in enumerate(rm.encode_value(f, f.initial, word_order)):
                self.holding[f.address + i] = reg

    def set_block(self, regs: list[int]) -> None:
        """One frame's whole block at once."""
        assert len(regs) == rm.READ_BLOCK_COUNT
        self.block = regs

    def patch(self, address: int, regs: list[int]) -> None:
        """A few registers of the block (command acknowledgement), in place, at once."""
        self.block[address : address + len(regs)] = regs

    def read_input(self, address: int, count: int) -> list[int] | None:
        """Input registers, or None when the range is not served."""
        end = address + count
        return self.block[address:end] if end <= len(self.block) else None

    def read_holding(self, address: int, count: int) -> list[int] | None:
        """Holding registers (the mirror, or one writable run), or None when not served."""
        end = address + count
        if end <= len(self.block):
            return self.block[address:end]
        if self.writable(address, count):
            return [self.holding[a] for a in range(address, end)]
        return None

    def writable(self, address: int, count: int) -> bool:
        end = address + count
        return any(lo <= address and end <= hi for lo, hi in self.runs)

    def write_holding(self, address: int, values: list[int] | tuple[int, ...]) -> None:
        for i, v in enumerate(values):
            self.holding[address + i] = v
