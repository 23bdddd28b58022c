"""In the server process: what of pymodbus's logging reaches the daemon's journal.

Two filters on the child's log handler (``childproc.ChildSide.log_handler``):

- ``StartFailure``: pymodbus says why a server could not start only in a log line ("Failed to
  start server [Errno 98] ..."), then raises a bare RuntimeError: the line is kept for our own
  message (one line with the reason) instead of being logged, as is its "Repeating....";
- ``BurstLimit``: pymodbus logs one line per malformed request, so a client sending garbage
  could flood the journal: its records are limited to ``burst`` per ``window_s``, the rest
  counted and reported in one line.
"""

from __future__ import annotations

import logging
import time

log = logging.getLogger("sonotrack.modbus")


class StartFailure(logging.Filter):
    PREFIX = "Failed to start server "

    def __init__(self) -> None:
        super().__init__()
        self._text = ""

    def filter(self, record: logging.LogRecord) -> bool:
        if not record.name.startswith("pymodbus"):
            return True
        text = record.getMessage()
        if text.startswith(self.PREFIX):
            self._text = text.removeprefix(self.PREFIX)
            return False
        return text != "Repeating...."

    def take(self) -> str:
        """The reason of the last failure to start (once)."""
        text, self._text = self._text, ""
        return text


class BurstLimit(logging.Filter):
    def __init__(self, burst: int = 5, window_s: float = 10.0) -> None:
        super().__init__()
        self.burst = burst
        self.window_s = window_s
        self._window_end_s = 0.0
        self._in_window = 0
        self._suppressed = 0

    def filter(self, record: logging.LogRecord) -> bool:
        if not record.name.startswith("pymodbus"):
            return True
        now = time.monotonic()
        if now >= self._window_end_s:
            if self._suppressed:
                log.warning("modbus: %d more pymodbus messages suppressed in %.0f s",
                            self._suppressed, self.window_s)
            self._window_end_s = now + self.window_s
            self._in_window = self._suppressed = 0
        self._in_window += 1
        if self._in_window > self.burst:
            self._suppressed += 1
            return False
        return True


#: one per server process (the server asks it why it could not start)
start_failure = StartFailure()
