"""The Modbus TCP / RTU output driver: our own framing over asyncio, no protocol library.

- ``config``: the ``[modbus]`` configuration models;
- ``output``: ``ModbusOutput``, the daemon side (a latest-wins slot, the child process);
- ``server``: the server in its child process (the writer of the block, expiry, stale rewrite);
- ``tcp``: the listener and its connections (connection cap, idle timeout, accept back-off);
- ``rtu``: the serial line (pyserial, non-blocking);
- ``framing``: MBAP and RTU framing (pure); ``wire``: the PDUs of the codes served (pure);
- ``dispatch``: what a request is answered; ``store``: the block and the holding registers;
- ``access``: the client allow-list; ``logfilter``: rate-limited lines a peer can cause;
- ``pdu``: pymodbus PDU shims of the former server (no longer used by the server).

The registers themselves, their encoding and what a read or write means, are data and pure
functions in ``daemon.registers`` (the bit map in ``daemon.registers.bits``); the
child-process plumbing is ``daemon.childproc``.
"""

from __future__ import annotations

from daemon.drivers.modbus.access import parse_allow, peer_allowed
from daemon.drivers.modbus.config import ModbusConfig, ModbusRtuConfig, ModbusTcpConfig
from daemon.drivers.modbus.output import ModbusOutput
from daemon.registry import OutputContext, OutputDriver

__all__ = [
    "DRIVER",
    "ModbusConfig",
    "ModbusOutput",
    "ModbusRtuConfig",
    "ModbusTcpConfig",
    "parse_allow",
    "peer_allowed",
]


def _build(cfg: ModbusConfig, ctx: OutputContext) -> ModbusOutput | None:
    if not (cfg.tcp.enabled or cfg.rtu.enabled):
        return None
    return ModbusOutput(cfg, ctx.identity)


DRIVER = OutputDriver("modbus", ModbusConfig, _build, order=10)
