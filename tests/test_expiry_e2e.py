"""End to end: ``sonotrackd run`` frozen (SIGSTOP of its main process, not of the Modbus
server's), read by a pymodbus client polling every 5 ms as a PLC would.

The server process enforces the expiry on its own clock: no read ever returns VALID with data
older than its expiry (measured by the client on the machine's monotonic clock, allowing the
read's own round trip), the reads during the freeze say DATA_STALE with SOURCE_OK cleared and
zeros, and VALID comes back after SIGCONT.
"""

from __future__ import annotations

import logging
import os
import signal
import time

import pytest
from expiry_support import Poller, assert_age_register_is_the_age_at_the_read, worst_valid_age_ms
from test_modbus_e2e import START_TIMEOUT_S, Daemon

from daemon.features import StatusFlags

log = logging.getLogger(__name__)

pytestmark = pytest.mark.integration  # the daemon process, its Modbus server, a real client

FREEZE_S = 1.0
EXPIRY_MS = 120  # loop.stale_periods 3 at loop.fps 25 (the defaults the daemon runs with)


def test_a_frozen_daemon_never_has_valid_values_served_past_their_expiry(tmp_path) -> None:
    d = Daemon(tmp_path)
    poller = Poller(d.port, period_s=0.005)
    try:
        poller.start()
        poller.wait_for(lambda r: r.valid, START_TIMEOUT_S, "valid features")
        t_stop = time.monotonic()
        os.kill(d.proc.pid, signal.SIGSTOP)
        t_stopped = time.monotonic()  # every frame the server holds was captured before this
        try:
            poller.wait_for(lambda r: r.t_sent_s >= t_stop + FREEZE_S, 10.0 + FREEZE_S,
                            "polls through the freeze")
        finally:
            t_cont = time.monotonic()  # before the signal: a read sent after it is after this
            os.kill(d.proc.pid, signal.SIGCONT)
        back = poller.wait_for(lambda r: r.valid and r.t_sent_s > t_cont, START_TIMEOUT_S,
                               "VALID again after SIGCONT")
    finally:
        poller.stop()
        rc = d.stop()
    assert rc == 0, d.log()[-2000:]
    reads = poller.reads
    assert {r.expiry_ms for r in reads if r.valid} == {EXPIRY_MS}
    # the promise: no VALID read of data older than its expiry, frozen or not (the age when the
    # request went out is a lower bound of the age when it was served; +1: ms truncation)
    late = [r for r in reads if r.valid and r.age_at_sent_ms() > EXPIRY_MS + 1]
    assert not late, f"{len(late)} VALID reads past the expiry, first {late[0]}"
    lo, hi = worst_valid_age_ms(reads, t_stop, t_cont)
    log.info("worst age of a VALID read during the freeze: %.0f..%.0f ms", lo, hi)
    # once every frame the server can hold has expired, it says so on its own, at every read:
    # not valid, DATA_STALE, SOURCE_OK cleared, values zero
    t_all_expired = t_stopped + (EXPIRY_MS + 1) / 1e3
    frozen = [r for r in reads if t_all_expired <= r.t_sent_s and r.t_answered_s <= t_cont]
    assert frozen, "no poll answered during the freeze"  # the one waited for, at least
    for r in frozen:
        assert not r.valid and r.t0_cx_px == 0.0, r
        assert r.flags & StatusFlags.DATA_STALE and not r.flags & StatusFlags.SOURCE_OK, r
    assert back.t_sent_s > t_cont and back.t0_cx_px != 0.0
    # the age register is the server's age at the read: between the client's own bounds
    assert_age_register_is_the_age_at_the_read(reads)
