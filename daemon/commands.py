"""Commands into the real-time loop: a thread-safe queue, handled between frames.

Producers (Modbus holding registers, the status page) validate their input, build one of
these commands and ``submit`` it; they never touch the loop's state themselves.
"""

from __future__ import annotations

import queue
from dataclasses import dataclass
from typing import Union


@dataclass(frozen=True, slots=True)
class AcquireSeed:
    x_px: float
    y_px: float
    target_id: int | None = None  # None: the next free slot


@dataclass(frozen=True, slots=True)
class AcquireEllipse:
    cx_px: float
    cy_px: float
    a_px: float
    b_px: float
    theta_deg: float = 0.0
    target_id: int | None = None


@dataclass(frozen=True, slots=True)
class Release:
    target_id: int | None = None  # None: all targets


@dataclass(frozen=True, slots=True)
class SelectProfile:
    name: str


@dataclass(frozen=True, slots=True)
class SetDesired:
    target_id: int
    values: tuple[tuple[str, float], ...]  # (field, s*) pairs from features.SERVO_FIELDS


@dataclass(frozen=True, slots=True)
class Pause:
    pass


@dataclass(frozen=True, slots=True)
class Resume:
    pass


@dataclass(frozen=True, slots=True)
class StartRecording:
    directory: str | None = None


@dataclass(frozen=True, slots=True)
class StopRecording:
    pass


Command = Union[  # noqa: UP007
    AcquireSeed,
    AcquireEllipse,
    Release,
    SelectProfile,
    SetDesired,
    Pause,
    Resume,
    StartRecording,
    StopRecording,
]


class CommandQueue:
    """Bounded, thread-safe; a full queue refuses (returns False) rather than blocking."""

    def __init__(self, maxsize: int = 64) -> None:
        self._q: queue.Queue[Command] = queue.Queue(maxsize=maxsize)

    def submit(self, cmd: Command) -> bool:
        try:
            self._q.put_nowait(cmd)
        except queue.Full:
            return False
        return True

    def drain(self) -> list[Command]:
        """Everything queued now, oldest first (called by the loop between frames)."""
        out: list[Command] = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out
