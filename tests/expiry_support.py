"""Helpers for the expiry tests (no tests here): a PLC-like Modbus poller and its record.

``Poller`` reads the status block and target 0 with pymodbus's client every ``period_s``
from a thread of its own, and keeps, for every read, the client's monotonic time when the
request went out and when the answer came back, beside what the registers said. The age of
the data is measured by the client, independently of the server: ``capture_time_ms`` is the
daemon's monotonic clock at capture (in ms, wrapping at 2^32), and the monotonic clock is one
clock for every process of the machine.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from pymodbus.client import ModbusTcpClient

from daemon import registers as rm
from daemon.features import StatusFlags

#: the registers one poll reads: the status block and target 0, one consistent block
POLL_START = rm.STATUS_BASE
POLL_COUNT = rm.TARGET_BASE + rm.TARGET_STRIDE - rm.STATUS_BASE


@dataclass(frozen=True, slots=True)
class Read:
    """One answered poll."""

    t_sent_s: float  # client's time.monotonic() when the request went out
    t_answered_s: float  # ... when the answer was decoded
    flags: int
    t0_flags: int
    t0_cx_px: float
    capture_ms: int  # capture_time_ms as read
    age_reg_ms: int | None  # data_age_ms as read (None when the map has no such register)
    expiry_ms: int | None  # expiry_ms as read (None when the map has no such register)

    @property
    def valid(self) -> bool:
        return bool(self.flags & StatusFlags.FEATURES_VALID) or bool(self.t0_flags & 1)

    def age_at_sent_ms(self) -> float:
        """The data's age when the request went out: a lower bound of its age when served
        (negative for a frame captured after the request went out)."""
        return _ms_since(self.t_sent_s, self.capture_ms)

    def age_at_answer_ms(self) -> float:
        """The data's age when the answer came back: an upper bound of its age when served."""
        return _ms_since(self.t_answered_s, self.capture_ms) + 1.0


def _ms_since(t_s: float, capture_ms: int) -> float:
    """ms from a wrapping uint32 ms time stamp to ``t_s``, signed."""
    return float((int(t_s * 1000.0) - capture_ms + 2**31) % 2**32 - 2**31)


class Poller(threading.Thread):
    """Reads every ``period_s`` until ``stop()``; ``reads`` grows as the answers come."""

    def __init__(self, port: int, period_s: float = 0.005) -> None:
        super().__init__(name="expiry-poller", daemon=True)
        self.client = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
        self.period_s = period_s
        self.reads: list[Read] = []
        self.failures = 0
        self._halt = threading.Event()
        self._new = threading.Condition()

    def run(self) -> None:
        self.client.connect()  # else the first request connects (a starved server is slow)
        next_s = time.monotonic()
        while not self._halt.is_set():
            t_sent = time.monotonic()
            try:
                r = self.client.read_input_registers(POLL_START, count=POLL_COUNT)
            except Exception:  # noqa: BLE001 - a timeout or reset is counted, not fatal
                self.failures += 1
                r = None
            t_answered = time.monotonic()
            if r is not None and not r.isError():
                d = rm.decode_block(r.registers, POLL_START)
                read = Read(t_sent, t_answered, d["status_flags"], d["t0_flags"], d["t0_cx_px"],
                            d["capture_time_ms"], d.get("data_age_ms"), d.get("expiry_ms"))
                with self._new:
                    self.reads.append(read)
                    self._new.notify_all()
            elif r is not None:
                self.failures += 1
            next_s = max(next_s + self.period_s, time.monotonic())
            self._halt.wait(max(next_s - time.monotonic(), 0.0))
        self.client.close()

    def wait_for(self, pred, timeout_s: float, what: str) -> Read:
        """The first read from now on for which ``pred(read)`` holds (AssertionError after
        ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        with self._new:
            seen = len(self.reads)
            while True:
                for read in self.reads[seen:]:
                    if pred(read):
                        return read
                seen = len(self.reads)
                left = deadline - time.monotonic()
                if left <= 0:
                    last = self.reads[-1] if self.reads else None
                    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; "
                                         f"last read {last}")
                self._new.wait(left)

    def stop(self) -> None:
        self._halt.set()
        if self.is_alive():
            self.join(timeout=5.0)


def worst_valid_age_ms(reads: list[Read], t_from_s: float, t_to_s: float) -> tuple[float, float]:
    """Worst (lower bound, upper bound) age of a VALID value read between the two times."""
    lo = hi = 0.0
    for r in reads:
        if t_from_s <= r.t_sent_s <= t_to_s and r.valid:
            lo = max(lo, r.age_at_sent_ms())
            hi = max(hi, r.age_at_answer_ms())
    return lo, hi


def assert_age_register_is_the_age_at_the_read(reads: list[Read]) -> None:
    """``data_age_ms`` lies between the client's own bounds of the age when served (and says
    AGE_SATURATED_MS before any data)."""
    for r in reads:
        if r.age_reg_ms == rm.AGE_SATURATED_MS:  # no data yet
            assert r.capture_ms == 0 and not r.valid, r
            continue
        assert max(r.age_at_sent_ms(), 0) - 1 <= r.age_reg_ms <= r.age_at_answer_ms(), r
