"""The serial feature stream: one telegram per published FeatureVector on a serial port.

- ``telegram``: the two formats (binary with a CRC, NMEA-style ASCII), their encoding, decoding
  and the reader's resynchronisation (the servo velocity with its own VALID bit rides at the
  end of each telegram); the layout is in docs/serial.md;
- ``config``: the ``[serial]`` configuration model;
- ``output``: ``SerialOutput``, the daemon side (a bounded queue, the child process);
- ``writer``: the writer in its child process (the port, the queue, the expiry on its own
  clock, so a frozen daemon still has its last valid telegram followed by a not-valid one).
"""

from __future__ import annotations

from daemon.drivers.serial.config import SerialStreamConfig
from daemon.drivers.serial.output import SerialOutput
from daemon.drivers.serial.telegram import (
    ASCII_TALKER,
    FORMAT_VERSION,
    MAX_TELEGRAM_TARGETS,
    SERVO_ACTIVE,
    SERVO_LIMITED,
    SERVO_VALID,
    SYNC,
    TARGET_DESIRED_SET,
    TARGET_VALID,
    TargetRecord,
    Telegram,
    TelegramError,
    crc16,
    decode_ascii,
    decode_binary,
    encode_ascii,
    encode_binary,
    nmea_checksum,
    read_binary,
    telegram_from,
)
from daemon.registry import OutputContext, OutputDriver

__all__ = [
    "ASCII_TALKER", "DRIVER", "FORMAT_VERSION", "MAX_TELEGRAM_TARGETS", "SERVO_ACTIVE",
    "SERVO_LIMITED", "SERVO_VALID", "SYNC",
    "TARGET_DESIRED_SET", "TARGET_VALID", "SerialOutput", "SerialStreamConfig", "TargetRecord",
    "Telegram", "TelegramError", "crc16", "decode_ascii", "decode_binary", "encode_ascii",
    "encode_binary", "nmea_checksum", "read_binary", "telegram_from",
]


def _build(cfg: SerialStreamConfig, ctx: OutputContext) -> SerialOutput | None:
    return SerialOutput(cfg) if cfg.enabled else None


DRIVER = OutputDriver("serial", SerialStreamConfig, _build, order=20)
