"""The capture thread and the newest-frame slot between it and the real-time loop.

Latest frame wins: the capture thread overwrites a frame the loop has not taken yet and counts
it as dropped, so a slow tracker never builds a queue and latency cannot grow. A source that
has no clock of its own (a file read as fast as possible) is read *lossless* instead: the
thread waits until the loop took the previous frame.

The thread owns the source's life: it opens it, reads with a bounded wait, and when the source
fails (SourceError: unplugged, unreadable) it reports "source lost", closes it and reopens with
exponential back-off. One ERROR line per outage says what failed (the read that failed, or the
first open); a reopen that then fails for another reason (an unplugged grabber: the read said
"device error", the reopen says "gone") is an INFO line, the same reason again DEBUG only, so
a missing grabber does not flood the journal.
"""

from __future__ import annotations

import logging
import threading
import time
from enum import StrEnum

from daemon.errors import SourceError
from daemon.frames import Frame, FrameSource

log = logging.getLogger(__name__)


class SourceState(StrEnum):
    STARTING = "starting"
    OK = "ok"
    LOST = "source lost"
    ENDED = "source ended"


class LatestFrameSlot:
    """A one-frame mailbox: ``put`` replaces, ``take`` empties; replaced frames are counted."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._woken = False
        self.dropped = 0
        self.delivered = 0

    def put(self, frame: Frame) -> bool:
        """Store ``frame`` as the newest; True if it replaced one nobody took (a drop)."""
        with self._cond:
            dropped = self._frame is not None
            if dropped:
                self.dropped += 1
            self._frame = frame
            self._cond.notify_all()
            return dropped

    def take(self, timeout_s: float) -> Frame | None:
        """The newest frame, waiting at most ``timeout_s``; None on timeout or ``wake``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._frame is None and not self._woken:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            self._woken = False
            frame, self._frame = self._frame, None
            if frame is not None:
                self.delivered += 1
                self._cond.notify_all()
            return frame

    def wait_empty(self, timeout_s: float) -> bool:
        """Wait until the stored frame was taken (for lossless sources); False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._frame is not None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def wake(self) -> None:
        """Make a waiting ``take`` return now (shutdown, reload)."""
        with self._cond:
            self._woken = True
            self._cond.notify_all()


class CaptureThread:
    """Reads ``source`` in its own thread into ``slot``; reopens it with back-off on failure."""

    def __init__(
        self,
        source: FrameSource,
        slot: LatestFrameSlot,
        *,
        read_timeout_s: float = 0.1,
        backoff_min_s: float = 0.5,
        backoff_max_s: float = 8.0,
        lossless: bool = False,
    ) -> None:
        self.source = source
        self.slot = slot
        self.read_timeout_s = read_timeout_s
        self.backoff_min_s = backoff_min_s
        self.backoff_max_s = max(backoff_max_s, backoff_min_s)
        self.lossless = lossless
        self.state = SourceState.STARTING
        self.error = ""
        self.open_failures = 0  # consecutive failed opens
        self.reopens = 0  # successful opens after the first
        self.frames = 0
        self.source_gaps = 0  # frames the source itself skipped (gaps in Frame.seq)
        self._last_seq: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"capture-{getattr(source, 'name', 'source')}", daemon=True
        )

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 1.0) -> bool:
        """Ask the thread to end and wait for it; True if it ended in time."""
        self._stop.set()
        self.slot.wake()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        return not self._thread.is_alive()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # ------------------------------------------------------------------ thread body
    def _run(self) -> None:
        opened = False
        backoff_s = self.backoff_min_s
        try:
            while not self._stop.is_set():
                if not opened:
                    opened = self._try_open()
                    if not opened:
                        if self._stop.wait(backoff_s):
                            break
                        backoff_s = min(backoff_s * 2.0, self.backoff_max_s)
                        continue
                    backoff_s = self.backoff_min_s
                try:
                    frame = self.source.read(self.read_timeout_s)
                except EOFError:
                    self.state = SourceState.ENDED
                    log.info("%s: end of source after %d frames", self._name, self.frames)
                    return
                except SourceError as err:
                    self._lost(str(err))
                    opened = False
                    self._close()
                    continue
                except Exception as err:  # a driver bug must not end capture silently
                    log.debug("%s: unexpected error while reading", self._name, exc_info=True)
                    self._lost(f"{type(err).__name__}: {err}")
                    opened = False
                    self._close()
                    continue
                if frame is None:
                    continue
                if self._last_seq is not None and frame.seq > self._last_seq + 1:
                    self.source_gaps += frame.seq - self._last_seq - 1
                self._last_seq = frame.seq
                self.frames += 1
                self.slot.put(frame)
                if self.lossless:
                    while not self._stop.is_set() and not self.slot.wait_empty(0.1):
                        pass
        finally:
            self._close()

    @property
    def _name(self) -> str:
        return getattr(self.source, "name", "source")

    def _try_open(self) -> bool:
        try:
            self.source.open()
        except Exception as err:  # SourceError, or a driver bug: both mean "not open"
            msg = str(err) if isinstance(err, SourceError) else f"{type(err).__name__}: {err}"
            first = self.open_failures == 0 and self.state != SourceState.LOST
            changed = msg != self.error
            self.open_failures += 1
            if first:
                log.error("source lost: %s; retrying with back-off", msg)
            elif changed:
                log.info("still lost: %s; retrying with back-off", msg)
            else:
                log.debug("reopen %d failed: %s", self.open_failures, msg)
            self.error = msg
            self.state = SourceState.LOST
            return False
        self._last_seq = None  # a reopened source counts afresh
        if self.state == SourceState.LOST:
            self.reopens += 1
            log.info("%s: source back after %d failed attempt(s)", self._name, self.open_failures)
        self.open_failures = 0
        self.error = ""
        self.state = SourceState.OK
        return True

    def _lost(self, msg: str) -> None:
        if self.state != SourceState.LOST:
            log.error("source lost: %s; reopening with back-off", msg)
        self.error = msg
        self.state = SourceState.LOST

    def _close(self) -> None:
        try:
            self.source.close()
        except Exception:  # closing a broken device must not mask the real failure
            log.debug("%s: close failed", self._name, exc_info=True)
