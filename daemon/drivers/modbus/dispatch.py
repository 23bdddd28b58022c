"""What the server answers to one request PDU, the same over TCP and RTU.

In the order checked: a unit id that is not ours (TCP: 0B, we are no gateway; RTU: silence,
another device on the line); a function code not served (01); a body that does not fit its
function code (03); then the meaning, from ``daemon.registers``: ``check_read`` (count, 03),
the addresses served (02), ``decide_write`` for holding registers and ``bits.decide_coil_write``
for coils (refusal, or the command a write carries), the command queue (06 when full).

Every read first lets the server apply the expiry on its own clock (``Host.before_read``) and
then copies what it returns from the store without yielding to the event loop, so it is one
frame; ``data_age_ms`` is the age at that read; discrete inputs come from the same block.
"""

from __future__ import annotations

import time
from collections import Counter
from typing import Any, Protocol

from daemon import commands as cmds
from daemon import registers as rm
from daemon.drivers.modbus import wire
from daemon.drivers.modbus.config import ModbusConfig
from daemon.drivers.modbus.logfilter import RateLimit
from daemon.drivers.modbus.store import Store
from daemon.drivers.modbus.wire import Fc, Request
from daemon.features import FeatureVector
from daemon.registers import bits

SERVED_FUNCTION_CODES = frozenset(rm.SUPPORTED_FUNCTION_CODES) | frozenset(bits.BIT_FUNCTION_CODES)
_AGE_ADDRESS = rm.BY_NAME["data_age_ms"].address


class Host(Protocol):
    """What the dispatcher needs of the server."""

    cfg: ModbusConfig
    profiles: dict[int, str]
    store: Store

    def before_read(self) -> FeatureVector | None: ...
    async def submit(self, command: cmds.Command) -> int | None: ...
    def command_counted(self, code: int, cmd_id: int | None, ticket: int | None) -> None: ...


class Dispatcher:
    def __init__(self, host: Host, limit: RateLimit) -> None:
        self.host = host
        self.limit = limit
        self.requests = 0
        self.writes_refused = 0
        #: answers by kind: "ok", an exception code ("01", "02", ...), "silent" (RTU, not ours)
        self.answers: Counter[str] = Counter()

    async def answer(self, unit: int, pdu: bytes, rtu: bool) -> bytes | None:
        """The reply PDU, or None for no reply (RTU: not for this unit)."""
        self.requests += 1
        reply = await self._answer(unit, pdu, rtu)
        if reply is None:
            self.answers["silent"] += 1
        else:
            self.answers["ok" if reply[0] < 0x80 else f"{reply[1]:02X}"] += 1
        return reply

    async def _answer(self, unit: int, pdu: bytes, rtu: bool) -> bytes | None:
        uid = self.host.cfg.unit_id
        fc = pdu[0] if pdu else 0
        if uid != 0 and unit != uid:
            return None if rtu else wire.exception_reply(fc, wire.GATEWAY_NO_RESPONSE)
        if fc not in SERVED_FUNCTION_CODES:
            return wire.exception_reply(fc, wire.ILLEGAL_FUNCTION)
        req = wire.decode_request(pdu)
        if req.malformed:
            return wire.exception_reply(fc, wire.ILLEGAL_VALUE)
        if fc in (Fc.READ_HOLDING, Fc.READ_INPUT):
            return self._read_registers(req)
        if fc in (Fc.READ_COILS, Fc.READ_DISCRETE_INPUTS):
            return self._read_bits(req)
        if fc in (Fc.WRITE_COIL, Fc.WRITE_COILS):
            decision = bits.decide_coil_write(req.address, req.values,
                                              read_only=self.host.cfg.read_only)
            return await self._apply(req, decision, store=False)
        return await self._write_registers(req)

    # ------------------------------------------------------------------ reads
    def _read_registers(self, req: Request) -> bytes:
        refusal = rm.check_read(req.count)
        if refusal is not None:
            return wire.exception_reply(req.function, int(refusal))
        shown = self.host.before_read()
        store = self.host.store
        if req.function == Fc.READ_INPUT:
            regs = store.read_input(req.address, req.count)
        else:
            regs = store.read_holding(req.address, req.count)
        if regs is None:
            return wire.exception_reply(req.function, wire.ILLEGAL_ADDRESS)
        if req.address <= _AGE_ADDRESS < req.address + req.count:
            regs[_AGE_ADDRESS - req.address] = rm.data_age_ms(shown, time.monotonic())
        return wire.registers_reply(req.function, regs)

    def _read_bits(self, req: Request) -> bytes:
        di = req.function == Fc.READ_DISCRETE_INPUTS
        size = bits.DISCRETE_INPUT_COUNT if di else bits.COIL_COUNT
        refusal = bits.check_bit_read(req.address, req.count, size)
        if refusal is not None:
            return wire.exception_reply(req.function, int(refusal))
        if not di:  # coils are triggers: they read back OFF
            return wire.bits_reply(req.function, [False] * req.count)
        self.host.before_read()
        values = bits.discrete_inputs(self.host.store.block)
        return wire.bits_reply(req.function, values[req.address : req.address + req.count])

    # ------------------------------------------------------------------ writes
    async def _write_registers(self, req: Request) -> bytes:
        host = self.host
        decision = rm.decide_write(
            req.function, req.address, list(req.values), host.store.holding.__getitem__,
            word_order=host.cfg.word_order, read_only=host.cfg.read_only,
            profiles=host.profiles,
        )
        return await self._apply(req, decision, store=True)

    async def _apply(self, req: Request, decision: rm.WriteDecision, store: bool) -> bytes:
        """Refuse, or submit the command (06 when the queue is full), store, acknowledge."""
        if decision.refusal is not None:
            self.writes_refused += 1
            return wire.exception_reply(req.function, int(decision.refusal))
        command = decision.command
        ticket = None
        if command is not None:
            ticket = await self.host.submit(command)
            if ticket is None:
                self.writes_refused += 1
                self.limit.warning("busy", "modbus: command queue full; %s refused (busy)",
                                   command)
                return wire.exception_reply(req.function, wire.DEVICE_BUSY)
            self.limit.info("command", "modbus: command %s", command)
        if store:
            self.host.store.write_holding(req.address, req.values)
        if decision.command_code is not None:
            self.host.command_counted(decision.command_code, decision.command_id, ticket)
        return wire.write_reply(req)

    def stats(self) -> dict[str, Any]:
        return {"requests": self.requests, "writes_refused": self.writes_refused,
                "answers": dict(self.answers)}
