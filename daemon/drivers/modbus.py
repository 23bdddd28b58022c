"""Modbus TCP and RTU server publishing the register map of ``daemon.registers``.

pymodbus 3.16 runs in its own thread with its own asyncio loop; the real-time loop only hands
over the newest FeatureVector (``publish`` never blocks). The writer coroutine encodes the whole
read block and writes it, input registers and their holding mirror, without an await in between:
a read is served either before or after that write, so no read returns half of one frame and half
of the next.

Writes into holding registers are validated here (``_action``) before pymodbus stores them:
out-of-range value or unknown command -> exception 03, nothing stored; read-only or unmapped
address -> 02; function codes outside ``registers.SUPPORTED_FUNCTION_CODES`` -> 01; a full
command queue -> 06. Accepted writes become ``daemon.commands`` objects on the CommandQueue.

When no FeatureVector arrives for ``stale_after_s`` the block is rewritten with RUNNING and
FEATURES_VALID cleared, DATA_STALE set and every target's values 0 (fail safe), so a PLC never
reads valid-looking values from a daemon that stopped.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import ipaddress
import logging
import struct
import threading
import time
from collections.abc import Sequence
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
from daemon.config import ModbusConfig
from daemon.errors import OutputError
from daemon.features import SERVO_FIELDS, FeatureVector, StatusFlags

log = logging.getLogger("sonotrack.modbus")

_START_TIMEOUT_S = 10.0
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


class ModbusOutput:
    """Output driver: ``start(commands)``, ``publish(fv)`` (never blocks), ``stop()``."""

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
            self._allow = parse_allow(cfg.allow)
        except ValueError as err:
            raise OutputError(f"modbus.allow: {err}") from None
        self._profiles: list[str] = list(self.identity.get("profiles", ()))
        self._commands: cmds.CommandQueue | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._stop_event: asyncio.Event | None = None
        self._started = threading.Event()
        self._start_error: str | None = None
        self._lock = threading.Lock()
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

    # ------------------------------------------------------------------ Output interface
    def start(self, commands: cmds.CommandQueue) -> None:
        """Bind and serve; raises OutputError (one line) when the server cannot start."""
        if self._thread is not None:
            raise OutputError("modbus: already started")
        if not (self.cfg.tcp.enabled or self.cfg.rtu.enabled):
            log.info("modbus: neither tcp nor rtu enabled; not serving")
            return
        self._commands = commands
        self._thread = threading.Thread(target=self._thread_main, name="modbus", daemon=True)
        self._thread.start()
        if not self._started.wait(_START_TIMEOUT_S):
            self._start_error = self._start_error or "server did not start in time"
        if self._start_error:
            self.stop()
            raise OutputError(f"modbus: {self._start_error}")

    def publish(self, fv: FeatureVector) -> None:
        """Hand the newest FeatureVector to the server thread (latest wins; never blocks)."""
        loop, wake = self._loop, self._wake
        with self._lock:
            self._pending = fv
            self._last_publish_s = time.monotonic()
            if self._scheduled or loop is None or wake is None:
                return
            self._scheduled = True
        with contextlib.suppress(RuntimeError):  # the loop is closing
            loop.call_soon_threadsafe(wake.set)

    def stop(self) -> None:
        """Stop serving and release the port; idempotent."""
        loop, stop_event, thread = self._loop, self._stop_event, self._thread
        if loop is not None and stop_event is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(stop_event.set)
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        self._thread = None

    def stats(self) -> dict[str, int]:
        return {
            "requests": self.requests,
            "frames_written": self.frames_written,
            "commands_accepted": self.commands_accepted,
            "writes_refused": self.writes_refused,
            "refused_connections": self._tcp.refused_connections if self._tcp else 0,
        }

    # ------------------------------------------------------------------ server thread
    def _thread_main(self) -> None:
        try:
            asyncio.run(self._main())
        except Exception as err:  # noqa: BLE001 - reported through start() or the log
            if not self._started.is_set():
                self._start_error = str(err) or type(err).__name__
                self._started.set()
            else:
                log.exception("modbus: server thread failed")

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

    async def _main(self) -> None:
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
                    raise OutputError(
                        f"cannot listen on {host}:{port} (modbus.tcp): address in use or "
                        "not available"
                    ) from None
                sock = self._tcp.transport.sockets[0]  # type: ignore[union-attr]
                self.tcp_address = sock.getsockname()[:2]
                log.info("modbus: TCP on %s:%d unit %d", *self.tcp_address, self.cfg.unit_id)
            if self.cfg.rtu.enabled:
                await self._open_rtu(device, first=True)
            await self._write_frame(None)
            await self._write_initial_holding()
            self._started.set()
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
            if first:
                log.warning("modbus: cannot open %s (modbus.rtu); retrying every %.0f s",
                            rtu.port, _RTU_REOPEN_S)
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
        while not self._stop_event.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), timeout=_WATCH_PERIOD_S)
            if self._stop_event.is_set():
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
            if self._commands is None or not self._commands.submit(command):
                log.warning("modbus: command queue full; %s refused (busy)", command)
                return ExcCodes.DEVICE_BUSY
            log.info("modbus: command %s", command)
        if any(f.name == "cmd_code" for f in touched):
            self.commands_accepted = (self.commands_accepted + 1) & 0xFFFF
            self.last_command = code
            await self._write_command_status()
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
