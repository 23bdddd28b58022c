"""The Modbus output, daemon side: a latest-wins slot in front of the server's child process.

The server (``server.py``) runs in a child process of its own (``daemon.childproc``), so
serving many clients never competes with the real-time loop for the interpreter lock; the loop
only puts the newest FeatureVector in a slot (``publish`` never blocks) and a feeder thread
sends it over the pipe. The commands the server submits carry a callback: when the loop has
carried one out (or it failed), the feeder sends its ``Outcome`` back to the server that asked
(``("done", request, outcome)``), which shows it in the command handshake.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections.abc import Callable
from typing import Any

from daemon import commands as cmds
from daemon import registers as rm
from daemon.childproc import ChildProcess, Message
from daemon.drivers.modbus.access import parse_allow
from daemon.drivers.modbus.config import ModbusConfig
from daemon.drivers.modbus.server import serve
from daemon.errors import OutputError
from daemon.features import FeatureVector
from daemon.outputs import OutputBase

log = logging.getLogger("sonotrack.modbus")

_START_TIMEOUT_S = 20.0
#: the server process's nice value. Low enough that it yields the CPU to the loop, not so low
#: that it starves: at 19, a server preempted between a read's expiry check and its send waited
#: up to 333 ms on a busy core (4 of 205 405 VALID answers of a 30-minute soak reached the
#: client past their expiry; the scheduler makes a nice-19 task wait about 70 times its slice).
#: bench/modbus_load.py, 8 clients x 100 Hz, the loop's p99 processing change: nice 19 -5 %,
#: 5 -10 %, 0 +18 % (one run each, load average 2-4); soak 60 s, the server's worst delay from
#: its read to the client's socket: 9, 5 and 2 ms.
SERVER_NICE = 5


def _slim(fv: FeatureVector) -> FeatureVector:
    """The vector without contours (the registers do not carry them; less to pickle)."""
    if not any(t.contour_px is not None for t in fv.targets):
        return fv
    return dataclasses.replace(
        fv, targets=tuple(dataclasses.replace(t, contour_px=None) for t in fv.targets)
    )


def _with_map(identity: dict[str, Any]) -> dict[str, Any]:
    out = dict(identity)
    out.setdefault("product", rm.PRODUCT)
    out.setdefault("map_version", rm.MAP_VERSION)
    return out


class ModbusOutput(OutputBase):
    """Output driver: ``start(commands)``, ``publish(fv)`` (never blocks), ``stop()``.

    The server runs in a child process (pymodbus's request handling would otherwise compete
    with the real-time loop for the interpreter lock). ``publish`` puts the vector in a
    latest-wins slot; a feeder thread sends it to the server; the child's reader thread submits
    the server's commands to the CommandQueue and answers whether the queue took them. A server
    process that dies is started again (backing off up to 10 s); meanwhile ``publish`` raises
    OutputError so the loop reports OUTPUT_FAILED.
    """

    name = "modbus"

    def __init__(self, cfg: ModbusConfig, identity: dict[str, Any]) -> None:
        self.cfg = cfg
        self.identity = _with_map(identity)
        if int(self.identity["map_version"]) != rm.MAP_VERSION:
            raise OutputError(
                f"modbus: identity map_version {self.identity['map_version']} does not match "
                f"the register map served ({rm.MAP_VERSION})"
            )
        try:
            parse_allow(cfg.allow)
        except ValueError as err:
            raise OutputError(f"modbus.allow: {err}") from None
        self.tcp_address: tuple[str, int] | None = None
        self._commands: cmds.CommandQueue | None = None
        self._proc: ChildProcess | None = None
        self._cond = threading.Condition()
        self._latest: FeatureVector | None = None
        #: command outcomes for the server, sent by the feeder (the loop must not block)
        self._reports: list[tuple[Callable[[Message], None], Message]] = []
        self._closing = False
        self._feeder: threading.Thread | None = None
        self._stats: dict[str, Any] = {}
        self._restarts_done = 0

    # ------------------------------------------------------------------ Output interface
    def start(self, commands: cmds.CommandQueue) -> None:
        """Start the server process; raises OutputError (one line) when it cannot serve."""
        if self._proc is not None:
            raise OutputError("modbus: already started")
        if not (self.cfg.tcp.enabled or self.cfg.rtu.enabled):
            log.info("modbus: neither tcp nor rtu enabled; not serving")
            return
        self._commands = commands
        self._closing = False
        proc = ChildProcess(
            "modbus", serve, lambda: (self.cfg.model_dump(mode="json"), self.identity),
            on_message=self._on_message, on_started=self._on_started, role="server",
            down_note="Modbus is not served", logger=log, preload=["daemon.drivers.modbus"],
            nice=SERVER_NICE, start_timeout_s=_START_TIMEOUT_S,
        )
        proc.start()
        self._proc = proc
        self._feeder = threading.Thread(target=self._feed, name="modbus-feed", daemon=True)
        self._feeder.start()

    def set_identity(self, identity: dict[str, Any]) -> None:
        """After a reload that kept this output: publish the new checksum and profiles."""
        self.identity = _with_map(identity)
        if self._proc is not None:
            self._proc.send(("identity", self.identity))

    def publish(self, fv: FeatureVector) -> None:
        """Put the newest FeatureVector in the slot (latest wins; never blocks)."""
        with self._cond:
            self._latest = fv
            self._cond.notify()
        if self._proc is not None and self._proc.down:
            raise OutputError("modbus: the server process is down (restarting)")

    def stop(self) -> None:
        """Stop the server process and release the port; idempotent."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        proc, self._proc = self._proc, None
        if proc is not None:
            proc.stop()
            self._restarts_done += proc.restarts
        if self._feeder is not None and self._feeder is not threading.current_thread():
            self._feeder.join(timeout=2.0)
        self._feeder = None

    def stats(self) -> dict[str, Any]:
        """The server's counters (requests, frames_written, commands_accepted, ...)."""
        return dict(self._stats)

    @property
    def frames_written(self) -> int:
        return int(self._stats.get("frames_written", 0))

    @property
    def restarts(self) -> int:
        """Server processes started again after one died."""
        proc = self._proc
        return self._restarts_done + (proc.restarts if proc is not None else 0)

    @property
    def server_pid(self) -> int | None:
        proc = self._proc
        return proc.pid if proc is not None else None

    # ------------------------------------------------------------------ daemon-side threads
    def _on_started(self, address: Any) -> None:
        self.tcp_address = tuple(address) if address else None  # type: ignore[assignment]

    def _on_message(self, msg: Message, reply: Callable[[Message], None]) -> None:
        """(the child's reader thread) The server's counters, or a command to submit."""
        kind = msg[0]
        if kind == "stats":
            self._stats = msg[1]
        elif kind == "cmd":
            request = msg[1]

            def on_done(outcome: cmds.Outcome) -> None:  # on the loop's thread: queue it
                with self._cond:
                    self._reports.append((reply, ("done", request, outcome)))
                    self._cond.notify()

            ok = self._commands is not None and self._commands.submit(msg[2], on_done)
            reply(("reply", request, ok))

    def _feed(self) -> None:
        while True:
            with self._cond:
                while self._latest is None and not self._reports and not self._closing:
                    self._cond.wait(0.5)
                if self._closing:
                    return
                fv, self._latest = self._latest, None
                reports, self._reports = self._reports, []
            for send, msg in reports:  # to the server process that submitted the command
                send(msg)
            proc = self._proc
            if proc is not None and fv is not None:
                proc.send(("fv", _slim(fv)))
