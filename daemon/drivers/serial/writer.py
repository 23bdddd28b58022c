"""The serial stream's writer, in a child process of its own: it owns the port and the expiry.

``SerialOutput`` (``output.py``) starts ``stream`` through ``daemon.childproc``; the daemon's
vectors arrive over the pipe and wait in a queue of ``serial.queue_size`` (when it is full the
oldest is dropped and counted: latest wins). This process writes them in order: a write that
times out drops that telegram, a port that fails (a USB adapter pulled out) is closed and
reopened every ``reopen_interval_s`` until it returns; telegrams meanwhile are dropped and
counted.

Expiry, on this process's own clock, whatever the daemon does (frozen by SIGSTOP, starved,
busy): a vector past its ``t_expiry_s`` when its telegram is encoded goes out expired
(FEATURES_VALID, SOURCE_OK and every VALID bit clear, DATA_STALE set, values 0), and when the
newest telegram sent vouched for something and its expiry comes with no successor queued, it is
sent once more, expired: the same seq and heartbeat (nothing new was published), the not-valid
status. So a reader never gets a valid telegram past the expiry, and learns of the expiry even
while the daemon's main process is stopped. The servo command in the telegram (its velocity
and VALID bit) has its own expiry, which may come first: the writer schedules by
``FeatureVector.takeback_s`` (as the Modbus server does), so at the command's expiry the same
telegram goes out once more with the servo zero and not valid, and at the features' expiry
once more again, expired. The process runs at the daemon's priority (not
lowered like the Modbus server's): its work is a few telegrams a second, and a starved writer
would send the expiry telegram late.

Counters go to the daemon as ``("stats", pid, {...})`` when they changed, at most every
``STATS_PERIOD_S``, and once more at the end.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from typing import Any

import serial  # pyserial

from daemon.childproc import Channel, ChildSide
from daemon.drivers.serial.config import SerialStreamConfig
from daemon.drivers.serial.telegram import encode_ascii, encode_binary, telegram_from
from daemon.features import FeatureVector

log = logging.getLogger("sonotrack.serial")

STATS_PERIOD_S = 0.05
#: the longest the writer sleeps with nothing to do (it reports its counters meanwhile)
_IDLE_WAIT_S = 0.05


class SerialWriter:
    """The port, the queue and the expiry of the newest telegram sent (child process)."""

    def __init__(self, cfg: SerialStreamConfig, channel: Channel | None = None) -> None:
        self.cfg = cfg
        self.channel = channel
        self._encode = encode_binary if cfg.format == "binary" else encode_ascii
        self._queue: deque[FeatureVector] = deque()
        self._cond = threading.Condition()
        self._stopping = False
        self._port: serial.Serial | None = None
        #: newest sent, while something it says is to be taken back (``takeback_s``)
        self._vouching: FeatureVector | None = None
        self._warned = False
        #: the writer thread's own counters (written by it alone)
        self.counts = {"sent": 0, "dropped": 0, "expired": 0, "opens": 0}
        self._dropped_queued = 0  # dropped from the queue (under the condition's lock)
        self.connected = False
        self._reported: dict[str, Any] = {}
        self._next_stats_s = 0.0

    # ------------------------------------------------------------------ from the daemon
    def put(self, fv: FeatureVector) -> None:
        """(receive thread) Queue one vector; drop (and count) the oldest when behind."""
        with self._cond:
            if len(self._queue) >= self.cfg.queue_size:
                self._queue.popleft()
                self._dropped_queued += 1
            self._queue.append(fv)
            self._cond.notify()

    def request_stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()

    def stats(self) -> dict[str, Any]:
        with self._cond:
            return {**self.counts, "dropped": self.counts["dropped"] + self._dropped_queued,
                    "connected": self.connected, "queued": len(self._queue)}

    # ------------------------------------------------------------------ the writer
    def run(self) -> None:
        """Write until ``request_stop``; the port is closed at the end."""
        next_open = 0.0
        try:
            while True:
                self._report(time.monotonic())
                if self._port is None:
                    now = time.monotonic()
                    if now >= next_open and not self._open():
                        next_open = now + self.cfg.reopen_interval_s
                    if self._port is None:
                        if self._idle_without_port(next_open):
                            return
                        continue
                fv = self._next()
                if fv is None:
                    return
                if fv is not False:
                    self._send(fv)
        finally:
            self._close()
            self._report(math.inf, force=True)

    def _idle_without_port(self, next_open: float) -> bool:
        """No port: drop what waits, sleep until the next try; True when stopping."""
        with self._cond:
            self._dropped_queued += len(self._queue)
            self._queue.clear()
            if self._stopping:
                return True
            self._cond.wait(timeout=min(max(0.01, next_open - time.monotonic()), _IDLE_WAIT_S))
        return False

    def _next(self) -> FeatureVector | None | bool:
        """The next vector to send: the oldest queued, or the newest sent once more when its
        expiry (or its servo command's) comes first; False after a wait with nothing to
        send; None when stopping."""
        with self._cond:
            if not self._queue and not self._stopping:
                due_s = self._vouching.takeback_s() if self._vouching is not None else math.inf
                left_s = due_s - time.monotonic()
                if left_s <= 0:
                    fv, self._vouching = self._vouching, None
                    return fv
                self._cond.wait(timeout=min(left_s, _IDLE_WAIT_S))
                if not self._queue and not self._stopping:
                    return False
            if self._stopping:
                return None
            return self._queue.popleft()

    def _send(self, fv: FeatureVector) -> None:
        """Encode at the last moment, on this process's clock: past its expiry, expired."""
        now = time.monotonic()
        out = fv.live(now)  # expired, or its servo command zero past the command's expiry
        if fv.vouches and fv.expired(now):
            self.counts["expired"] += 1
        self._vouching = out if math.isfinite(out.takeback_s()) else None
        self._write(self._encode(telegram_from(out)))

    def _write(self, data: bytes) -> None:
        port = self._port
        assert port is not None
        try:
            port.write(data)
        except serial.SerialTimeoutException:
            self.counts["dropped"] += 1  # the port cannot keep up (a partial one fails its CRC)
        except (serial.SerialException, OSError) as err:
            self.counts["dropped"] += 1
            log.warning("serial: %s failed (%s); reopening", self.cfg.port, err)
            self._close()
        else:
            self.counts["sent"] += 1

    # ------------------------------------------------------------------ the port
    def _open(self) -> bool:
        try:
            self._port = serial.Serial(self.cfg.port, self.cfg.baudrate, timeout=0,
                                       write_timeout=self.cfg.write_timeout_s)
        except (serial.SerialException, OSError, ValueError) as err:
            if not self._warned:
                log.warning("serial: cannot open %s (serial.port): %s; retrying every %.1f s",
                            self.cfg.port, err, self.cfg.reopen_interval_s)
                self._warned = True
            return False
        self.counts["opens"] += 1
        self.connected = True
        self._warned = False
        log.info("serial: streaming %s telegrams on %s at %d baud", self.cfg.format,
                 self.cfg.port, self.cfg.baudrate)
        return True

    def _close(self) -> None:
        port, self._port = self._port, None
        self.connected = False
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                log.debug("serial: close", exc_info=True)

    def _report(self, now_s: float, force: bool = False) -> None:
        """The counters to the daemon, when they changed (at most every STATS_PERIOD_S)."""
        if self.channel is None or (now_s < self._next_stats_s and not force):
            return
        st = self.stats()
        if st != self._reported or force:
            self._reported = st
            self._next_stats_s = now_s + STATS_PERIOD_S
            self.channel.send(("stats", os.getpid(), st))


# --------------------------------------------------------------------------- the process
def stream(side: ChildSide, cfg_data: dict[str, Any]) -> None:
    """The writer process's main (run by ``daemon.childproc``): write until told to stop."""
    cfg = SerialStreamConfig.model_validate(cfg_data)
    writer = SerialWriter(cfg, side.channel)

    def on_message(msg: tuple[Any, ...]) -> None:
        if msg[0] == "fv":
            writer.put(msg[1])

    side.receive(on_message, writer.request_stop)
    side.started(os.getpid())
    writer.run()
