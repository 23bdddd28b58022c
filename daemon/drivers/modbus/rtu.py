"""Modbus RTU on a serial line (RS-485 adapter, or a pty in the tests): our framing over pyserial.

The port is opened non-blocking (pyserial, ``timeout=0``) and read from the event loop's
reader callback; ``framing.RtuFramer`` cuts requests out of the byte stream (CRC checked,
resynchronising after noise) and a silence of ``gap_s`` drops a partial frame. Requests are
answered one after the other (one worker), replies written without blocking (a line whose
other end does not read loses the reply, counted, instead of stalling the server). A port that
fails (unplugged adapter) is closed; the server opens it again every few seconds.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from typing import Any

import serial

from daemon.drivers.modbus.config import ModbusRtuConfig
from daemon.drivers.modbus.framing import Adu, RtuFramer, rtu
from daemon.drivers.modbus.logfilter import RateLimit

Answer = Callable[[int, bytes], Awaitable[bytes | None]]

#: a USB serial adapter delivers what it received in chunks up to 16 ms apart (its latency
#: timer), so a gap shorter than that would cut frames; RTU's 3.5 characters where longer
_MIN_GAP_S = 0.02


def gap_s(baudrate: int) -> float:
    """The silence that ends a frame: 3.5 characters of 11 bits, at least ``_MIN_GAP_S``."""
    return max(3.5 * 11.0 / baudrate, _MIN_GAP_S)


class RtuLine:
    def __init__(self, cfg: ModbusRtuConfig, answer: Answer, limit: RateLimit) -> None:
        self.cfg = cfg
        self.answer = answer
        self.limit = limit
        self.framer = RtuFramer()
        self._port: serial.Serial | None = None
        self._queue: asyncio.Queue[Adu] = asyncio.Queue(maxsize=64)
        self._worker: asyncio.Task[None] | None = None
        self._gap: asyncio.TimerHandle | None = None
        self.counts: dict[str, int] = dict.fromkeys(
            ("rtu_frames", "rtu_replies_lost", "rtu_frames_dropped", "rtu_port_errors"), 0)

    @property
    def connected(self) -> bool:
        return self._port is not None

    def open(self) -> str | None:
        """Open the port and serve it; None, or why it cannot be opened."""
        c = self.cfg
        try:
            port = serial.Serial(c.port, c.baudrate, parity=c.parity, stopbits=c.stopbits,
                                 bytesize=8, timeout=0, write_timeout=0, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as err:
            return str(err)
        loop = asyncio.get_running_loop()
        self._port = port
        loop.add_reader(port.fileno(), self._readable)
        if self._worker is None:
            self._worker = loop.create_task(self._work())
        return None

    def close(self) -> None:
        port, self._port = self._port, None
        if self._gap is not None:
            self._gap.cancel()
        if port is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(port.fileno())
            with contextlib.suppress(Exception):
                port.close()

    async def shutdown(self) -> None:
        self.close()
        if self._worker is not None:
            self._worker.cancel()
            with contextlib.suppress(BaseException):
                await self._worker
            self._worker = None

    def _readable(self) -> None:
        port = self._port
        if port is None:
            return
        try:
            data = port.read(4096)
        except (serial.SerialException, OSError) as err:
            self._failed(err)
            return
        if not data:
            return
        loop = asyncio.get_running_loop()
        if self._gap is not None:
            self._gap.cancel()
        self._gap = loop.call_later(gap_s(self.cfg.baudrate), self.framer.gap)
        for adu in self.framer.feed(data):
            self.counts["rtu_frames"] += 1
            try:
                self._queue.put_nowait(adu)
            except asyncio.QueueFull:  # a master does not send faster than it is answered
                self.counts["rtu_frames_dropped"] += 1

    def _failed(self, err: Exception) -> None:
        self.counts["rtu_port_errors"] += 1
        self.limit.warning("rtu", "modbus: %s failed (%s); reopening", self.cfg.port, err)
        self.close()

    async def _work(self) -> None:
        while True:
            adu = await self._queue.get()
            reply = await self.answer(adu.unit, adu.pdu)
            port = self._port
            if reply is None or port is None:
                continue
            frame = rtu(adu.unit, reply)
            try:
                # non-blocking (write_timeout=0): what the line does not take now is lost
                if (port.write(frame) or 0) < len(frame):
                    self.counts["rtu_replies_lost"] += 1
            except serial.SerialTimeoutException:
                self.counts["rtu_replies_lost"] += 1
            except (serial.SerialException, OSError) as err:
                self._failed(err)

    def stats(self) -> dict[str, Any]:
        return {**self.counts, "rtu_bytes_skipped": self.framer.skipped_bytes}
