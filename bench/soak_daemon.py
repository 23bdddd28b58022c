"""``python -m bench.soak_daemon run --config CFG``: ``sonotrackd run`` with a stall hook on the
phantom's reads, for the fault-injected soak (``bench.soak``).

The daemon is the real one (``daemon.cli.main``, the code path of ``sonotrackd run``); the only
addition is a gate in front of ``PhantomSource.read``, driven over a UNIX datagram socket at
``$SONOTRACK_SOAK_GATE`` (the soak sends ``b"stall 1.25"`` or ``b"hang 0.4"``):

- ``stall D``: for D seconds every read waits its own timeout and returns no frame, as a
  grabber with no signal does (the capture thread keeps looping; the phantom's clock runs on,
  so the frames of the gap are skipped and counted as dropped);
- ``hang D``: the next read blocks D seconds whatever its timeout, as a hung driver call does
  (the capture thread is stuck inside ``read``), then delivers a fresh frame.

With ``$SONOTRACK_TICK_TRACE`` set, ``bench.tick_trace`` notes where each slow tick's time
went; ``$SONOTRACK_SOAK_VARIANT=before`` runs the loop without the stall fixes (to compare).

The capture thread is the only one that waits; the loop, the outputs and the Modbus child run
on. The phantom cannot stall on its own (it renders on demand), hence the hook.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
import threading
import time
from typing import Any

GATE_ENV = "SONOTRACK_SOAK_GATE"
TRACE_ENV = "SONOTRACK_TICK_TRACE"
#: "before": the loop as it was before the stall fixes (acquisition jobs handed to the worker
#: inside the tick, the heap not frozen), for a side-by-side measurement
VARIANT_ENV = "SONOTRACK_SOAK_VARIANT"


class Gate:
    """The stall and hang deadlines, set by datagrams on a UNIX socket (read without waiting)."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.stall_until_s = 0.0
        self.hang_until_s = 0.0
        self._lock = threading.Lock()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(path)
        self._sock.setblocking(False)

    def poll(self) -> None:
        """Take every command waiting on the socket."""
        while True:
            try:
                msg = self._sock.recv(256).decode(errors="replace").split()
            except (BlockingIOError, OSError):
                return
            if len(msg) != 2:
                continue
            try:
                duration_s = float(msg[1])
            except ValueError:
                continue
            now = time.monotonic()
            with self._lock:
                if msg[0] == "stall":
                    self.stall_until_s = now + duration_s
                elif msg[0] == "hang":
                    self.hang_until_s = now + duration_s

    def before_read(self, timeout_s: float) -> bool:
        """Wait as the fault says; False when the read must return no frame (a stall)."""
        self.poll()
        now = time.monotonic()
        if now < self.hang_until_s:
            time.sleep(self.hang_until_s - now)  # ignores the timeout: a hung read
            return True
        if now < self.stall_until_s:
            time.sleep(max(min(timeout_s, self.stall_until_s - now), 0.0))
            return False
        return True


def install(path: str) -> Gate:
    """Put the gate in front of ``PhantomSource.read`` (every phantom the daemon opens)."""
    from daemon.drivers.phantom.sequences import PhantomSource

    gate = Gate(path)
    original = PhantomSource.read

    def read(self: Any, timeout_s: float) -> Any:
        if not gate.before_read(timeout_s):
            return None
        return original(self, timeout_s)

    PhantomSource.read = read  # type: ignore[method-assign]
    return gate


def main(argv: list[str]) -> int:
    from daemon.cli import main as cli_main

    path = os.environ.get(GATE_ENV)
    if path:
        install(path)
    trace = os.environ.get(TRACE_ENV)
    if trace:  # where a slow tick's time goes (bench.tick_trace)
        from bench.tick_trace import install as install_trace

        install_trace(trace)
    if os.environ.get(VARIANT_ENV) == "before":
        _as_before()
    return cli_main(argv)


def _as_before() -> None:
    """The loop without the stall fixes: jobs sent inside the tick, no ``gc.freeze``."""
    from daemon import loop, service

    init = loop.RealTimeLoop.__init__

    def as_before(self: Any, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        self.hold_jobs = False

    loop.RealTimeLoop.__init__ = as_before  # type: ignore[method-assign]
    service.settle_heap = lambda: 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
