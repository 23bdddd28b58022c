"""The serial stream, daemon side: a bounded queue in front of the writer's child process.

The writer (``writer.py``) runs in a child process of its own (``daemon.childproc``), so the
stream enforces the expiry of what it sent on its own clock even while the daemon's main
process is frozen or starved. ``publish`` never blocks: it appends to a queue of
``serial.queue_size`` (full: the oldest is dropped and counted) that a feeder thread empties
into the pipe, so a writer that does not read (stopped, starved) costs the queue, not the loop.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections import deque
from collections.abc import Callable
from typing import Any

from daemon.childproc import ChildProcess, Message
from daemon.commands import CommandQueue
from daemon.drivers.serial.config import SerialStreamConfig
from daemon.drivers.serial.writer import stream
from daemon.errors import OutputError
from daemon.features import FeatureVector
from daemon.outputs import OutputBase

log = logging.getLogger("sonotrack.serial")

#: the writer keeps time for the expiry telegram: it runs at the daemon's own priority
WRITER_NICE = 0
_START_TIMEOUT_S = 20.0
_SUMMED = ("sent", "dropped", "expired", "opens")


def _slim(fv: FeatureVector) -> FeatureVector:
    """The vector without contours (telegrams do not carry them; less to pickle)."""
    if not any(t.contour_px is not None for t in fv.targets):
        return fv
    return dataclasses.replace(
        fv, targets=tuple(dataclasses.replace(t, contour_px=None) for t in fv.targets)
    )


class SerialOutput(OutputBase):
    """Output driver: ``start(commands)``, ``publish(fv)`` (never blocks), ``stop()``.

    A writer process that dies is started again (backing off up to 10 s); meanwhile
    ``publish`` raises OutputError so the loop reports OUTPUT_FAILED. ``stats()`` sums the
    counters of every writer process this output had.
    """

    name = "serial"

    def __init__(self, cfg: SerialStreamConfig) -> None:
        self.cfg = cfg
        self._queue: deque[FeatureVector] = deque()
        self._cond = threading.Condition()
        self._closing = False
        self._proc: ChildProcess | None = None
        self._feeder: threading.Thread | None = None
        self._dropped_here = 0  # dropped in the daemon's queue (the writer not reading)
        self._by_pid: dict[int, dict[str, Any]] = {}  # each writer process's last counters
        self._newest_pid: int | None = None

    # ------------------------------------------------------------------ Output interface
    def start(self, commands: CommandQueue | None = None) -> None:
        """Start the writer process (the stream takes no commands); OutputError (one line)
        when it cannot start. A missing port is no error: the writer retries it."""
        if self._proc is not None:
            return
        self._closing = False
        proc = ChildProcess(
            "serial", stream, lambda: (self.cfg.model_dump(mode="json"),),
            on_message=self._on_message, on_started=self._on_started, role="writer",
            down_note="the serial stream is not written", logger=log,
            preload=["daemon.drivers.serial"], nice=WRITER_NICE,
            start_timeout_s=_START_TIMEOUT_S,
        )
        proc.start()
        self._proc = proc
        self._feeder = threading.Thread(target=self._feed, name="serial-feed", daemon=True)
        self._feeder.start()

    def publish(self, fv: FeatureVector) -> None:
        """Queue one telegram; drop (and count) the oldest when the writer is behind."""
        with self._cond:
            if len(self._queue) >= self.cfg.queue_size:
                self._queue.popleft()
                self._dropped_here += 1
            self._queue.append(fv)
            self._cond.notify()
        if self._proc is not None and self._proc.down:
            raise OutputError("serial: the writer process is down (restarting)")

    def stop(self) -> None:
        """Stop the writer process and release the port; idempotent."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        if self._feeder is not None and self._feeder is not threading.current_thread():
            self._feeder.join(timeout=2.0)
        self._feeder = None
        proc, self._proc = self._proc, None
        if proc is not None:
            proc.stop()

    def stats(self) -> dict[str, Any]:
        """sent, dropped, expired, opens (over every writer process), connected, queued."""
        with self._cond:
            out: dict[str, Any] = {k: sum(int(s.get(k, 0)) for s in self._by_pid.values())
                                   for k in _SUMMED}
            newest = self._by_pid.get(self._newest_pid, {}) if self._newest_pid else {}
            out["dropped"] += self._dropped_here
            out["connected"] = bool(newest.get("connected", False))
            out["queued"] = len(self._queue) + int(newest.get("queued", 0))
        return out

    @property
    def writer_pid(self) -> int | None:
        proc = self._proc
        return proc.pid if proc is not None else None

    # ------------------------------------------------------------------ daemon-side threads
    def _on_started(self, pid: Any) -> None:
        with self._cond:
            self._newest_pid = int(pid)
            self._by_pid.setdefault(int(pid), {})

    def _on_message(self, msg: Message, reply: Callable[[Message], None]) -> None:
        """(the child's reader thread) The writer's counters."""
        if msg[0] == "stats":
            with self._cond:
                self._by_pid[int(msg[1])] = dict(msg[2])

    def _feed(self) -> None:
        """Empty the queue into the pipe, in order (a full pipe blocks this thread only)."""
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait(0.5)
                if self._closing:
                    return
                fv = self._queue.popleft()
            proc = self._proc
            if proc is not None:
                proc.send(("fv", _slim(fv)))
