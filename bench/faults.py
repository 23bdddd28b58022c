"""The soak's faults: a seeded schedule of episodes and the injectors that carry them out.

Every episode is one fault kind, alone (the next starts after a recovery gap), so whatever the
poller and the feature log show inside an episode's window is that fault's doing:

- ``stall``  the phantom delivers nothing for 0.1-3 s (reads time out; ``bench.soak_daemon``);
- ``hang``   one read of the phantom blocks for 0.1-3 s (the capture thread stuck in ``read``);
- ``freeze`` SIGSTOP bursts of the daemon's main process, 0.05-1.5 s each (the Modbus child,
  a process of its own, runs on);
- ``acquire`` releases and seeds of target 0 every ~1.2 s (the last a seed) over the Modbus
  command registers and the page's ``POST /api/acquire`` / ``/api/release`` (the seed is the
  phantom's truth);
- ``reload_good`` a valid file that changes one section (Modbus, page, feature log or
  tracking) then SIGHUP; ``reload_bad`` a broken file (syntax, an invalid value, an empty
  file) then SIGHUP, the good file written back afterwards (without a signal);
- ``disk_full`` the feature log's tmpfs filled to the last byte for 2-5 s, then emptied;
- ``flood``  8 Modbus clients reading the whole block back to back for 2-5 s;
- ``viewer`` one page viewer on ``/stream.mjpg`` for 2-5 s.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import socket
import struct
import threading
import time
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

KINDS = ("stall", "hang", "freeze", "acquire", "reload_good", "reload_bad", "disk_full",
         "flood", "viewer")
#: after an episode, this long still counts as its doing (recovery); the next one starts later
RECOVERY_S = 1.0
WARMUP_S = 8.0
TAIL_S = 6.0
GOOD_RELOADS = ("modbus", "http", "feature_log", "tracking")
BAD_RELOADS = ("syntax", "invalid", "empty")


@dataclass
class Episode:
    """One fault: planned offset from the soak's start, parameters, and what really happened."""

    kind: str
    at_s: float
    duration_s: float
    params: dict = field(default_factory=dict)
    t_start: float = 0.0  # monotonic, when it began
    t_end: float = 0.0  # monotonic, when it ended
    actions: list[tuple[float, str, str]] = field(default_factory=list)  # (t, what, outcome)

    def describe(self) -> str:
        p = ", ".join(f"{k}={v}" for k, v in self.params.items())
        return f"{self.at_s:8.2f} s  {self.kind:<11} {self.duration_s:5.2f} s  {p}"


def _params(kind: str, rng: random.Random) -> tuple[float, dict]:
    """(duration, parameters) of one episode of ``kind``."""
    if kind in ("stall", "hang"):
        d = round(rng.uniform(0.1, 3.0), 2)
        return d, {"seconds": d}
    if kind == "freeze":
        bursts = [round(rng.uniform(0.05, 1.5), 3) for _ in range(rng.randint(1, 3))]
        return sum(bursts) + 0.5 * (len(bursts) - 1), {"bursts": bursts}
    if kind == "acquire":
        # ends with an acquisition: the faults after it find a target tracked
        steps = [rng.choice(("modbus", "page")) + ":" + what
                 for what in ("release", "acquire", "release", "acquire")]
        return 1.2 * len(steps), {"steps": steps}
    if kind == "reload_good":
        return 2.0, {"section": rng.choice(GOOD_RELOADS)}
    if kind == "reload_bad":
        return 2.0, {"file": rng.choice(BAD_RELOADS)}
    d = round(rng.uniform(2.0, 5.0), 2)
    return d, {"seconds": d}


def make_schedule(duration_s: float, seed: int, kinds: tuple[str, ...] = KINDS) -> list[Episode]:
    """Episodes over ``duration_s``: every kind once in a shuffled round, round after round."""
    rng = random.Random(seed)
    out: list[Episode] = []
    t = WARMUP_S
    order: list[str] = []
    while True:
        if not order:
            order = list(kinds)
            rng.shuffle(order)
        kind = order.pop(0)
        d, params = _params(kind, rng)
        if t + d + RECOVERY_S > duration_s - TAIL_S:
            return out
        out.append(Episode(kind, round(t, 2), round(d, 2), params))
        t += d + RECOVERY_S + rng.uniform(0.2, 0.8)


# --------------------------------------------------------------------------- injectors
def freeze(pid: int, seconds: float) -> None:
    """SIGSTOP the process for ``seconds`` (SIGCONT whatever happens)."""
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def gate_send(path: str, what: str, seconds: float) -> None:
    """Tell the daemon's stall hook (``bench.soak_daemon``) to stall or hang its reads."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.sendto(f"{what} {seconds}".encode(), path)


class ModbusCommands:
    """Commands and checksum reads over Modbus TCP (reconnecting after a restart)."""

    def __init__(self, port: int) -> None:
        self.port = port
        self._client = None

    def _c(self):  # noqa: ANN202
        from pymodbus.client import ModbusTcpClient

        if self._client is None:
            self._client = ModbusTcpClient("127.0.0.1", port=self.port, timeout=1.0, retries=0)
        if not self._client.connected:
            self._client.connect()
        return self._client

    def _call(self, fn: Callable) -> object:
        for attempt in range(2):
            try:
                return fn(self._c())
            except Exception:  # noqa: BLE001 - a restarted server: reconnect once
                if self._client is not None:
                    self._client.close()
                if attempt:
                    raise
        return None

    def acquire(self, x_px: float, y_px: float, target: int = 0) -> str:
        hi_lo = struct.unpack(">4H", struct.pack(">2f", x_px, y_px))
        r = self._call(lambda c: c.write_registers(1000, [1, target, *hi_lo]))
        return "error" if r.isError() else "ok"

    def release(self, target: int = 0) -> str:
        r = self._call(lambda c: c.write_registers(1000, [3, target]))
        return "error" if r.isError() else "ok"

    def checksum(self) -> int | None:
        try:
            r = self._call(lambda c: c.read_input_registers(10, count=2))
        except Exception:  # noqa: BLE001
            return None
        return None if r.isError() else (r.registers[0] << 16) | r.registers[1]

    def close(self) -> None:
        if self._client is not None:
            self._client.close()


def page_post(port: int, path: str, body: dict) -> str:
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}{path}", data=json.dumps(body).encode(), method="POST",
        headers={"Content-Type": "application/json"},
    )
    try:
        with urllib.request.urlopen(req, timeout=2.0) as r:
            return str(r.status)
    except urllib.error.HTTPError as err:
        return str(err.code)
    except OSError as err:
        return f"error {err}"


def page_get(port: int, path: str, timeout_s: float = 2.0) -> bytes | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=timeout_s) as r:
            return r.read()
    except OSError:
        return None


class DiskFiller:
    """The feature log's own tmpfs, filled to the last byte and emptied on demand."""

    def __init__(self, mountpoint: Path, size_mb: int = 8) -> None:
        self.mountpoint = mountpoint
        self.size_mb = size_mb
        self.mounted = False
        self.why_not = ""

    def mount(self) -> bool:
        import subprocess

        self.mountpoint.mkdir(parents=True, exist_ok=True)
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={self.size_mb}m", "tmpfs",
                            str(self.mountpoint)], capture_output=True, text=True)
        self.mounted = r.returncode == 0
        self.why_not = "" if self.mounted else (r.stderr.strip() or f"mount exit {r.returncode}")
        return self.mounted

    def fill(self) -> int:
        """Write zeros until the file system is full; the bytes written."""
        n = 0
        chunk = b"\0" * 65536
        with open(self.mountpoint / "filler", "wb", buffering=0) as fh:
            with contextlib.suppress(OSError):
                while True:
                    n += fh.write(chunk)
            with contextlib.suppress(OSError):
                while True:  # the last partial block
                    if not fh.write(b"\0" * 512):
                        break
                    n += 512
        return n

    def empty(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.mountpoint / "filler")

    def unmount(self) -> None:
        import subprocess

        if self.mounted:
            subprocess.run(["umount", "-l", str(self.mountpoint)], capture_output=True)
            self.mounted = False


class Flood(threading.Thread):
    """``clients`` Modbus clients reading the whole read block back to back until ``stop``."""

    def __init__(self, port: int, clients: int = 8) -> None:
        super().__init__(daemon=True)
        self.port, self.clients = port, clients
        self.halt = threading.Event()
        self.requests = 0
        self.failed = 0

    def _one(self) -> None:
        from pymodbus.client import ModbusTcpClient

        c = ModbusTcpClient("127.0.0.1", port=self.port, timeout=1.0, retries=0)
        while not self.halt.is_set():
            try:
                if not c.connected and not c.connect():
                    self.failed += 1
                    self.halt.wait(0.05)
                    continue
                r1 = c.read_input_registers(16, count=104)
                r2 = c.read_input_registers(120, count=80)
                self.requests += 2
                self.failed += int(r1.isError()) + int(r2.isError())
            except Exception:  # noqa: BLE001 - counted
                self.failed += 1
                c.close()
        c.close()

    def run(self) -> None:
        threads = [threading.Thread(target=self._one, daemon=True) for _ in range(self.clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()


class Viewer(threading.Thread):
    """One browser on the page's MJPEG stream until ``halt``."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.halt = threading.Event()
        self.bytes = 0
        self.error = ""

    def run(self) -> None:
        try:
            with socket.create_connection(("127.0.0.1", self.port), timeout=2.0) as s:
                s.sendall(b"GET /stream.mjpg HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
                while not self.halt.is_set():
                    data = s.recv(65536)
                    if not data:
                        self.error = "stream closed"
                        return
                    self.bytes += len(data)
        except OSError as err:
            self.error = str(err)
