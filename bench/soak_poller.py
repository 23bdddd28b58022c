"""The soak's PLC: ``python -m bench.soak_poller PORT OUT`` polls the status block every 5 ms.

A process of its own (a PLC is another machine: nothing the daemon does may slow it), one
pymodbus TCP client reading the input registers from ``config_checksum`` to ``t0_flags`` (and the
age register where the map has one) in one request, until SIGTERM. Each poll is one binary
record in OUT (``SAMPLE`` below): the client's monotonic time before the request and after the
answer, whether it succeeded, and the fields needed to tell the age of what was served. The
monotonic clock is the machine's (CLOCK_MONOTONIC), the same one the daemon stamps
``capture_time_ms`` with, so ``age = now - capture_time_ms`` holds across the two processes.

The answer's arrival is stamped by the kernel too (``SO_TIMESTAMPNS`` on the client's socket,
read with ``recvmsg``): on loopback that is when the server wrote it, before the client's own
scheduling delay (the time this process takes to be woken and decode it on a loaded core). The
age at that stamp is the age of what the server answered, the client's scheduling apart; the
age register (``data_age_ms``) is the age at the server's read.
"""

from __future__ import annotations

import contextlib
import signal
import socket
import struct
import sys
import time
from pathlib import Path

#: t_req_s, t_resp_s, ok, status_flags, capture_time_ms, frame_seq, t0_flags, checksum, age_ms,
#: t_arrived_s (the kernel's receive stamp of the answer on the monotonic clock; 0: none)
SAMPLE = struct.Struct("<ddBHIIHIid")
PERIOD_S = 0.005
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux: 35 (SO_TIMESTAMPNS_OLD)
_STAMP = struct.Struct("qq")


class StampedSocket:
    """The client's socket, read with ``recvmsg``: ``stamp_rt`` is the kernel's receive time
    (CLOCK_REALTIME) of the newest data read. Everything else is the socket's own."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock
        self.stamp_rt = 0.0
        with contextlib.suppress(OSError):  # no stamps: the samples say 0
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)

    def recv(self, size: int, flags: int = 0) -> bytes:
        data, anc, _flags, _addr = self._sock.recvmsg(size, socket.CMSG_SPACE(_STAMP.size),
                                                      flags)
        for level, kind, raw in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(raw) >= 16:
                sec, ns = _STAMP.unpack_from(raw)
                self.stamp_rt = sec + ns * 1e-9
        return data

    def __getattr__(self, name: str):  # noqa: ANN204 - the socket's own attributes
        return getattr(self._sock, name)


def arrived_s(sock: object) -> float:
    """The kernel's receive stamp of the last answer, on the monotonic clock (0: none)."""
    stamp = getattr(sock, "stamp_rt", 0.0)
    if not stamp:
        return 0.0
    return stamp - (time.time() - time.monotonic())


def age_field() -> object | None:
    """The age register's field (an input register named ``..._age_ms`` or ``age_ms``,
    computed by the server at the read), if this version of the register map has one."""
    import re

    from daemon import registers as rm

    for f in rm.FIELDS:
        if (str(f.table) == "input" and f.unit == "ms" and not re.match(r"t\d+_", f.name)
                and re.search(r"(^|_)age(_|$)", f.name)):
            return f
    return None


def poll(port: int, out: Path, period_s: float = PERIOD_S) -> None:
    import logging

    from pymodbus.client import ModbusTcpClient

    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # failed polls are samples

    from daemon import registers as rm

    f = rm.BY_NAME
    wanted = [f["config_checksum"], f["status_flags"], f["capture_time_ms"], f["frame_seq"],
              f["t0_flags"]]
    age = age_field()
    if age is not None and abs(age.address - f["config_checksum"].address) < 100:
        wanted.append(age)
    else:
        age = None
    start = min(w.address for w in wanted)
    count = max(w.end for w in wanted) - start
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("now", True))
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=0.5, retries=0)
    nxt = time.monotonic()
    with open(out, "wb", buffering=1 << 16) as fh:
        while not stop["now"]:
            t_req = time.monotonic()
            rec = (t_req, t_req, 0, 0, 0, 0, 0, 0, -1, 0.0)
            try:
                if not client.connected:
                    client.connect()
                if client.socket is not None and not isinstance(client.socket, StampedSocket):
                    client.socket = StampedSocket(client.socket)  # type: ignore[assignment]
                client.socket.stamp_rt = 0.0  # type: ignore[union-attr]
                r = client.read_input_registers(start, count=count)
                t_resp = time.monotonic()
                t_arr = arrived_s(client.socket)
                if not r.isError():
                    regs = r.registers
                    rec = (t_req, t_resp, 1,
                           rm.decode_field(f["status_flags"], regs, start),
                           rm.decode_field(f["capture_time_ms"], regs, start),
                           rm.decode_field(f["frame_seq"], regs, start),
                           rm.decode_field(f["t0_flags"], regs, start),
                           rm.decode_field(f["config_checksum"], regs, start),
                           int(rm.decode_field(age, regs, start)) if age is not None else -1,
                           t_arr)
                else:
                    rec = (t_req, t_resp, 0, 0, 0, 0, 0, 0, -1, t_arr)
            except Exception:  # noqa: BLE001 - a refused or dropped connection is a sample too
                client.close()
                rec = (t_req, time.monotonic(), 0, 0, 0, 0, 0, 0, -1, 0.0)
            fh.write(SAMPLE.pack(*rec))
            nxt += period_s
            wait_s = nxt - time.monotonic()
            if wait_s > 0:
                time.sleep(wait_s)
            else:
                nxt = time.monotonic()
    client.close()


def read_samples(path: Path) -> list[tuple]:
    data = path.read_bytes()
    n = len(data) // SAMPLE.size
    return [SAMPLE.unpack_from(data, i * SAMPLE.size) for i in range(n)]


if __name__ == "__main__":
    poll(int(sys.argv[1]), Path(sys.argv[2]))
