"""systemd ``Type=notify`` protocol, implemented directly (no library needed).

One AF_UNIX datagram per message to the socket named by ``$NOTIFY_SOCKET``; a leading ``@``
names the abstract namespace (replaced by a NUL byte). ``WATCHDOG_USEC`` (and, when set,
``WATCHDOG_PID`` matching this process) tells how often systemd wants ``WATCHDOG=1``.

Sending never blocks the real-time loop: the socket is non-blocking and a message that cannot
be queued at once is dropped and counted (systemd reads its socket promptly; a full queue means
nobody is listening, which is not the loop's problem).
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Mapping

log = logging.getLogger(__name__)


def socket_address(value: str) -> str | bytes:
    """The address to ``sendto`` for a ``$NOTIFY_SOCKET`` value (``@name`` = abstract)."""
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    return value


def watchdog_interval_s(
    env: Mapping[str, str] | None = None, pid: int | None = None
) -> float | None:
    """Seconds between ``WATCHDOG=1`` pings (half of ``WATCHDOG_USEC``), or None if not asked.

    ``WATCHDOG_PID``, when present, must name this process (else the request is for another).
    """
    env = os.environ if env is None else env
    raw = env.get("WATCHDOG_USEC", "")
    if not raw:
        return None
    try:
        usec = int(raw)
    except ValueError:
        log.warning("WATCHDOG_USEC = %r: not an integer; systemd watchdog disabled", raw)
        return None
    if usec <= 0:
        return None
    wpid = env.get("WATCHDOG_PID", "")
    if wpid:
        mine = os.getpid() if pid is None else pid
        if wpid.strip() != str(mine):
            return None
    return usec / 2e6


class Notifier:
    """Sends notify messages; a no-op when ``$NOTIFY_SOCKET`` is not set."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        self._address: str | bytes | None = None
        self._sock: socket.socket | None = None
        self.dropped = 0
        value = env.get("NOTIFY_SOCKET", "")
        if not value:
            return
        if not (value.startswith("/") or value.startswith("@")):
            log.warning("NOTIFY_SOCKET = %r: not an AF_UNIX path or @name; not notifying", value)
            return
        self._address = socket_address(value)
        try:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        except OSError as err:
            log.warning("NOTIFY_SOCKET: cannot create a datagram socket: %s", err)
            return
        sock.setblocking(False)
        self._sock = sock

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, *fields: str) -> bool:
        """Send ``KEY=value`` fields as one datagram; False if not enabled or not delivered."""
        if self._sock is None or self._address is None:
            return False
        payload = "\n".join(fields).encode("utf-8", "replace")
        try:
            self._sock.sendto(payload, self._address)
        except (BlockingIOError, InterruptedError):
            self.dropped += 1
            return False
        except OSError as err:
            self.dropped += 1
            if self.dropped == 1:
                log.warning("NOTIFY_SOCKET: cannot send to %r: %s", self._address, err)
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.send("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def reloading(self) -> bool:
        """Start of a reload; ``READY=1`` ends it (``MONOTONIC_USEC`` for Type=notify-reload)."""
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.send("RELOADING=1", f"MONOTONIC_USEC={usec}")

    def stopping(self) -> bool:
        return self.send("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    return " ".join(text.split())
