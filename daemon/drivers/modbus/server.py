"""The Modbus server, in a child process of its own: our framing over asyncio, our register map.

``ModbusOutput`` (``output.py``) starts ``serve`` through ``daemon.childproc``. Here an asyncio
loop serves Modbus TCP (``tcp.py``) and RTU (``rtu.py``), framed by ``framing.py`` and decoded
by ``wire.py``; no protocol library is involved (pymodbus stays the tests' client): the
application protocol of eight function codes is small, and owning the framing is what lets
pipelined requests, lying headers, idle and surplus connections be handled as the product
needs. The newest FeatureVector arrives from the daemon (latest wins) and the writer encodes
the whole read block and replaces the store's block with it in one step (``store.py``): a read
is served either before or after that write, so no read returns half of one frame and half of
the next.

What a request means is decided beside the map, not here: ``dispatch.py`` applies
``registers.check_read`` (the count limit), ``registers.decide_write`` (validation, the command
a write carries) and ``registers.bits`` (discrete inputs, coils) before anything is stored; a
full command queue -> 06. Accepted commands go to the daemon, which submits them to its
CommandQueue (the answer, taken or full, comes back before the client is answered).

Every vector carries its expiry (``FeatureVector.t_expiry_s``, on the monotonic clock, which
is one clock for every process of the machine), and this process enforces it on its own clock,
whatever the daemon does (frozen, starved, busy): a timer rewrites the block at the expiry with
FEATURES_VALID, SOURCE_OK and every target's VALID bit cleared, DATA_STALE set and the values 0
(and at the servo command's own expiry, if sooner, with its velocity 0 and VALID clear),
and every read checks the expiry first (a late timer cannot let one VALID read through). Every
read that covers ``data_age_ms`` gets the age of the data at that read. When no FeatureVector
arrives for ``stale_after_s`` the block is rewritten once more with RUNNING cleared too (the
publisher stopped); a daemon that dies takes the server with it (the pipe closes).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import threading
import time
from typing import Any

from daemon import commands as cmds
from daemon import registers as rm
from daemon.childproc import Channel, ChildSide
from daemon.drivers.modbus.access import parse_allow
from daemon.drivers.modbus.config import ModbusConfig
from daemon.drivers.modbus.dispatch import Dispatcher
from daemon.drivers.modbus.logfilter import OneLineAsyncio, RateLimit
from daemon.drivers.modbus.rtu import RtuLine
from daemon.drivers.modbus.store import Store
from daemon.drivers.modbus.tcp import TcpServer
from daemon.features import FeatureVector, StatusFlags

log = logging.getLogger("sonotrack.modbus")

_REPLY_TIMEOUT_S = 1.0
_STATS_PERIOD_S = 0.25
_WATCH_PERIOD_S = 0.05
_RTU_REOPEN_S = 2.0
_LOG_BURST = 3
_LOG_WINDOW_S = 10.0


class ModbusServer:
    """The server side, in its own process: TCP and RTU on an asyncio loop, the data store,
    the registers' meaning (``dispatch.py``) applied to each request. Talks to
    ``ModbusOutput`` in the daemon through the child's channel."""

    def __init__(self, cfg: ModbusConfig, identity: dict[str, Any], channel: Channel) -> None:
        self.cfg = cfg
        self.identity = identity
        self.channel = channel
        self.profiles: dict[int, str] = rm.profile_table(self.identity)
        self.handshake = rm.Handshake()  # cmd_echo_id .. cmd_reason (registers.handshake)
        self.store = Store(cfg.word_order)
        self.limit = RateLimit(_LOG_BURST, _LOG_WINDOW_S)
        self.dispatch = Dispatcher(self, self.limit)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._stop_event: asyncio.Event | None = None
        self._replies: dict[int, asyncio.Future[bool]] = {}
        self._next_request = 0
        self._lock = threading.Lock()
        self._stop_requested = threading.Event()  # also before the loop exists
        self._pending: FeatureVector | None = None
        self._scheduled = False
        self._last_fv: FeatureVector | None = None
        self._shown: FeatureVector | None = None  # what the block says now
        self._expires_s = math.inf  # when the block must be rewritten as expired
        self._last_publish_s = 0.0
        self._stale_written = True
        self._tcp: TcpServer | None = None
        self._rtu: RtuLine | None = None
        self.tcp_address: tuple[str, int] | None = None
        self.commands_accepted = 0
        self.last_command = 0
        self.frames_written = 0
        self.expired_blocks = 0

    # ------------------------------------------------------------------ from the daemon

    def set_identity(self, identity: dict[str, Any]) -> None:
        """New identity after a configuration reload (checksum, profile names)."""
        self.profiles = rm.profile_table(identity)
        self.identity = identity

    def on_fv(self, fv: FeatureVector) -> None:
        """(receiver thread) The newest FeatureVector: latest wins."""
        loop, wake = self._loop, self._wake
        with self._lock:
            self._pending = fv
            self._last_publish_s = time.monotonic()
            if self._scheduled or loop is None or wake is None:
                return
            self._scheduled = True
        with contextlib.suppress(RuntimeError):  # the loop is closing
            loop.call_soon_threadsafe(wake.set)

    def on_reply(self, request: int, ok: bool) -> None:
        """(receiver thread) The daemon's answer to a submitted command."""
        loop = self._loop
        if loop is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._resolve, request, ok)

    def on_done(self, request: int, outcome: cmds.Outcome) -> None:
        """(receiver thread) How a submitted command ended (the handshake's DONE/FAILED)."""
        loop = self._loop
        if loop is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._finish, request, outcome)

    def _finish(self, request: int, outcome: cmds.Outcome) -> None:
        if self.handshake.finish(request, outcome):
            self._write_command_status()

    def _resolve(self, request: int, ok: bool) -> None:
        fut = self._replies.pop(request, None)
        if fut is not None and not fut.done():
            fut.set_result(ok)

    def request_stop(self) -> None:
        """(any thread) Stop serving."""
        self._stop_requested.set()
        loop, stop_event = self._loop, self._stop_event
        if loop is not None and stop_event is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(stop_event.set)

    # ------------------------------------------------------------------ for the dispatcher
    async def submit(self, command: cmds.Command) -> int | None:
        """Hand a command to the daemon's queue: its request number (the handshake's ticket),
        or None when the queue is full (or does not answer)."""
        assert self._loop is not None
        self._next_request += 1
        request = self._next_request
        fut: asyncio.Future[bool] = self._loop.create_future()
        self._replies[request] = fut
        self.channel.send(("cmd", request, command))
        try:
            return request if await asyncio.wait_for(fut, timeout=_REPLY_TIMEOUT_S) else None
        except TimeoutError:
            self._replies.pop(request, None)
            return None

    def command_counted(self, code: int, cmd_id: int | None, ticket: int | None) -> None:
        """An accepted command (``cmd_code`` written, or a coil): acknowledge it in the block
        and start its handshake (``ticket``: its submission, None if nothing was submitted)."""
        self.commands_accepted = (self.commands_accepted + 1) & 0xFFFF
        self.last_command = code
        self.handshake.start(cmd_id, code, ticket)
        self._write_command_status()
        self._send_stats()

    def before_read(self) -> FeatureVector | None:
        """At every read, on this process's clock: values past their expiry are rewritten as
        expired before they are read. Returns the vector the block shows (``data_age_ms``).
        Nothing here suspends, so the read that follows sees exactly this block."""
        if time.monotonic() >= self._expires_s:
            self._expire()
        return self._shown

    async def _answer_tcp(self, unit: int, pdu: bytes) -> bytes | None:
        return await self.dispatch.answer(unit, pdu, rtu=False)

    async def _answer_rtu(self, unit: int, pdu: bytes) -> bytes | None:
        return await self.dispatch.answer(unit, pdu, rtu=True)

    # ------------------------------------------------------------------ counters
    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            **self.dispatch.stats(),
            "frames_written": self.frames_written,
            "commands_accepted": self.commands_accepted,
            "expired_blocks": self.expired_blocks,
            "refused_connections": 0,
            "log_lines_suppressed": self.limit.suppressed_total,
        }
        if self._tcp is not None:
            out.update(self._tcp.stats())
        if self._rtu is not None:
            out.update(self._rtu.stats())
        return out

    def _send_stats(self) -> None:
        self.channel.send(("stats", self.stats()))

    # ------------------------------------------------------------------ serving
    async def run(self) -> None:
        """Serve until ``request_stop``; the first message says started (or the error)."""
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._stop_event = asyncio.Event()
        try:
            if self.cfg.tcp.enabled and not await self._open_tcp():
                return
            if self.cfg.rtu.enabled:
                self._rtu = RtuLine(self.cfg.rtu, self._answer_rtu, self.limit)
                self._open_rtu(first=True)
            self._write_frame(None)
            self.channel.send(("started", self.tcp_address))
            await self._serve()
        finally:
            if self._tcp is not None:
                await self._tcp.close()
            if self._rtu is not None:
                await self._rtu.shutdown()

    async def _open_tcp(self) -> bool:
        host, port = self.cfg.tcp.host, self.cfg.tcp.port
        self._tcp = TcpServer(self.cfg.tcp, parse_allow(self.cfg.allow), self._answer_tcp,
                              self.limit)
        try:
            self.tcp_address = await self._tcp.start()
        except OSError as err:
            why = (err.strerror or str(err)).lower()
            self.channel.send(("error", f"cannot listen on {host}:{port} (modbus.tcp): {why}"))
            self._tcp = None
            return False
        log.info("modbus: TCP on %s:%d unit %d", *self.tcp_address, self.cfg.unit_id)
        return True

    def _open_rtu(self, first: bool = False) -> bool:
        rtu, line = self.cfg.rtu, self._rtu
        assert line is not None
        why = line.open()
        if why is not None:
            if first:
                log.warning("modbus: cannot open %s (modbus.rtu): %s; retrying every %.0f s",
                            rtu.port, why, _RTU_REOPEN_S)
            return False
        log.info("modbus: RTU on %s %d %s%d unit %d", rtu.port, rtu.baudrate, rtu.parity,
                 rtu.stopbits, self.cfg.unit_id)
        return True

    async def _serve(self) -> None:
        assert self._wake is not None and self._stop_event is not None
        next_rtu_try = time.monotonic() + _RTU_REOPEN_S
        next_stats = 0.0
        while not (self._stop_event.is_set() or self._stop_requested.is_set()):
            timeout_s = min(_WATCH_PERIOD_S, max(self._expires_s - time.monotonic(), 0.0))
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), timeout=timeout_s)
            if self._stop_event.is_set() or self._stop_requested.is_set():
                return
            now = time.monotonic()
            if now >= self._expires_s:
                self._expire()
            if self._wake.is_set():
                self._wake.clear()
                with self._lock:
                    fv, self._pending, self._scheduled = self._pending, None, False
                if fv is not None:
                    self._last_fv = fv
                    self._stale_written = False
                    self._write_frame(fv)
            elif not self._stale_written and now - self._last_publish_s > self.cfg.stale_after_s:
                self._stale_written = True
                self._write_frame(_stale(self._last_fv))
                log.warning("modbus: no feature vector for %.2f s: published as stale",
                            self.cfg.stale_after_s)
            if now >= next_stats:
                next_stats = now + _STATS_PERIOD_S
                self.limit.flush()
                self._send_stats()
            if self._rtu is not None and not self._rtu.connected and now >= next_rtu_try:
                next_rtu_try = now + _RTU_REOPEN_S
                if self._open_rtu():
                    log.info("modbus: %s reopened", self.cfg.rtu.port)

    def _context(self, fv: FeatureVector | None) -> rm.Context:
        return rm.Context(fv, self.identity, self.cfg.word_order, self.commands_accepted,
                          self.last_command, time.monotonic(), self.handshake.registers())

    def _write_frame(self, fv: FeatureVector | None) -> None:
        """One frame's block into the store, in one step (a vector already past its expiry
        goes in as expired)."""
        if fv is not None:
            now = time.monotonic()
            if fv.vouches and fv.expired(now):
                self.expired_blocks += 1
            fv = fv.live(now)  # expired, or its servo command zero past the command's expiry
        self._shown = fv
        # the next rewrite: the values' expiry, or the servo command's if that comes first
        self._expires_s = fv.takeback_s() if fv is not None else math.inf
        self.store.set_block(rm.encode_read_block(self._context(fv)))
        self.frames_written += 1
        self._send_stats()

    def _expire(self) -> None:
        """The expiry of the values shown has come: rewrite the block as expired (once)."""
        fv = self._shown
        self._expires_s = math.inf
        if fv is not None:
            log.debug("modbus: frame %d expired (%.0f ms after capture): published not valid",
                      fv.seq, 1e3 * (time.monotonic() - fv.t_capture_s))
            self._write_frame(fv)

    def _write_command_status(self) -> None:
        ctx = self._context(None)
        fa, fl = rm.BY_NAME["commands_accepted"], rm.BY_NAME["last_command"]
        assert fl.address == fa.end
        regs = rm.encode_value(fa, ctx.commands_accepted) + rm.encode_value(fl, ctx.last_command)
        self.store.patch(fa.address, regs)
        self.store.patch(rm.HANDSHAKE_BASE, list(ctx.handshake))


def _stale(fv: FeatureVector | None) -> FeatureVector | None:
    """The vector as published when the daemon stopped publishing: expired, and RUNNING
    cleared too."""
    if fv is None:
        return None
    fv = fv.as_expired()
    return dataclasses.replace(fv, flags=fv.flags & ~StatusFlags.RUNNING)


# --------------------------------------------------------------------------- the process
def serve(side: ChildSide, cfg_data: dict[str, Any], identity: dict[str, Any]) -> None:
    """The server process's main (run by ``daemon.childproc``): serve until told to stop."""
    side.log_handler.addFilter(OneLineAsyncio(_LOG_BURST, _LOG_WINDOW_S))
    cfg = ModbusConfig.model_validate(cfg_data)
    if cfg.server_cpus:
        try:
            os.sched_setaffinity(0, set(cfg.server_cpus))
        except (OSError, ValueError) as err:
            log.warning("modbus.server_cpus = %s: not applied (%s)", cfg.server_cpus, err)
    server = ModbusServer(cfg, identity, side.channel)

    def on_message(msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "fv":
            server.on_fv(msg[1])
        elif kind == "reply":
            server.on_reply(msg[1], msg[2])
        elif kind == "done":
            server.on_done(msg[1], msg[2])
        elif kind == "identity":
            server.set_identity(msg[1])

    side.receive(on_message, server.request_stop)
    try:
        asyncio.run(server.run())
    except Exception as err:  # noqa: BLE001 - reported to the daemon
        side.failed(f"server failed: {type(err).__name__}: {err}")
        log.error("modbus: server failed: %s: %s", type(err).__name__, err)
