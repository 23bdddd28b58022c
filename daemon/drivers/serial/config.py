"""``[serial]``: the telegram stream's configuration."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from daemon.config import Section


class SerialStreamConfig(Section):
    """``[serial]``: the telegram stream."""

    enabled: bool = False
    port: str = Field("/dev/ttyUSB1", min_length=1)
    baudrate: int = Field(115200, gt=0)
    format: Literal["binary", "ascii"] = "binary"
    queue_size: int = Field(8, ge=1, le=1024, description="telegrams waiting; more are dropped")
    write_timeout_s: float = Field(0.5, gt=0)
    reopen_interval_s: float = Field(1.0, gt=0, description="retry period while the port is gone")
