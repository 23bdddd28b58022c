"""``[modbus]``: the configuration models of the Modbus output (TCP and/or RTU)."""

from __future__ import annotations

import ipaddress
from typing import Literal

from pydantic import Field, model_validator

from daemon.config import Section


class ModbusTcpConfig(Section):
    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = Field(5020, ge=0, le=65535, description="0: any free port")
    idle_timeout_s: float = Field(
        60.0, gt=0, description="a connection without a request for this long is closed"
    )
    max_connections: int = Field(
        32, ge=1, le=1000, description="clients served at once; further ones are refused at once"
    )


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
