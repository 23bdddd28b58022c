"""A small OpenIGTLink reader for the tests: header, CRC-64 check, TRANSFORM and STATUS bodies.

Written from the protocol's description (58-byte big-endian header: version, type, device,
timestamp, body size, CRC-64 ECMA-182 of the body), with pyigtl's CRC and message classes,
independent of the driver's own code.
"""

from __future__ import annotations

import socket
import struct
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyigtl
from pyigtl.messages import CRC64

HEADER = struct.Struct(">H12s20sIIQQ")


@dataclass
class Msg:
    type: str
    device: str
    timestamp: float
    body: bytes
    crc_ok: bool

    def status(self) -> tuple[int, int, str, str]:
        code, sub, name = struct.unpack(">Hq20s", self.body[:30])
        return code, sub, name.rstrip(b"\0").decode(), self.body[30:].rstrip(b"\0").decode()

    def polydata(self) -> tuple[np.ndarray, np.ndarray]:
        """(points N x 3, the lines' cell array) of a POLYDATA (pyigtl's unpack is broken)."""
        head = struct.unpack_from(">10I", self.body)
        n, size_lines = head[0], head[4]
        pts = np.frombuffer(self.body, ">f4", 3 * n, 40).reshape(n, 3)
        lines = np.frombuffer(self.body, ">u4", size_lines // 4, 40 + 12 * n + head[2])
        return pts, lines

    def matrix(self) -> np.ndarray:
        m = pyigtl.TransformMessage()
        m._unpack_content(self.body)
        return np.asarray(m.matrix)


class Reader:
    """A client on a real socket; ``read(n)`` parses whole messages as they come."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.sock = socket.create_connection((host, port), timeout=5.0)
        self.buf = b""

    def read_until(self, predicate: Any, timeout_s: float) -> list[Msg]:
        """Messages until one satisfies ``predicate`` (returned with it), within the bound."""
        got: list[Msg] = []
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for m in self._parse():
                got.append(m)
                if predicate(m):
                    return got
            self.sock.settimeout(max(end - time.monotonic(), 0.01))
            try:
                chunk = self.sock.recv(65536)
            except TimeoutError:
                break
            if not chunk:
                break
            self.buf += chunk
        raise AssertionError(f"no awaited message within {timeout_s} s; got "
                             f"{[(m.type, m.device) for m in got][-8:]}")

    def _parse(self) -> list[Msg]:
        out = []
        while len(self.buf) >= HEADER.size:
            _v, typ, dev, sec, frac, size, crc = HEADER.unpack_from(self.buf)
            if len(self.buf) < HEADER.size + size:
                break
            body = self.buf[HEADER.size:HEADER.size + size]
            self.buf = self.buf[HEADER.size + size:]
            out.append(Msg(typ.rstrip(b"\0").decode(), dev.rstrip(b"\0").decode(),
                           sec + frac / 2**32, body, CRC64(body) == crc))
        return out

    def close(self) -> None:
        self.sock.close()
