"""In the server process: log lines that a client can cause, rate-limited.

Anything a peer does (connect from outside the allow-list, lie in a header, exceed the
connection cap, sit idle, make accept fail) could otherwise flood the journal and, through the
child's log forwarding, cost the daemon's process time. ``RateLimit`` lets ``burst`` lines of
one kind out per ``window_s`` and reports the rest in one line when the window ends (at the
next line of that kind, or at ``flush``). ``OneLineAsyncio`` does the same for asyncio's own
records (a bug would show there), one line each without the traceback.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

log = logging.getLogger("sonotrack.modbus")


@dataclass(slots=True)
class _Window:
    end_s: float = 0.0
    sent: int = 0
    suppressed: int = 0


class RateLimit:
    """Per-kind limit on log lines: ``limit.warning("kind", fmt, *args)``."""

    def __init__(self, burst: int = 3, window_s: float = 10.0,
                 logger: logging.Logger = log) -> None:
        self.burst = burst
        self.window_s = window_s
        self.logger = logger
        self._kinds: dict[str, _Window] = {}
        self.suppressed_total = 0

    def warning(self, kind: str, msg: str, *args: object) -> None:
        self.log(logging.WARNING, kind, msg, *args)

    def info(self, kind: str, msg: str, *args: object) -> None:
        self.log(logging.INFO, kind, msg, *args)

    def log(self, level: int, kind: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        w = self._kinds.setdefault(kind, _Window())
        if now >= w.end_s:
            self._report(kind, w)
            w.end_s, w.sent = now + self.window_s, 0
        if w.sent < self.burst:
            w.sent += 1
            self.logger.log(level, msg, *args)
        else:
            w.suppressed += 1
            self.suppressed_total += 1

    def flush(self) -> None:
        """Report what the ended windows suppressed (called now and then by the server)."""
        now = time.monotonic()
        for kind, w in self._kinds.items():
            if now >= w.end_s:
                self._report(kind, w)

    def _report(self, kind: str, w: _Window) -> None:
        if w.suppressed:
            self.logger.warning("modbus: %d more '%s' lines suppressed in %.0f s", w.suppressed,
                                kind, self.window_s)
            w.suppressed = 0


class OneLineAsyncio(logging.Filter):
    """On the child's log handler: asyncio's records without their traceback, at most
    ``burst`` per ``window_s`` (the rest counted in the next line that goes out)."""

    def __init__(self, burst: int = 3, window_s: float = 10.0) -> None:
        super().__init__()
        self.burst, self.window_s = burst, window_s
        self._w = _Window()

    def filter(self, record: logging.LogRecord) -> bool:
        if not record.name.startswith("asyncio"):
            return True
        now = time.monotonic()
        if now >= self._w.end_s:
            if self._w.suppressed:
                record.msg = f"{record.getMessage()} ({self._w.suppressed} more suppressed)"
                record.args = None
            self._w = _Window(end_s=now + self.window_s)
        self._w.sent += 1
        if self._w.sent > self.burst:
            self._w.suppressed += 1
            return False
        if record.exc_info:
            err = record.exc_info[1]
            record.msg = f"{record.getMessage()}: {type(err).__name__}: {err}"
            record.args = None
            record.exc_info = record.exc_text = None
        return True
