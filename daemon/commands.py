"""Commands into the real-time loop: a thread-safe queue, handled between frames.

Producers (Modbus holding registers, the status page) validate their input, build one of
these commands and ``submit`` it; they never touch the loop's state themselves. A producer
that wants to know how a command ended (the Modbus command handshake) passes ``on_done``: the
loop calls it once with an ``Outcome`` when the command is carried out or has failed (an
acquisition: when its result is adopted), on the loop's thread, so it must not block.
"""

from __future__ import annotations

import logging
import queue
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Union

log = logging.getLogger("sonotrack.service")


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


@dataclass(frozen=True, slots=True)
class SetServo:
    """Enable or disable the servo law (``daemon.servo``; the SERVO_ACTIVE bit)."""

    enabled: bool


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
    SetServo,
]


class Failure(IntEnum):
    """Why a command failed (the Modbus handshake's ``cmd_reason``; numbers are part of the
    register-map contract)."""

    NONE = 0
    NO_FRAME = 1  #: no frame yet to acquire on
    NOT_FOUND = 2  #: the acquisition found no target there (or it was refused on adoption)
    BUSY = 3  #: too many acquisitions under way
    NO_SUCH_PROFILE = 4  #: the calibration profile does not exist (any more)
    WRONG_STATE = 5  #: not possible now (already recording, not recording)
    UNAVAILABLE = 6  #: the function is not available (no recording output)
    TIMEOUT = 7  #: not done within its time
    ERROR = 8  #: any other failure (the daemon's log says which)


FAILURE_HELP: dict[Failure, str] = {
    Failure.NONE: "no failure",
    Failure.NO_FRAME: "no frame yet to acquire on",
    Failure.NOT_FOUND: "the acquisition found no target there, or the region was taken "
    "meanwhile",
    Failure.BUSY: "too many acquisitions under way (retry)",
    Failure.NO_SUCH_PROFILE: "no calibration profile with that number (any more)",
    Failure.WRONG_STATE: "not possible in this state (already recording, not recording)",
    Failure.UNAVAILABLE: "not available in this daemon (no recording output)",
    Failure.TIMEOUT: "not done in time",
    Failure.ERROR: "another failure (see the daemon's log)",
}


@dataclass(frozen=True, slots=True)
class Outcome:
    """How a command ended: done (``ok``), or failed with ``reason`` (``detail``: one line)."""

    ok: bool
    reason: Failure = Failure.NONE
    detail: str = ""


DONE = Outcome(True)

#: called once with the command's outcome, on the loop's thread (must not block)
OnDone = Callable[[Outcome], None]


@dataclass(frozen=True, slots=True)
class Submitted:
    """A queued command and whom to tell how it ended."""

    command: Command
    on_done: OnDone | None = None

    def report(self, outcome: Outcome) -> None:
        """Tell the producer (once); a failing callback is logged, never raised."""
        if self.on_done is None:
            return
        try:
            self.on_done(outcome)
        except Exception:  # noqa: BLE001 - a producer's bug must not stop the loop
            log.exception("command %s: reporting its outcome failed", type(self.command).__name__)


class CommandQueue:
    """Bounded, thread-safe; a full queue refuses (returns False) rather than blocking."""

    def __init__(self, maxsize: int = 64) -> None:
        self._q: queue.Queue[Submitted] = queue.Queue(maxsize=maxsize)

    def submit(self, cmd: Command, on_done: OnDone | None = None) -> bool:
        """Queue ``cmd``; ``on_done`` gets its Outcome once it is carried out or failed."""
        try:
            self._q.put_nowait(Submitted(cmd, on_done))
        except queue.Full:
            return False
        return True

    def take(self) -> list[Submitted]:
        """Everything queued now with its callback, oldest first (the loop, between frames)."""
        out: list[Submitted] = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out

    def drain(self) -> list[Command]:
        """Everything queued now, oldest first, without the callbacks (they are never called:
        for tests and tools that only look at what was queued)."""
        return [s.command for s in self.take()]
