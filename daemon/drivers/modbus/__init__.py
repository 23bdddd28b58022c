"""The Modbus TCP / RTU output driver, along pymodbus's own lines.

- ``config``: the ``[modbus]`` configuration models;
- ``output``: ``ModbusOutput``, the daemon side (a latest-wins slot, the child process);
- ``server``: the pymodbus server in its child process (data store, writer, stale rewrite);
- ``pdu``: the PDU shims (refused function codes, lenient reads);
- ``access``: the client allow-list; ``logfilter``: what of pymodbus's logging goes out.

The registers themselves, their encoding and what a read or write means, are data and pure
functions in ``daemon.registers``; the child-process plumbing is ``daemon.childproc``.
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
