"""Frames and the frame-source interface every driver in ``daemon/drivers`` implements."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass(frozen=True, slots=True)
class Frame:
    """One gray frame as delivered by a source.

    ``image`` is uint8, shape (height, width). ``seq`` counts frames delivered by the source
    (gaps mean the source itself dropped some). ``t_capture_s`` is ``time.monotonic()`` when
    the frame was taken from the device or generated. ``truth`` is ground truth where a
    simulator knows it (phantom), else None.
    """

    image: np.ndarray
    seq: int
    t_capture_s: float
    truth: Any = None
    meta: dict[str, Any] = field(default_factory=dict)


class FrameSource(Protocol):
    """A source of gray frames. Drivers own their reconnects and raise ``SourceError``."""

    name: str

    def open(self) -> None:
        """Open the device or file; raise ``SourceError`` with one clear line on failure."""

    def read(self, timeout_s: float) -> Frame | None:
        """The next frame, or None when none came within ``timeout_s`` (never blocks longer).

        Raises ``SourceError`` when the source has failed (unplugged, file unreadable) or
        ``EOFError`` when a finite source has ended.
        """

    def close(self) -> None:
        """Release the device; idempotent."""
