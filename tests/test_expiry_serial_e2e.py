"""End to end: ``sonotrackd run`` frozen (SIGSTOP of its main process, not of the serial writer's),
its serial stream read through a real socat pty pair by pyserial.

The writer process enforces the expiry on its own clock: while the daemon is stopped, the last
valid telegram is followed, at its expiry, by the same telegram expired (same seq and heartbeat,
FEATURES_VALID, SOURCE_OK and VALID clear, DATA_STALE set, zeros), once; valid telegrams come
back after SIGCONT. The expiry telegram must arrive while the daemon is still stopped, within
``LATE_BOUND_S`` of the latest expiry any telegram sent before the stop can have (a bound, not a
measurement: the figure is logged).
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time

import pytest
import serial
from test_modbus_e2e import START_TIMEOUT_S, Daemon
from test_modbus_peers import need_socat, pty_pair

from daemon.drivers.serial import Telegram, read_binary
from daemon.features import StatusFlags

log = logging.getLogger(__name__)

pytestmark = [need_socat, pytest.mark.integration]

FREEZE_S = 2.0
EXPIRY_S = 0.120  # loop.stale_periods 3 at loop.fps 25 (the defaults the daemon runs with)
#: the expiry telegram may reach the reader this long after the latest possible expiry
LATE_BOUND_S = 1.0


class TimedReader(threading.Thread):
    """The far end of the cable: every binary telegram with the reader's time it was read."""

    def __init__(self, path: str) -> None:
        super().__init__(name="serial-far-end", daemon=True)
        self.port = serial.Serial(path, 115200, timeout=0.005)
        self.got: list[tuple[float, Telegram]] = []
        self.bad = 0
        self._halt = threading.Event()
        self._new = threading.Condition()

    def run(self) -> None:
        buf = bytearray()
        while not self._halt.is_set():
            buf += self.port.read(4096)
            good, bad = read_binary(buf)
            t_s = time.monotonic()
            with self._new:
                self.bad += bad
                self.got += [(t_s, tg) for tg in good]
                if good:
                    self._new.notify_all()
        self.port.close()

    def wait_for(self, pred, timeout_s: float, since: int = 0) -> int | None:
        """Index of the first telegram from ``since`` on with ``pred(t_read, tg)``; None after
        ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._new:
            seen = since
            while True:
                for k in range(seen, len(self.got)):
                    if pred(*self.got[k]):
                        return k
                seen = len(self.got)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._new.wait(left)

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=5.0)


def _valid(tg: Telegram) -> bool:
    return bool(tg.flags & StatusFlags.FEATURES_VALID) or any(r.flags & 1 for r in tg.targets)


def test_a_frozen_daemon_has_its_serial_stream_say_not_valid_at_the_expiry(tmp_path) -> None:
    with pty_pair(tmp_path, "ser") as (a, b, _socat):
        far = TimedReader(b)
        far.start()
        d = Daemon(tmp_path, f'[serial]\nenabled = true\nport = "{a}"\n')
        try:
            i_valid = far.wait_for(lambda _t, tg: _valid(tg), START_TIMEOUT_S)
            assert i_valid is not None, "no valid telegram: " + d.log()[-2000:]
            os.kill(d.proc.pid, signal.SIGSTOP)
            t_stopped = time.monotonic()  # every telegram queued was captured before this
            try:
                n_stop = len(far.got)
                i_exp = far.wait_for(lambda _t, tg: not _valid(tg), FREEZE_S, n_stop)
                t_exp = far.got[i_exp][0] if i_exp is not None else None
                # nothing more while frozen (the expiry telegram is sent once)
                more = far.wait_for(lambda _t, _tg: True, 0.3, (i_exp or n_stop) + 1)
            finally:
                t_cont = time.monotonic()  # before the signal: a telegram after it is after this
                os.kill(d.proc.pid, signal.SIGCONT)
            n_cont = len(far.got)
            back = far.wait_for(lambda t, tg: t > t_cont and _valid(tg), START_TIMEOUT_S, n_cont)
        finally:
            rc = d.stop()
            far.stop()
    assert rc == 0, d.log()[-2000:]
    assert far.bad == 0
    assert i_exp is not None, "no not-valid telegram while the daemon was stopped"
    late_s = t_exp - (t_stopped + EXPIRY_S)
    log.info("expiry telegram read %.0f ms after the latest possible expiry", late_s * 1e3)
    assert t_exp < t_cont and late_s <= LATE_BOUND_S, (t_exp - t_stopped)
    last_valid = far.got[i_exp - 1][1]
    expired = far.got[i_exp][1]
    assert _valid(last_valid)
    assert (expired.seq, expired.heartbeat) == (last_valid.seq, last_valid.heartbeat)
    assert expired.flags & StatusFlags.DATA_STALE and not expired.flags & StatusFlags.SOURCE_OK
    assert expired.flags & StatusFlags.RUNNING  # the loop said running; only the data expired
    assert all(v == 0.0 for r in expired.targets for v in (*r.values, *r.errors))
    assert more is None, f"telegrams after the expiry one while stopped: {far.got[more:]}"
    assert back is not None, "no valid telegram after SIGCONT"
