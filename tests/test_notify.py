"""sd_notify over real AF_UNIX datagram sockets (path and abstract namespace)."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from daemon.notify import Notifier, socket_address, watchdog_interval_s


@pytest.fixture
def listener(tmp_path: Path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = tmp_path / "notify.sock"
    sock.bind(str(path))
    sock.settimeout(2.0)
    yield sock, str(path)
    sock.close()


def test_messages_arrive_as_one_datagram_each(listener) -> None:
    sock, path = listener
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("1 target tracking")
    assert sock.recv(4096) == b"READY=1\nSTATUS=1 target tracking"
    assert n.status("25.0 fps;\n latency 3 ms")
    assert sock.recv(4096) == b"STATUS=25.0 fps; latency 3 ms"  # one line, always
    assert n.watchdog() and sock.recv(4096) == b"WATCHDOG=1"
    assert n.reloading()
    msg = sock.recv(4096).decode().split("\n")
    assert msg[0] == "RELOADING=1" and msg[1].startswith("MONOTONIC_USEC=")
    assert int(msg[1].split("=")[1]) > 0
    assert n.stopping() and sock.recv(4096) == b"STOPPING=1"
    n.close()
    assert not n.watchdog()


def test_abstract_namespace_socket() -> None:
    name = f"sonotrack-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(2.0)
    try:
        assert socket_address("@" + name) == b"\0" + name.encode()
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert sock.recv(4096) == b"READY=1"
    finally:
        sock.close()


def test_without_notify_socket_nothing_is_sent() -> None:
    n = Notifier({})
    assert not n.enabled and not n.ready() and not n.watchdog()
    assert not Notifier({"NOTIFY_SOCKET": "relative/path"}).enabled


def test_nobody_listening_is_not_an_error(tmp_path: Path, caplog) -> None:
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert not n.watchdog() and not n.watchdog()
    assert n.dropped == 2
    assert len([r for r in caplog.records if "NOTIFY_SOCKET" in r.message]) == 1


@pytest.mark.timeout(10)
def test_a_full_receiver_queue_never_blocks_the_sender(listener) -> None:
    sock, path = listener  # never reads
    n = Notifier({"NOTIFY_SOCKET": path})
    results = [n.status("x" * 512) for _ in range(5000)]
    assert results[0] and not all(results)  # the queue filled, and send returned at once
    assert n.dropped == results.count(False)


def test_watchdog_interval_is_half_of_watchdog_usec() -> None:
    assert watchdog_interval_s({"WATCHDOG_USEC": "3000000"}) == 1.5
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "soon"}) is None
    env = {"WATCHDOG_USEC": "400000", "WATCHDOG_PID": "12345"}
    assert watchdog_interval_s(env, pid=12345) == 0.2
    assert watchdog_interval_s(env, pid=999) is None  # meant for another process
