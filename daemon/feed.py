"""The frame feed of the daemon: a source, its capture thread and the latest-frame slot.

One object the loop reads from (``take``, ``state``) and the lifecycle replaces the source of
(``replace`` on a reload), so frame drops are counted over every source the daemon had.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from daemon.capture import CaptureThread, LatestFrameSlot, SourceState
from daemon.frames import Frame, FrameSource

log = logging.getLogger("sonotrack.service")


class Feed:
    """``source`` -> capture thread -> ``slot``; ``take`` gives the newest frame."""

    def __init__(self, source: FrameSource, options: dict[str, Any]) -> None:
        self.source = source
        self.options = dict(options)
        self.slot = LatestFrameSlot()
        self.capture = CaptureThread(source, self.slot, **self.options)
        self._dropped_before = 0  # drops of sources replaced by a reload
        self._handover: threading.Thread | None = None  # old capture stopping, new starting
        self._stopped = False

    @property
    def dropped_frames(self) -> int:
        """Frames lost between source and loop: replaced in the slot, plus those the source
        skipped itself (gaps in ``seq`` seen by the capture thread), over every source so far."""
        return self._dropped_before + self.slot.dropped + self.capture.source_gaps

    @property
    def state(self) -> SourceState:
        return self.capture.state

    @property
    def error(self) -> str:
        return self.capture.error

    @property
    def lossless(self) -> bool:
        return bool(self.capture.lossless)

    def take(self, timeout_s: float) -> Frame | None:
        return self.slot.take(timeout_s)

    def wake(self) -> None:
        self.slot.wake()

    def start(self) -> None:
        self.capture.start()

    def stop(self, timeout_s: float = 1.0) -> bool:
        self._stopped = True
        if self._handover is not None:
            self._handover.join(timeout_s + 1.0)
        return self.capture.stop(timeout_s)

    def replace(self, source: FrameSource, options: dict[str, Any]) -> None:
        """Take frames from ``source`` from now on (a reload changed it). Returns at once: the
        old capture is stopped and then the new one started in a thread of their own (the
        old may hold the device the new opens; its read may take a while to end), so the loop
        only sees no frames meanwhile (and goes stale if that lasts)."""
        old, old_slot = self.capture, self.slot
        self._dropped_before = self.dropped_frames
        counted = old_slot.dropped + old.source_gaps
        self.source = source
        self.options = dict(options)
        self.slot = LatestFrameSlot()
        self.capture = CaptureThread(source, self.slot, **self.options)
        new, before = self.capture, self._handover

        def hand_over() -> None:
            if before is not None:
                before.join()
            if not old.stop(1.0):
                log.warning("old source's capture thread did not stop within 1 s")
            self._dropped_before += old_slot.dropped + old.source_gaps - counted
            if not self._stopped:
                new.start()
                log.info("source changed to %s", getattr(source, "name", "?"))

        self._handover = threading.Thread(target=hand_over, name="source-handover",
                                          daemon=True)
        self._handover.start()
