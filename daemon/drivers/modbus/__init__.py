"""The Modbus TCP / RTU output driver, along pymodbus's own lines.

- ``output``: ``ModbusOutput``, the daemon side (a latest-wins slot, the child process);
- ``server``: the pymodbus server in its child process (data store, writer, stale rewrite);
- ``pdu``: the PDU shims (refused function codes, lenient reads);
- ``access``: the client allow-list; ``logfilter``: what of pymodbus's logging goes out.

The registers themselves, their encoding and what a read or write means, are data and pure
functions in ``daemon.registers``; the child-process plumbing is ``daemon.childproc``.
"""

from daemon.drivers.modbus.access import parse_allow, peer_allowed
from daemon.drivers.modbus.output import ModbusOutput

__all__ = ["ModbusOutput", "parse_allow", "peer_allowed"]
