"""The Modbus server, in a child process of its own: pymodbus 3.16 serving the register map.

``ModbusOutput`` (``output.py``) starts ``serve`` through ``daemon.childproc``. Here pymodbus
runs on an asyncio loop; the newest FeatureVector arrives from the daemon (latest wins) and the
writer coroutine encodes the whole read block and writes it, input registers and their holding
mirror, without an await in between: a read is served either before or after that write, so no
read returns half of one frame and half of the next.

What a request means is decided beside the map, not here: ``registers.check_read`` (the count
limit) and ``registers.decide_write`` (validation, the command a write carries) answer in
pymodbus's action hook before anything is stored; function codes outside
``registers.SUPPORTED_FUNCTION_CODES`` are refused (01) by the PDU shims (``pdu.py``); a full
command queue -> 06. Accepted commands go to the daemon, which submits them to its
CommandQueue (the answer, taken or full, comes back before the client is answered).

Every vector carries its expiry (``FeatureVector.t_expiry_s``, on the monotonic clock, which
is one clock for every process of the machine), and this process enforces it on its own clock,
whatever the daemon does (frozen, starved, busy): a timer rewrites the block at the expiry with
FEATURES_VALID, SOURCE_OK and every target's VALID bit cleared, DATA_STALE set and the values 0,
and every read checks the expiry first (a late timer cannot let one VALID read through), and
its answer again as it leaves (``_as_sent``: this process runs at a low priority and can be
preempted between the two; values expired meanwhile go out expired). Every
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
from collections.abc import Sequence
from typing import Any

from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.pdu import ExceptionResponse, ModbusPDU
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.server.requesthandler import ServerRequestHandler
from pymodbus.simulator import DataType, SimData, SimDevice

from daemon import commands as cmds
from daemon import registers as rm
from daemon.childproc import Channel, ChildSide
from daemon.drivers.modbus.access import parse_allow, peer_allowed
from daemon.drivers.modbus.config import ModbusConfig
from daemon.drivers.modbus.logfilter import BurstLimit, start_failure
from daemon.drivers.modbus.pdu import Answer, refusal_pdus
from daemon.features import FeatureVector, StatusFlags

log = logging.getLogger("sonotrack.modbus")

_REPLY_TIMEOUT_S = 1.0
_STATS_PERIOD_S = 0.25
_PYMODBUS_LOG_BURST = 5
_PYMODBUS_LOG_WINDOW_S = 10.0
_WATCH_PERIOD_S = 0.05
_AGE_ADDRESS = rm.BY_NAME["data_age_ms"].address
_RTU_REOPEN_S = 2.0


# --------------------------------------------------------------------------- connections
class _Handler(ServerRequestHandler):
    """A connection; refused at once when the peer is not on the allow-list."""

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)
        owner: _TcpServer = self.server
        peer = transport.get_extra_info("peername")
        host = str(peer[0]) if peer else ""
        if not peer_allowed(host, owner.allow):
            owner.refused_connections += 1
            log.warning("modbus: connection from %s refused (not in modbus.allow)", host)
            self.close()


class _TcpServer(ModbusTcpServer):
    def __init__(self, *args: Any, allow: Sequence[Any] = (), **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.allow = list(allow)
        self.refused_connections = 0

    def callback_new_connection(self) -> ServerRequestHandler:
        return _Handler(self, self.trace_packet, self.trace_pdu, self.trace_connect)


def _device(unit_id: int, action: Any) -> SimDevice:
    """Separate blocks (input registers are not holding registers), addresses from the map."""
    holding = [SimData(0, count=rm.READ_BLOCK_COUNT, datatype=DataType.REGISTERS)]
    for start, end in rm.holding_ranges():
        holding.append(SimData(start, count=end - start, datatype=DataType.REGISTERS))
    inputs = [SimData(0, count=rm.READ_BLOCK_COUNT, datatype=DataType.REGISTERS)]
    # coils and discrete inputs are not served (refused with 01 before the data store)
    bits = [SimData(0, count=16, values=False, datatype=DataType.BITS)]
    return SimDevice(id=unit_id, simdata=(bits, list(bits), holding, inputs), action=action)


# --------------------------------------------------------------------------- the server
class ModbusServer:
    """The server side, in its own process: pymodbus on an asyncio loop, the data store, the
    registers' meaning (``registers.writes``) applied to each request. Talks to
    ``ModbusOutput`` in the daemon through the child's channel."""

    def __init__(self, cfg: ModbusConfig, identity: dict[str, Any], channel: Channel) -> None:
        self.cfg = cfg
        self.identity = identity
        self.channel = channel
        self._allow = parse_allow(cfg.allow)
        self._profiles: list[str] = list(self.identity.get("profiles", ()))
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
        self._read_from: tuple[int, int] | None = None  # the newest read's (address, count)
        self._read_expiry_s = math.inf  # the expiry of the values that read served
        self._last_publish_s = 0.0
        self._stale_written = True
        self._internal = False
        self._core: Any = None
        self._tcp: _TcpServer | None = None
        self._rtu: ModbusSerialServer | None = None
        self._rtu_connected = False
        self.tcp_address: tuple[str, int] | None = None
        self.commands_accepted = 0
        self.last_command = 0
        self.requests = 0
        self.writes_refused = 0
        self.frames_written = 0
        self.expired_blocks = 0
        self.expired_answers = 0  # answers whose values expired between their read and send

    # ------------------------------------------------------------------ from the daemon

    def set_identity(self, identity: dict[str, Any]) -> None:
        """New identity after a configuration reload (checksum, profile names)."""
        self._profiles = list(identity.get("profiles", ()))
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

    async def _submit(self, command: cmds.Command) -> bool:
        """Hand a command to the daemon's queue; False when it is full (or does not answer)."""
        assert self._loop is not None
        self._next_request += 1
        request = self._next_request
        fut: asyncio.Future[bool] = self._loop.create_future()
        self._replies[request] = fut
        self.channel.send(("cmd", request, command))
        try:
            return await asyncio.wait_for(fut, timeout=_REPLY_TIMEOUT_S)
        except TimeoutError:
            self._replies.pop(request, None)
            return False

    def stats(self) -> dict[str, Any]:
        return {
            "requests": self.requests,
            "frames_written": self.frames_written,
            "commands_accepted": self.commands_accepted,
            "writes_refused": self.writes_refused,
            "expired_blocks": self.expired_blocks,
            "expired_answers": self.expired_answers,
            "refused_connections": self._tcp.refused_connections if self._tcp else 0,
        }

    def _send_stats(self) -> None:
        self.channel.send(("stats", self.stats()))

    def _screen(self, pdu: ModbusPDU, rtu: bool) -> ModbusPDU | None:
        """Count a request; answer (TCP) or ignore (RTU) one that is not for this unit."""
        self.requests += 1
        uid = self.cfg.unit_id
        if isinstance(pdu, ExceptionResponse):  # a client sent a function code >= 0x80
            return Answer(pdu, ExcCodes.ILLEGAL_FUNCTION)
        if uid != 0 and pdu.dev_id != uid:
            # RTU: another device on the line; TCP: we are no gateway to that unit
            return None if rtu else Answer(pdu, ExcCodes.GATEWAY_NO_RESPONSE)
        return pdu

    def _trace_pdu_tcp(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU | None:
        return self._as_sent(pdu) if sending else self._screen(pdu, rtu=False)

    def _trace_pdu_rtu(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU | None:
        return self._as_sent(pdu) if sending else self._screen(pdu, rtu=True)

    def _as_sent(self, pdu: ModbusPDU) -> ModbusPDU:
        """An answer as it leaves, on this process's clock: read-block values that expired
        since their read (this low-priority process preempted in between) go out expired."""
        read, self._read_from = self._read_from, None
        fv, regs = self._shown, getattr(pdu, "registers", None)
        if read is None or fv is None or not regs or time.monotonic() < self._read_expiry_s:
            return pdu
        address, count = read
        if len(regs) != count or address >= rm.READ_BLOCK_COUNT:
            return pdu
        block = rm.encode_read_block(self._context(fv.as_expired()))
        end = min(address + count, rm.READ_BLOCK_COUNT)
        pdu.registers = block[address:end] + list(regs[end - address:])  # type: ignore[attr-defined]
        self.expired_answers += 1
        return pdu

    def _trace_rtu_connect(self, connected: bool) -> None:
        self._rtu_connected = connected

    async def run(self) -> None:
        """Serve until ``request_stop``; the first message says started (or the error)."""
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._stop_event = asyncio.Event()
        device = _device(self.cfg.unit_id, self._action)
        servers: list[Any] = []
        try:
            if self.cfg.tcp.enabled:
                host, port = self.cfg.tcp.host, self.cfg.tcp.port
                self._tcp = _TcpServer(
                    device,
                    address=(host, port),
                    allow=self._allow,
                    custom_pdu=refusal_pdus(known_only=False),
                    trace_pdu=self._trace_pdu_tcp,
                )
                self._core = self._tcp.context
                servers.append(self._tcp)
                try:
                    await self._tcp.serve_forever(background=True)
                except RuntimeError:
                    why = start_failure.take() or "address in use or not available"
                    self.channel.send(("error", f"cannot listen on {host}:{port} (modbus.tcp): "
                                                f"{why}"))
                    return
                sock = self._tcp.transport.sockets[0]  # type: ignore[union-attr]
                self.tcp_address = sock.getsockname()[:2]
                log.info("modbus: TCP on %s:%d unit %d", *self.tcp_address, self.cfg.unit_id)
            if self.cfg.rtu.enabled:
                await self._open_rtu(device, first=True)
            await self._write_frame(None)
            await self._write_initial_holding()
            self.channel.send(("started", self.tcp_address))
            await self._serve(device)
        finally:
            for s in [*servers, self._rtu]:
                if s is not None:
                    try:
                        await s.shutdown()
                    except Exception:  # noqa: BLE001 - shutting down anyway
                        log.debug("modbus: shutdown", exc_info=True)

    async def _open_rtu(self, device: SimDevice, first: bool = False) -> bool:
        rtu = self.cfg.rtu
        if self._rtu is not None:
            try:
                await self._rtu.shutdown()
            except Exception:  # noqa: BLE001
                log.debug("modbus: rtu shutdown", exc_info=True)
        self._rtu = ModbusSerialServer(
            device,
            framer=FramerType.RTU,
            port=rtu.port,
            baudrate=rtu.baudrate,
            parity=rtu.parity,
            stopbits=rtu.stopbits,
            ignore_missing_devices=True,  # on a shared RS-485 line other ids are not ours
            custom_pdu=refusal_pdus(known_only=True),
            trace_pdu=self._trace_pdu_rtu,
            trace_connect=self._trace_rtu_connect,
        )
        if self._core is None:
            self._core = self._rtu.context
        else:
            self._rtu.context = self._core  # one data store for TCP and RTU
        try:
            await self._rtu.serve_forever(background=True)
        except RuntimeError:
            why = start_failure.take()
            if first:
                log.warning("modbus: cannot open %s (modbus.rtu): %s; retrying every %.0f s",
                            rtu.port, why or "not available", _RTU_REOPEN_S)
            self._rtu_connected = False
            return False
        # the transport connects in the next loop iteration
        await asyncio.sleep(0)
        self._rtu_connected = True
        log.info("modbus: RTU on %s %d %s%d unit %d", rtu.port, rtu.baudrate, rtu.parity,
                 rtu.stopbits, self.cfg.unit_id)
        return True

    async def _serve(self, device: SimDevice) -> None:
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
                await self._expire()
            if self._wake.is_set():
                self._wake.clear()
                with self._lock:
                    fv, self._pending, self._scheduled = self._pending, None, False
                if fv is not None:
                    self._last_fv = fv
                    self._stale_written = False
                    await self._write_frame(fv)
            elif not self._stale_written and now - self._last_publish_s > self.cfg.stale_after_s:
                self._stale_written = True
                await self._write_frame(self._stale(self._last_fv))
                log.warning("modbus: no feature vector for %.2f s: published as stale",
                            self.cfg.stale_after_s)
            if now >= next_stats:
                next_stats = now + _STATS_PERIOD_S
                self._send_stats()
            if self.cfg.rtu.enabled and not self._rtu_connected and now >= next_rtu_try:
                next_rtu_try = now + _RTU_REOPEN_S
                if await self._open_rtu(device):
                    log.info("modbus: %s reopened", self.cfg.rtu.port)

    @staticmethod
    def _stale(fv: FeatureVector | None) -> FeatureVector | None:
        """The vector as published when the daemon stopped publishing: expired, and RUNNING
        cleared too."""
        if fv is None:
            return None
        fv = fv.as_expired()
        return dataclasses.replace(fv, flags=fv.flags & ~StatusFlags.RUNNING)

    def _context(self, fv: FeatureVector | None) -> rm.Context:
        return rm.Context(fv, self.identity, self.cfg.word_order, self.commands_accepted,
                          self.last_command, time.monotonic())

    async def _write_frame(self, fv: FeatureVector | None) -> None:
        """One frame's block into input registers and the holding mirror, no await between
        (a vector already past its expiry goes in as expired)."""
        if fv is not None and fv.vouches and fv.expired(time.monotonic()):
            fv = fv.as_expired()
            self.expired_blocks += 1
        self._shown = fv
        self._expires_s = fv.t_expiry_s if fv is not None and fv.vouches else math.inf
        regs = rm.encode_read_block(self._context(fv))
        await self._internal_write(0, regs)
        self.frames_written += 1
        self._send_stats()

    async def _expire(self) -> None:
        """The expiry of the values shown has come: rewrite the block as expired (once)."""
        fv = self._shown
        self._expires_s = math.inf
        if fv is not None:
            log.debug("modbus: frame %d expired (%.0f ms after capture): published not valid",
                      fv.seq, 1e3 * (time.monotonic() - fv.t_capture_s))
            await self._write_frame(fv)

    async def _write_initial_holding(self) -> None:
        self._internal = True
        try:
            for f in rm.WRITE_FIELDS:
                regs = rm.encode_value(f, f.initial, self.cfg.word_order)
                await self._core.async_setValues(self.cfg.unit_id, 16, f.address, regs)
        finally:
            self._internal = False

    async def _internal_write(self, address: int, regs: list[int]) -> None:
        uid = self.cfg.unit_id
        self._internal = True
        try:
            # neither call suspends (the data store and our action never await anything that
            # yields), so no request is served between these two writes
            await self._core.async_setValues(uid, 4, address, regs)
            await self._core.async_setValues(uid, 16, address, regs)
        finally:
            self._internal = False

    # ------------------------------------------------------------------ write validation
    async def _action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        """pymodbus's hook before every read and write of the data store."""
        if set_values is None:
            refusal = rm.check_read(count)
            if refusal is not None:
                return ExcCodes(refusal)
            await self._before_read(start_address, address, count, registers)
            return None
        if self._internal:
            return None
        rc = await self._client_write(function_code, start_address, address, registers,
                                      [int(v) for v in set_values])
        if rc is not None:
            self.writes_refused += 1
        return rc

    async def _before_read(self, start_address: int, address: int, count: int,
                           registers: list[int]) -> None:
        """At every read, on this process's clock: values past their expiry are rewritten as
        expired before they are read, and ``data_age_ms`` is the age at this read. Nothing
        here suspends, so the read that follows sees exactly this block."""
        now = time.monotonic()
        if now >= self._expires_s:
            await self._expire()
        self._read_from, self._read_expiry_s = (address, count), self._expires_s
        if address <= _AGE_ADDRESS < address + count:
            registers[_AGE_ADDRESS - start_address] = rm.data_age_ms(self._shown, now)

    async def _client_write(self, function_code: int, start_address: int, address: int,
                            registers: list[int], values: list[int]) -> ExcCodes | None:
        decision = rm.decide_write(
            function_code, address, values, lambda a: registers[a - start_address],
            word_order=self.cfg.word_order, read_only=self.cfg.read_only,
            profiles=self._profiles,
        )
        if decision.refusal is not None:
            return ExcCodes(decision.refusal)
        command = decision.command
        if command is not None:
            if not await self._submit(command):
                log.warning("modbus: command queue full; %s refused (busy)", command)
                return ExcCodes.DEVICE_BUSY
            log.info("modbus: command %s", command)
        if decision.command_code is not None:
            self.commands_accepted = (self.commands_accepted + 1) & 0xFFFF
            self.last_command = decision.command_code
            await self._write_command_status()
            self._send_stats()
        return None

    async def _write_command_status(self) -> None:
        ctx = self._context(None)
        fa, fl = rm.BY_NAME["commands_accepted"], rm.BY_NAME["last_command"]
        assert fl.address == fa.end
        regs = rm.encode_value(fa, ctx.commands_accepted) + rm.encode_value(fl, ctx.last_command)
        await self._internal_write(fa.address, regs)


# --------------------------------------------------------------------------- the process
def serve(side: ChildSide, cfg_data: dict[str, Any], identity: dict[str, Any]) -> None:
    """The server process's main (run by ``daemon.childproc``): serve until told to stop."""
    side.log_handler.addFilter(start_failure)
    side.log_handler.addFilter(BurstLimit(_PYMODBUS_LOG_BURST, _PYMODBUS_LOG_WINDOW_S))
    logging.getLogger("pymodbus").setLevel(max(logging.getLogger().level, logging.WARNING))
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
        elif kind == "identity":
            server.set_identity(msg[1])

    side.receive(on_message, server.request_stop)
    try:
        asyncio.run(server.run())
    except Exception as err:  # noqa: BLE001 - reported to the daemon
        side.failed(f"server failed: {type(err).__name__}: {err}")
        log.exception("modbus: server failed")
