"""Modbus TCP and RTU server publishing the register map of ``daemon.registers``.

pymodbus 3.16 runs in a child process of its own (``ModbusOutput`` starts it), so serving many
clients never competes with the real-time loop for the interpreter lock; the loop only puts the
newest FeatureVector in a slot (``publish`` never blocks) and a feeder thread sends it over a
pipe. In the server, the writer coroutine encodes the whole read block and writes it, input
registers and their holding mirror, without an await in between: a read is served either before
or after that write, so no read returns half of one frame and half of the next.

Writes into holding registers are validated in the server (``_Server._action``) before pymodbus
stores them: out-of-range value or unknown command -> exception 03, nothing stored; read-only or
unmapped address -> 02; function codes outside ``registers.SUPPORTED_FUNCTION_CODES`` -> 01; a
full command queue -> 06. Accepted writes become ``daemon.commands`` objects that the daemon side
submits to its CommandQueue (the answer, taken or full, goes back before the client is answered).

When no FeatureVector arrives for ``stale_after_s`` the block is rewritten with RUNNING and
FEATURES_VALID cleared, DATA_STALE set and every target's values 0 (fail safe), so a PLC never
reads valid-looking values from a daemon that hangs; a daemon that dies takes the server with it
(the pipe closes).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import ipaddress
import logging
import os
import signal
import struct
import threading
import time
from collections.abc import Sequence
from multiprocessing.connection import Connection
from typing import Any

from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.pdu import DecodePDU, ExceptionResponse, ModbusPDU
from pymodbus.pdu.register_message import (
    ReadHoldingRegistersRequest,
    ReadInputRegistersRequest,
)
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.server.requesthandler import ServerRequestHandler
from pymodbus.simulator import DataType, SimData, SimDevice

from daemon import commands as cmds
from daemon import registers as rm
from daemon.errors import OutputError
from daemon.features import SERVO_FIELDS, FeatureVector, StatusFlags

log = logging.getLogger("sonotrack.modbus")

_START_TIMEOUT_S = 20.0
_REPLY_TIMEOUT_S = 1.0
_SERVER_NICE = 19
_STATS_PERIOD_S = 0.25
_PYMODBUS_LOG_BURST = 5
_PYMODBUS_LOG_WINDOW_S = 10.0
_WATCH_PERIOD_S = 0.05
_RTU_REOPEN_S = 2.0
_WRITE_FCS = (6, 16)


# --------------------------------------------------------------------------- refused functions
async def _refuse(self: ModbusPDU, _context: Any, _device_id: int) -> ModbusPDU:
    return ExceptionResponse(self.function_code, ExcCodes.ILLEGAL_FUNCTION)


def _refusing_decode(self: ModbusPDU, data: bytes) -> None:
    # a malformed body of a refused function: refuse anyway
    with contextlib.suppress(Exception):
        type(self).__mro__[1].decode(self, data)
    self.sub_function_code = -1  # keep the decoder from swapping in the real sub-function


def _lenient_read_decode(self: ModbusPDU, data: bytes) -> None:
    # pymodbus rejects a bad count while decoding, which answers "0x80 01"; let the request
    # through so the data store answers 03 (illegal data value) as the protocol says
    self.address, self.count = struct.unpack(">HH", data[:4])


_READS: list[type[ModbusPDU]] = [
    type(f"Lenient{base.__name__}", (base,), {"decode": _lenient_read_decode})
    for base in (ReadHoldingRegistersRequest, ReadInputRegistersRequest)
]


def _refusal_pdus(known_only: bool) -> list[type[ModbusPDU]]:
    """PDU classes answering exception 01 for every function code we do not serve.

    Known function codes keep pymodbus's own frame-size rules (RTU needs them to find frame
    ends); with ``known_only`` False (TCP, where the MBAP header gives the length) every other
    code 1..127 is answered too instead of being dropped.
    """
    out: list[type[ModbusPDU]] = []
    table = DecodePDU(True).pdu_table
    for fc in range(1, 0x80):
        if fc in rm.SUPPORTED_FUNCTION_CODES:
            continue
        known = table.get(fc, (None, None))[0]
        if known is not None:
            base: type[ModbusPDU] = known
        elif known_only:
            continue
        else:
            base = ModbusPDU
        ns = {
            "function_code": fc,
            "datastore_update": _refuse,
            "decode": _refusing_decode,
            "decode_sub_function_code": classmethod(lambda cls, data: -1),
        }
        out.append(type(f"Refused{fc}", (base,), ns))
    return out + _READS


class _Answer(ModbusPDU):
    """Stands in for a request that gets a fixed exception without touching the data store."""

    def __init__(self, request: ModbusPDU, code: ExcCodes) -> None:
        super().__init__(dev_id=request.dev_id, transaction_id=request.transaction_id)
        self.function_code = request.function_code & 0x7F
        self.code = code

    async def datastore_update(self, _context: Any, _device_id: int) -> ModbusPDU:
        return ExceptionResponse(self.function_code, self.code)


# --------------------------------------------------------------------------- allow-list
def parse_allow(entries: Sequence[str]) -> list[ipaddress.IPv4Network | ipaddress.IPv6Network]:
    """Allowed client networks (a bare address is a /32 or /128); raises ValueError."""
    return [ipaddress.ip_network(e.strip(), strict=False) for e in entries]


def peer_allowed(peer_host: str, allow: Sequence[ipaddress.IPv4Network | ipaddress.IPv6Network]
                 ) -> bool:
    if not allow:
        return True
    try:
        ip = ipaddress.ip_address(peer_host.split("%")[0])
    except ValueError:
        return False
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return any(ip in net for net in allow)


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


# --------------------------------------------------------------------------- the output
def _device(unit_id: int, action: Any) -> SimDevice:
    """Separate blocks (input registers are not holding registers), addresses from the map."""
    holding = [SimData(0, count=rm.READ_BLOCK_COUNT, datatype=DataType.REGISTERS)]
    for start, end in rm.holding_ranges():
        holding.append(SimData(start, count=end - start, datatype=DataType.REGISTERS))
    inputs = [SimData(0, count=rm.READ_BLOCK_COUNT, datatype=DataType.REGISTERS)]
    # coils and discrete inputs are not served (refused with 01 before the data store)
    bits = [SimData(0, count=16, values=False, datatype=DataType.BITS)]
    return SimDevice(id=unit_id, simdata=(bits, list(bits), holding, inputs), action=action)


class _Server:
    """The server side, in its own process: pymodbus on an asyncio loop, the data store, the
    write validation. Talks to ``ModbusOutput`` in the daemon through ``_Channel``."""

    def __init__(self, cfg: ModbusConfig, identity: dict[str, Any], channel: _Channel) -> None:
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
            "refused_connections": self._tcp.refused_connections if self._tcp else 0,
        }

    def _send_stats(self) -> None:
        self.channel.send(("stats", self.stats()))

    def _screen(self, pdu: ModbusPDU, rtu: bool) -> ModbusPDU | None:
        """Count a request; answer (TCP) or ignore (RTU) one that is not for this unit."""
        self.requests += 1
        uid = self.cfg.unit_id
        if isinstance(pdu, ExceptionResponse):  # a client sent a function code >= 0x80
            return _Answer(pdu, ExcCodes.ILLEGAL_FUNCTION)
        if uid != 0 and pdu.dev_id != uid:
            # RTU: another device on the line; TCP: we are no gateway to that unit
            return None if rtu else _Answer(pdu, ExcCodes.GATEWAY_NO_RESPONSE)
        return pdu

    def _trace_pdu_tcp(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU | None:
        return pdu if sending else self._screen(pdu, rtu=False)

    def _trace_pdu_rtu(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU | None:
        return pdu if sending else self._screen(pdu, rtu=True)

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
                    custom_pdu=_refusal_pdus(known_only=False),
                    trace_pdu=self._trace_pdu_tcp,
                )
                self._core = self._tcp.context
                servers.append(self._tcp)
                try:
                    await self._tcp.serve_forever(background=True)
                except RuntimeError:
                    why = _start_failure.take() or "address in use or not available"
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
            custom_pdu=_refusal_pdus(known_only=True),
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
            why = _start_failure.take()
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
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), timeout=_WATCH_PERIOD_S)
            if self._stop_event.is_set() or self._stop_requested.is_set():
                return
            now = time.monotonic()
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
        if fv is None:
            return None
        flags = (fv.flags & ~(StatusFlags.FEATURES_VALID | StatusFlags.RUNNING)) | (
            StatusFlags.DATA_STALE
        )
        return dataclasses.replace(fv, flags=StatusFlags(flags))

    def _context(self, fv: FeatureVector | None) -> rm.Context:
        return rm.Context(fv, self.identity, self.cfg.word_order, self.commands_accepted,
                         self.last_command)

    async def _write_frame(self, fv: FeatureVector | None) -> None:
        """One frame's block into input registers and the holding mirror, no await between."""
        regs = rm.encode_read_block(self._context(fv))
        await self._internal_write(0, regs)
        self.frames_written += 1
        self._send_stats()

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
        if set_values is None:
            # reads: the application protocol's limit (pymodbus itself does not check it)
            return None if 1 <= count <= rm.MAX_READ_COUNT else ExcCodes.ILLEGAL_VALUE
        if self._internal:
            return None
        rc = await self._client_write(function_code, start_address, address, count, registers,
                                      [int(v) for v in set_values])
        if rc is not None:
            self.writes_refused += 1
        return rc

    async def _client_write(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        values: list[int],
    ) -> ExcCodes | None:
        if function_code not in _WRITE_FCS:
            return ExcCodes.ILLEGAL_FUNCTION
        if self.cfg.read_only:
            return ExcCodes.ILLEGAL_ADDRESS
        end = address + count
        if not any(lo <= address and end <= hi for lo, hi in rm.holding_ranges()):
            return ExcCodes.ILLEGAL_ADDRESS
        touched = rm.fields_overlapping(rm.Table.HOLDING, address, count)

        def merged(f: rm.Field) -> Any:
            regs = []
            for a in range(f.address, f.end):
                regs.append(values[a - address] if address <= a < end else
                            registers[a - start_address])
            return rm.decode_value(f, regs, self.cfg.word_order)

        for f in touched:
            if not rm.value_in_range(f, merged(f)):
                return ExcCodes.ILLEGAL_VALUE
        command: cmds.Command | None = None
        code = 0
        if any(f.name == "cmd_code" for f in touched):
            args = {f.name: merged(f) for f in rm.FIELDS if f.group == "command"}
            code = int(args["cmd_code"])
            built = self._build_command(args)
            if built is False:
                return ExcCodes.ILLEGAL_VALUE
            command = built or None
        desired_targets = sorted({f.target for f in touched if f.group.startswith("desired")
                                  and f.target is not None})
        for n in desired_targets:
            block = [f for f in rm.WRITE_FIELDS if f.group == f"desired {n}"]
            vals = {f.name: merged(f) for f in block}
            mask = int(vals[f"t{n}_desired_mask"])
            pairs = tuple((s, float(vals[f"t{n}_desired_{s}"])) for i, s in enumerate(SERVO_FIELDS)
                          if mask & (1 << i))
            command = cmds.SetDesired(target_id=n, values=pairs)
        if command is not None:
            if not await self._submit(command):
                log.warning("modbus: command queue full; %s refused (busy)", command)
                return ExcCodes.DEVICE_BUSY
            log.info("modbus: command %s", command)
        if any(f.name == "cmd_code" for f in touched):
            self.commands_accepted = (self.commands_accepted + 1) & 0xFFFF
            self.last_command = code
            await self._write_command_status()
            self._send_stats()
        return None

    async def _write_command_status(self) -> None:
        ctx = self._context(None)
        fa, fl = rm.BY_NAME["commands_accepted"], rm.BY_NAME["last_command"]
        assert fl.address == fa.end
        regs = rm.encode_value(fa, ctx.commands_accepted) + rm.encode_value(fl, ctx.last_command)
        await self._internal_write(fa.address, regs)

    def _build_command(self, a: dict[str, Any]) -> cmds.Command | None | bool:
        """The command the registers describe; None for NONE; False when not acceptable."""
        try:
            code = rm.Command(int(a["cmd_code"]))
        except ValueError:
            return False
        target = int(a["cmd_target"])
        if target != rm.ANY_TARGET and not 0 <= target < rm.MAX_TARGETS:
            return False
        tid = None if target == rm.ANY_TARGET else target
        if code == rm.Command.NONE:
            return None
        if code == rm.Command.ACQUIRE_SEED:
            return cmds.AcquireSeed(x_px=a["cmd_x_px"], y_px=a["cmd_y_px"], target_id=tid)
        if code == rm.Command.ACQUIRE_ELLIPSE:
            if a["cmd_a_px"] <= 0 or a["cmd_b_px"] <= 0:
                return False
            return cmds.AcquireEllipse(cx_px=a["cmd_x_px"], cy_px=a["cmd_y_px"],
                                       a_px=a["cmd_a_px"], b_px=a["cmd_b_px"],
                                       theta_deg=a["cmd_theta_deg"], target_id=tid)
        if code == rm.Command.RELEASE:
            return cmds.Release(target_id=tid)
        if code == rm.Command.PAUSE:
            return cmds.Pause()
        if code == rm.Command.RESUME:
            return cmds.Resume()
        if code == rm.Command.SELECT_PROFILE:
            idx = int(a["cmd_profile"])
            if not 0 <= idx < len(self._profiles):
                return False
            return cmds.SelectProfile(name=self._profiles[idx])
        if code == rm.Command.START_RECORDING:
            return cmds.StartRecording()
        return cmds.StopRecording()


# --------------------------------------------------------------------------- the process split
class _Channel:
    """One end of the pipe between the daemon and the server process; ``send`` is thread-safe
    and never raises (a dead peer is noticed by the receiving side)."""

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self._lock = threading.Lock()

    def send(self, msg: tuple[Any, ...]) -> None:
        with self._lock, contextlib.suppress(OSError, ValueError, EOFError):
            self.conn.send(msg)


class _StartFailure:
    """pymodbus says why a server could not start only in a log line ("Failed to start
    server [Errno 98] ..."), then raises a bare RuntimeError: the line is kept here for our own
    message (one line with the reason) instead of being logged, as is its "Repeating....".
    """

    PREFIX = "Failed to start server "

    def __init__(self) -> None:
        self._text = ""

    def swallow(self, record: logging.LogRecord, text: str) -> bool:
        if not record.name.startswith("pymodbus"):
            return False
        if text.startswith(self.PREFIX):
            self._text = text.removeprefix(self.PREFIX)
            return True
        return text == "Repeating...."

    def take(self) -> str:
        text, self._text = self._text, ""
        return text


_start_failure = _StartFailure()


class _ForwardLogs(logging.Handler):
    """In the server process: log records go to the daemon, which logs them.

    pymodbus logs one line per malformed request, so a client sending garbage could flood the
    journal: its records are limited to ``_PYMODBUS_LOG_BURST`` per ``_PYMODBUS_LOG_WINDOW_S``,
    the rest counted and reported in one line.
    """

    def __init__(self, channel: _Channel) -> None:
        super().__init__()
        self.channel = channel
        self._window_end_s = 0.0
        self._in_window = 0
        self._suppressed = 0

    def _limited(self, record: logging.LogRecord) -> bool:
        if not record.name.startswith("pymodbus"):
            return False
        now = time.monotonic()
        if now >= self._window_end_s:
            if self._suppressed:
                self.channel.send(("log", log.name, logging.WARNING,
                                   f"modbus: {self._suppressed} more pymodbus messages "
                                   f"suppressed in {_PYMODBUS_LOG_WINDOW_S:.0f} s", "", 0))
            self._window_end_s = now + _PYMODBUS_LOG_WINDOW_S
            self._in_window = self._suppressed = 0
        self._in_window += 1
        if self._in_window > _PYMODBUS_LOG_BURST:
            self._suppressed += 1
            return True
        return False

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage()
            if _start_failure.swallow(record, text) or self._limited(record):
                return
            if record.exc_info:
                text += "\n" + logging.Formatter().formatException(record.exc_info)
            self.channel.send(("log", record.name, record.levelno, text, record.pathname,
                               record.lineno))
        except Exception:  # noqa: BLE001 - logging must never raise
            pass


def _lower_priority() -> None:
    """The server yields the CPU to the loop: normal (not real-time) scheduling, nice 19."""
    try:
        if os.sched_getscheduler(0) not in (os.SCHED_OTHER, os.SCHED_BATCH):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.nice(_SERVER_NICE)
    except (OSError, AttributeError):
        pass


def _server_main(cfg_data: dict[str, Any], identity: dict[str, Any], conn: Connection,
                 level: int) -> None:
    """Entry point of the server process."""
    channel = _Channel(conn)
    root = logging.getLogger()
    root.handlers[:] = [_ForwardLogs(channel)]
    root.setLevel(level)
    logging.getLogger("pymodbus").setLevel(max(level, logging.WARNING))
    _lower_priority()
    cfg = ModbusConfig.model_validate(cfg_data)
    if cfg.server_cpus:
        try:
            os.sched_setaffinity(0, set(cfg.server_cpus))
        except (OSError, ValueError) as err:
            log.warning("modbus.server_cpus = %s: not applied (%s)", cfg.server_cpus, err)
    # the daemon decides when we stop (systemd signals the whole cgroup on stop; a dead
    # daemon closes the pipe, which stops us too)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    server = _Server(cfg, identity, channel)

    def receive() -> None:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):  # the daemon is gone: stop serving at once
                server.request_stop()
                return
            kind = msg[0]
            if kind == "fv":
                server.on_fv(msg[1])
            elif kind == "reply":
                server.on_reply(msg[1], msg[2])
            elif kind == "identity":
                server.set_identity(msg[1])
            elif kind == "stop":
                server.request_stop()
                return

    threading.Thread(target=receive, name="modbus-receive", daemon=True).start()
    try:
        asyncio.run(server.run())
    except Exception as err:  # noqa: BLE001 - reported to the daemon
        channel.send(("error", f"server failed: {type(err).__name__}: {err}"))
        log.exception("modbus: server failed")
    finally:
        channel.send(("stopped",))


def _slim(fv: FeatureVector) -> FeatureVector:
    """The vector without contours (the registers do not carry them; less to pickle)."""
    if not any(t.contour_px is not None for t in fv.targets):
        return fv
    return dataclasses.replace(
        fv, targets=tuple(dataclasses.replace(t, contour_px=None) for t in fv.targets)
    )


class _Child:
    """One server process and the daemon-side thread reading from it."""

    def __init__(self, proc: Any, channel: _Channel) -> None:
        self.proc = proc
        self.channel = channel
        self.started = threading.Event()
        self.error: str | None = None
        self.serving = False
        self.reader: threading.Thread | None = None


class ModbusOutput:
    """Output driver: ``start(commands)``, ``publish(fv)`` (never blocks), ``stop()``.

    The server runs in a child process (pymodbus's request handling would otherwise compete
    with the real-time loop for the interpreter lock). ``publish`` puts the vector in a
    latest-wins slot; a feeder thread sends it to the server; a reader thread submits the
    server's commands to the CommandQueue and answers whether the queue took them. A server
    process that dies is started again (backing off up to 10 s); meanwhile ``publish`` raises
    OutputError so the loop reports OUTPUT_FAILED.
    """

    name = "modbus"

    def __init__(self, cfg: ModbusConfig, identity: dict[str, Any]) -> None:
        self.cfg = cfg
        self.identity = dict(identity)
        self.identity.setdefault("product", rm.PRODUCT)
        self.identity.setdefault("map_version", rm.MAP_VERSION)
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
        self.restarts = 0
        self._commands: cmds.CommandQueue | None = None
        self._child: _Child | None = None
        self._cond = threading.Condition()
        self._latest: FeatureVector | None = None
        self._closing = False
        self._down = False
        self._feeder: threading.Thread | None = None
        self._stats: dict[str, Any] = {}

    # ------------------------------------------------------------------ Output interface
    def start(self, commands: cmds.CommandQueue) -> None:
        """Start the server process; raises OutputError (one line) when it cannot serve."""
        if self._child is not None:
            raise OutputError("modbus: already started")
        if not (self.cfg.tcp.enabled or self.cfg.rtu.enabled):
            log.info("modbus: neither tcp nor rtu enabled; not serving")
            return
        self._commands = commands
        self._closing = False
        self._spawn()
        self._feeder = threading.Thread(target=self._feed, name="modbus-feed", daemon=True)
        self._feeder.start()

    def set_identity(self, identity: dict[str, Any]) -> None:
        """After a reload that kept this output: publish the new checksum and profiles."""
        new = dict(identity)
        new.setdefault("product", rm.PRODUCT)
        new.setdefault("map_version", rm.MAP_VERSION)
        self.identity = new
        child = self._child
        if child is not None:
            child.channel.send(("identity", new))

    def publish(self, fv: FeatureVector) -> None:
        """Put the newest FeatureVector in the slot (latest wins; never blocks)."""
        with self._cond:
            self._latest = fv
            self._cond.notify()
        if self._down:
            raise OutputError("modbus: the server process is down (restarting)")

    def stop(self) -> None:
        """Stop the server process and release the port; idempotent."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        child, self._child = self._child, None
        if child is not None:
            self._end(child)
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
    def server_pid(self) -> int | None:
        child = self._child
        return child.proc.pid if child is not None else None

    # ------------------------------------------------------------------ the child process
    def _spawn(self) -> None:
        ctx = _mp_context()
        mine, theirs = ctx.Pipe(duplex=True)
        level = logging.getLogger("sonotrack.modbus").getEffectiveLevel()
        proc = ctx.Process(
            target=_server_main, name="sonotrack-modbus", daemon=True,
            args=(self.cfg.model_dump(mode="json"), self.identity, theirs, level),
        )
        try:
            with _stop_signals_blocked():
                proc.start()
        except (OSError, EOFError) as err:  # EOFError: the forkserver died under us
            mine.close()
            raise OutputError(
                f"modbus: cannot start the server process: {err or type(err).__name__}"
            ) from None
        finally:
            theirs.close()
        child = _Child(proc, _Channel(mine))
        child.reader = threading.Thread(target=self._read, args=(child,), name="modbus-read",
                                        daemon=True)
        child.reader.start()
        if not child.started.wait(_START_TIMEOUT_S):
            child.error = child.error or "the server did not start in time"
        if child.error:
            self._end(child)
            raise OutputError(f"modbus: {child.error}")
        with self._cond:
            closing = self._closing
            if not closing:
                self._child = child
                self._down = False
        if closing:  # stop() came while this one was starting
            self._end(child)

    def _end(self, child: _Child) -> None:
        child.channel.send(("stop",))
        child.proc.join(timeout=5.0)
        if child.proc.is_alive():  # it ignores SIGTERM (see _server_main): kill it
            log.warning("modbus: server process did not stop; killing it")
            child.proc.kill()
            child.proc.join(timeout=2.0)
        # the reader ends on the child's "stopped" or on the pipe's end; the pipe is closed
        # only after that (closing it under a blocked recv breaks the reader)
        if child.reader is not None and child.reader is not threading.current_thread():
            child.reader.join(timeout=2.0)
        with contextlib.suppress(OSError):
            child.channel.conn.close()

    def _restart(self) -> None:
        """(reader thread of the dead child) Start a new server, backing off on failure."""
        self._down = True
        backoff_s = 1.0
        while True:
            with self._cond:
                if self._closing:
                    return
                self._cond.wait(backoff_s)
                if self._closing:
                    return
            try:
                self._spawn()
            except OutputError as err:
                log.error("%s; retrying in %.0f s", err, min(2 * backoff_s, 10.0))
                backoff_s = min(2 * backoff_s, 10.0)
                continue
            self.restarts += 1
            log.warning("modbus: server process restarted")
            return

    # ------------------------------------------------------------------ daemon-side threads
    def _feed(self) -> None:
        while True:
            with self._cond:
                while self._latest is None and not self._closing:
                    self._cond.wait(0.5)
                if self._closing:
                    return
                fv, self._latest = self._latest, None
            child = self._child
            if child is not None:
                child.channel.send(("fv", _slim(fv)))

    def _read(self, child: _Child) -> None:
        channel = child.channel
        while True:
            try:
                msg = channel.conn.recv()
            except (EOFError, OSError, TypeError, ValueError):  # ended, or closed meanwhile
                break
            kind = msg[0]
            if kind == "stats":
                self._stats = msg[1]
            elif kind == "cmd":
                ok = self._commands is not None and self._commands.submit(msg[2])
                channel.send(("reply", msg[1], ok))
            elif kind == "log":
                _, name, levelno, text, pathname, lineno = msg
                logger = logging.getLogger(name)
                if logger.isEnabledFor(levelno):
                    logger.handle(logging.makeLogRecord(
                        {"name": name, "levelno": levelno, "msg": text, "pathname": pathname,
                         "filename": os.path.basename(pathname), "lineno": lineno,
                         "levelname": logging.getLevelName(levelno)}))
            elif kind == "started":
                self.tcp_address = tuple(msg[1]) if msg[1] else None  # type: ignore[assignment]
                child.serving = True
                child.started.set()
            elif kind == "error":
                if child.serving:
                    log.error("modbus: %s", msg[1])
                else:
                    child.error = msg[1]
                child.started.set()
            elif kind == "stopped":
                break
        child.started.set()
        if child.serving and not self._closing and self._child is child:
            child.proc.join(timeout=1.0)
            log.error("modbus: the server process ended (exit code %s); Modbus is not served",
                      child.proc.exitcode)
            self._child = None
            with contextlib.suppress(OSError):
                channel.conn.close()
            self._restart()


@contextlib.contextmanager
def _stop_signals_blocked() -> Any:
    """SIGINT and SIGTERM blocked in this thread meanwhile. The forkserver that the first
    ``Process.start`` launches inherits the mask, so a Ctrl-C in the terminal or systemd's
    SIGTERM to the whole cgroup cannot kill it (it only ignores SIGINT after its imports, and
    never SIGTERM) and take the server with it: it ends when the daemon does. A signal sent to
    the daemon meanwhile waits, or is taken by another thread; none is lost.

    The resource tracker is started first: starting it unblocks both signals in the calling
    thread (CPython's own guard for it), which would undo the mask before the forkserver."""
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    stop = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, stop)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _mp_context() -> Any:
    """forkserver: children start fast from a clean single-threaded server process."""
    import multiprocessing

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["daemon.drivers.modbus"])
    return ctx


# --------------------------------------------------------------------------- the driver
# (configuration models and registry declaration; kept at the end of the module)
from typing import Literal  # noqa: E402

from pydantic import Field, model_validator  # noqa: E402

from daemon.config import Section  # noqa: E402
from daemon.outputs import OutputBase  # noqa: E402
from daemon.registry import OutputContext, OutputDriver  # noqa: E402


class ModbusTcpConfig(Section):
    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = Field(5020, ge=0, le=65535, description="0: any free port")


class ModbusRtuConfig(Section):
    enabled: bool = False
    port: str = Field("/dev/ttyUSB0", min_length=1)
    baudrate: int = Field(19200, gt=0)
    parity: Literal["N", "E", "O"] = "E"
    stopbits: Literal[1, 2] = 1


class ModbusConfig(Section):
    """``[modbus]``: the register server (TCP and/or RTU)."""

    unit_id: int = Field(1, ge=0, le=247)
    word_order: Literal["ABCD", "CDAB"] = "ABCD"
    read_only: bool = False
    allow: list[str] = Field(default_factory=list, description="client addresses; empty: any")
    stale_after_s: float = Field(
        0.5, gt=0, description="no feature vector for this long: published as stale"
    )
    server_cpus: list[int] = Field(
        default_factory=list,
        description="CPUs for the server process (keep it off the loop's core); empty: inherit",
    )
    tcp: ModbusTcpConfig = ModbusTcpConfig()
    rtu: ModbusRtuConfig = ModbusRtuConfig()

    @model_validator(mode="after")
    def _allow_parses(self) -> ModbusConfig:
        for i, entry in enumerate(self.allow):
            try:
                ipaddress.ip_network(entry.strip(), strict=False)
            except ValueError:
                raise ValueError(
                    f"modbus.allow[{i}] = {entry!r}: not an IP address or network"
                ) from None
        return self


class _ModbusDriverOutput(ModbusOutput, OutputBase):
    """``ModbusOutput`` with the Output protocol's defaults for the hooks it does not use."""


def _build(cfg: ModbusConfig, ctx: OutputContext) -> ModbusOutput | None:
    if not (cfg.tcp.enabled or cfg.rtu.enabled):
        return None
    return _ModbusDriverOutput(cfg, ctx.identity)


DRIVER = OutputDriver("modbus", ModbusConfig, _build, order=10)
