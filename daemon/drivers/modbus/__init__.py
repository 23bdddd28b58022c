"""The Modbus TCP / RTU output driver (pymodbus 3.16 in a child process of its own)."""

from daemon.drivers.modbus.server import ModbusOutput, parse_allow, peer_allowed

__all__ = ["ModbusOutput", "parse_allow", "peer_allowed"]
