"""Modbus TCP over asyncio: the listener and its connections (framing in ``framing.py``).

- accept: our own loop over ``loop.sock_accept``, so an accept that fails (out of descriptors,
  out of buffers) is one rate-limited line and a back-off (50 ms doubling to 1 s), never a
  spinning loop of tracebacks;
- a peer outside ``modbus.allow``, or beyond ``modbus.tcp.max_connections`` open connections,
  is closed at once, without reading a byte;
- a connection reads what the wire brings and answers every complete request, in order, the
  answers to one segment written together; a lying MBAP header (``FramingError``) closes that
  connection only, after answering the requests before it;
- a connection without a complete request for ``modbus.tcp.idle_timeout_s`` is closed (also a
  half-open one whose peer vanished, and one that stops reading its answers);
- every line a peer can cause goes through the ``RateLimit``.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import socket
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

from daemon.drivers.modbus.access import Network, peer_allowed
from daemon.drivers.modbus.config import ModbusTcpConfig
from daemon.drivers.modbus.framing import MbapFramer, mbap
from daemon.drivers.modbus.logfilter import RateLimit

Answer = Callable[[int, bytes], Awaitable[bytes | None]]

_READ_CHUNK = 16384  #: bounds the answers one read can queue (~350 kB)
_BACKOFF_FIRST_S = 0.05
_BACKOFF_MAX_S = 1.0
_CAP_ROUNDS = 10


class TcpServer:
    """The listening socket and its connections; ``answer(unit, pdu)`` gives a reply PDU."""

    def __init__(self, cfg: ModbusTcpConfig, allow: Sequence[Network], answer: Answer,
                 limit: RateLimit) -> None:
        self.cfg = cfg
        self.allow = list(allow)
        self.answer = answer
        self.limit = limit
        self.address: tuple[str, int] | None = None
        self._sock: socket.socket | None = None
        self._accepting: asyncio.Task[None] | None = None
        self._conns: set[asyncio.Task[None]] = set()
        self.counts: dict[str, int] = dict.fromkeys(
            ("connections", "refused_connections", "over_cap", "idle_closed", "header_errors",
             "accept_errors", "peer_errors"), 0)

    async def start(self) -> tuple[str, int]:
        """Listen (raises OSError when the address cannot be had) and start accepting."""
        host, port = self.cfg.host, self.cfg.port
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((host, port))
            sock.listen(128)
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self.address = sock.getsockname()[:2]
        self._accepting = asyncio.get_running_loop().create_task(self._accept_loop())
        return self.address

    @property
    def open_connections(self) -> int:
        return len(self._conns)

    async def close(self) -> None:
        tasks = [t for t in (self._accepting, *self._conns) if t is not None]
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(BaseException):
                await t
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    # ------------------------------------------------------------------ accepting
    async def _accept_loop(self) -> None:
        loop = asyncio.get_running_loop()
        assert self._sock is not None
        backoff_s = _BACKOFF_FIRST_S
        while True:
            try:
                conn, peer = await loop.sock_accept(self._sock)
            except OSError as err:
                self.counts["accept_errors"] += 1
                if err.errno in (errno.ECONNABORTED, errno.EPROTO):
                    continue  # the peer gave up before we accepted: nothing to back off from
                self.limit.warning("accept", "modbus: accepting a connection failed (%s); "
                                   "retrying in %.2f s", err.strerror or err, backoff_s)
                await asyncio.sleep(backoff_s)
                backoff_s = min(2 * backoff_s, _BACKOFF_MAX_S)
                continue
            backoff_s = _BACKOFF_FIRST_S
            # an accept that succeeds at once does not yield: without this, a storm of
            # connections would starve the connections already open; at the cap, a few loop
            # rounds let a connection whose peer just closed it go first (a PLC reconnecting)
            for _ in range(1 if len(self._conns) < self.cfg.max_connections else _CAP_ROUNDS):
                await asyncio.sleep(0)
                if len(self._conns) < self.cfg.max_connections:
                    break
            self._admit(conn, str(peer[0]) if peer else "")

    def _admit(self, conn: socket.socket, host: str) -> None:
        if not peer_allowed(host, self.allow):
            self.counts["refused_connections"] += 1
            self.limit.warning("refused", "modbus: connection from %s refused (not in "
                               "modbus.allow)", host)
            _drop(conn)
            return
        if len(self._conns) >= self.cfg.max_connections:
            self.counts["over_cap"] += 1
            self.limit.warning("cap", "modbus: connection from %s refused: %d connections "
                               "open (modbus.tcp.max_connections)", host, len(self._conns))
            _drop(conn)
            return
        self.counts["connections"] += 1
        task = asyncio.get_running_loop().create_task(self._serve(conn, host))
        self._conns.add(task)
        task.add_done_callback(self._conns.discard)

    # ------------------------------------------------------------------ one connection
    async def _serve(self, conn: socket.socket, host: str) -> None:
        conn.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            reader, writer = await asyncio.open_connection(sock=conn, limit=_READ_CHUNK)
        except OSError:
            conn.close()
            return
        try:
            await self._exchange(reader, writer, host)
        except (OSError, asyncio.IncompleteReadError) as err:
            self.counts["peer_errors"] += 1
            self.limit.info("peer", "modbus: connection from %s ended: %s", host,
                            type(err).__name__)
        except Exception as err:  # noqa: BLE001 - one line, the other connections go on
            self.counts["peer_errors"] += 1
            self.limit.warning("internal", "modbus: connection from %s failed: %s: %s", host,
                               type(err).__name__, err)
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 1.0)

    async def _exchange(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                        host: str) -> None:
        framer = MbapFramer()
        idle_s = self.cfg.idle_timeout_s
        loop = asyncio.get_running_loop()
        last_request_s = loop.time()
        while True:
            try:
                async with asyncio.timeout_at(last_request_s + idle_s):
                    data = await reader.read(_READ_CHUNK)
            except TimeoutError:
                self.counts["idle_closed"] += 1
                self.limit.info("idle", "modbus: connection from %s closed: no request for "
                                "%.0f s (modbus.tcp.idle_timeout_s)", host, idle_s)
                return
            if not data:
                return
            adus, error = framer.feed(data)
            if adus:
                last_request_s = loop.time()
                for adu in adus:
                    pdu = await self.answer(adu.unit, adu.pdu)
                    if pdu is not None:
                        # each answer leaves as soon as it is made, with no await between
                        # its read and its write: a read is never held back behind a later
                        # request of the same segment (a command awaits the daemon's reply)
                        writer.write(mbap(type(adu)(adu.transaction, adu.unit, pdu)))
                async with asyncio.timeout_at(last_request_s + idle_s):
                    await writer.drain()  # a peer that does not read: closed when idle
            if error is not None:
                self.counts["header_errors"] += 1
                self.limit.warning("header", "modbus: connection from %s closed: MBAP header "
                                   "with %s", host, error)
                return

    def stats(self) -> dict[str, Any]:
        return {**self.counts, "open_connections": len(self._conns)}


def _drop(conn: socket.socket) -> None:
    """Close at once, without reading a byte (a FIN: the peer's first send still succeeds, its
    read sees the end, as a PLC's driver expects of a refusing server)."""
    with contextlib.suppress(OSError):
        conn.shutdown(socket.SHUT_RDWR)
    conn.close()
