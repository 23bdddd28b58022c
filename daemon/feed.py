"""The frame feed of the daemon: a source, its capture thread and the latest-frame slot.

One object the loop reads from (``take``, ``state``) and the lifecycle replaces the source of
(``replace`` on a reload), so frame drops are counted over every source the daemon had.
"""

from __future__ import annotations

import logging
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
        return self.capture.stop(timeout_s)

    def replace(self, source: FrameSource, options: dict[str, Any]) -> None:
        """Stop the running source and start ``source`` (a reload changed it)."""
        self.capture.stop(1.0)
        self._dropped_before = self.dropped_frames
        self.source = source
        self.options = dict(options)
        self.slot = LatestFrameSlot()
        self.capture = CaptureThread(source, self.slot, **self.options)
        self.capture.start()
        log.info("source changed to %s", getattr(source, "name", "?"))
