"""The child-process helper (daemon/childproc.py) with real child processes: start handshake,
messages both ways, log forwarding, start failures, restart after a death, stop, signal masks,
and a child that never outlives its daemon."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from daemon.childproc import ChildProcess, ChildSide, Message
from daemon.errors import OutputError

# real child processes (forkserver): integration
pytestmark = pytest.mark.integration

HERE = Path(__file__).resolve().parent


# --------------------------------------------------------------------------- child mains
def echo_main(side: ChildSide, greeting: str) -> None:
    """Answers ("echo", x) to ("ping", x), logs on ("say", text), stops on ("stop",)."""
    done = threading.Event()

    def on_message(msg: Message) -> None:
        if msg[0] == "ping":
            side.send(("echo", msg[1], os.getpid()))
        elif msg[0] == "say":
            logging.getLogger("test.child").warning("child says %s", msg[1])

    side.receive(on_message, done.set)
    side.started({"greeting": greeting, "pid": os.getpid(), "ppid": os.getppid()})
    done.wait()


def refusing_main(side: ChildSide, why: str) -> None:
    side.failed(why)


def silent_main(side: ChildSide) -> None:
    """Never says started."""
    threading.Event().wait(30)


def deaf_main(side: ChildSide) -> None:
    """Says started, then ignores the daemon (stop included)."""
    side.started(None)
    threading.Event().wait(30)


# --------------------------------------------------------------------------- helpers
def wait_until(cond: Callable[[], Any], timeout_s: float = 10.0) -> Any:
    """Poll ``cond`` until true or the bound passes (then its last value)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        value = cond()
        if value:
            return value
        time.sleep(0.01)
    return cond()


class Inbox:
    def __init__(self) -> None:
        self.messages: list[Message] = []
        self.started: list[Any] = []

    def on_message(self, msg: Message, reply: Callable[[Message], None]) -> None:
        self.messages.append(msg)

    def on_started(self, payload: Any) -> None:
        self.started.append(payload)


@contextmanager
def running(main: Callable[..., None], *args: Any, **kw: Any
            ) -> Iterator[tuple[ChildProcess, Inbox]]:
    inbox = Inbox()
    proc = ChildProcess("testchild", main, lambda: args, on_message=inbox.on_message,
                        on_started=inbox.on_started, **kw)
    proc.start()
    try:
        yield proc, inbox
    finally:
        proc.stop()


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:  # a zombie does not count
        return open(f"/proc/{pid}/stat").read().split()[2] == "Z"
    except OSError:
        return True


def _mask(pid: int, key: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1], 16)
    raise AssertionError(f"no {key} for {pid}")


def _bit(sig: signal.Signals) -> int:
    return 1 << (int(sig) - 1)


# --------------------------------------------------------------------------- tests
def test_start_handshake_and_messages_both_ways() -> None:
    with running(echo_main, "hello") as (proc, inbox):
        assert inbox.started[0]["greeting"] == "hello"
        assert proc.pid == inbox.started[0]["pid"] != os.getpid()
        for i in range(5):
            proc.send(("ping", i))
        assert wait_until(lambda: len(inbox.messages) == 5)
        assert [m[1] for m in inbox.messages] == [0, 1, 2, 3, 4]
        assert {m[2] for m in inbox.messages} == {proc.pid}


def test_child_log_records_are_logged_in_the_daemon(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO), running(echo_main, "x") as (proc, _inbox):
        proc.send(("say", "over the pipe"))
        rec = wait_until(lambda: next((r for r in caplog.records if r.name == "test.child"),
                                      None))
        assert rec is not None, caplog.text
        assert rec.levelno == logging.WARNING and rec.getMessage() == "child says over the pipe"
        assert rec.pathname == __file__  # where the child logged it


def test_a_child_that_cannot_start_says_why_in_one_line() -> None:
    proc = ChildProcess("testchild", refusing_main, lambda: ("port 502 in use",), role="server")
    with pytest.raises(OutputError) as err:
        proc.start()
    assert str(err.value) == "testchild: port 502 in use"
    assert proc.pid is None


def test_a_child_that_never_starts_times_out() -> None:
    proc = ChildProcess("testchild", silent_main, role="server", start_timeout_s=0.5,
                        stop_timeout_s=0.2)
    with pytest.raises(OutputError, match="testchild: the server did not start in time"):
        proc.start()


def test_a_child_that_ignores_stop_is_killed(caplog: pytest.LogCaptureFixture) -> None:
    proc = ChildProcess("testchild", deaf_main, role="server", stop_timeout_s=0.3)
    proc.start()
    pid = proc.pid
    assert pid is not None
    with caplog.at_level(logging.WARNING):
        proc.stop()
    assert wait_until(lambda: _gone(pid), 5.0)
    assert "testchild: server process did not stop; killing it" in caplog.text
    proc.stop()  # idempotent


def test_a_dead_child_is_reported_and_started_again(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING), running(echo_main, "again", role="server") as (
            proc, inbox):
        pid = proc.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        assert wait_until(lambda: proc.down or proc.restarts, 5.0)
        assert wait_until(lambda: proc.restarts == 1, 15.0)
        assert not proc.down and proc.pid not in (None, pid)
        assert len(inbox.started) == 2  # the new child said started too
        proc.send(("ping", "after"))
        assert wait_until(lambda: any(m[1] == "after" for m in inbox.messages))
    assert "testchild: the server process ended (exit code -9); testchild is not served" \
        in caplog.text
    assert "testchild: server process restarted" in caplog.text


def test_stop_ends_the_child_and_a_new_start_works() -> None:
    with running(echo_main, "one") as (proc, _inbox):
        pid = proc.pid
    assert proc.pid is None and wait_until(lambda: _gone(pid), 5.0)
    with running(echo_main, "two") as (proc2, inbox2):
        assert inbox2.started[0]["greeting"] == "two" and proc2.pid != pid


def test_stop_signals_ignored_in_the_child_and_kept_from_the_forkserver() -> None:
    before = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    with running(echo_main, "sig") as (proc, inbox):
        pid, forkserver = inbox.started[0]["pid"], inbox.started[0]["ppid"]
        ignored = _mask(pid, "SigIgn")
        assert ignored & _bit(signal.SIGINT) and ignored & _bit(signal.SIGTERM)
        os.kill(pid, signal.SIGTERM)  # ignored: the child still answers
        proc.send(("ping", "still here"))
        assert wait_until(lambda: any(m[1] == "still here" for m in inbox.messages))
        # the forkserver (the child's parent) neither dies of a Ctrl-C nor of a SIGTERM
        kept = _mask(forkserver, "SigBlk") | _mask(forkserver, "SigIgn")
        assert kept & _bit(signal.SIGINT) and kept & _bit(signal.SIGTERM)
    # the daemon's thread got its own mask back
    assert signal.pthread_sigmask(signal.SIG_BLOCK, []) == before


_DAEMON = """
import sys, time
sys.path[:0] = {paths!r}
from daemon.childproc import ChildProcess
from test_childproc import echo_main
proc = ChildProcess("testchild", echo_main, lambda: ("orphan",))
proc.start()
print(proc.pid, flush=True)
time.sleep(60)
"""


def test_a_killed_daemon_takes_its_child_with_it() -> None:
    script = _DAEMON.format(paths=[str(HERE.parent), str(HERE)])
    daemon = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        pid = int(daemon.stdout.readline())
        assert not _gone(pid)
        daemon.kill()  # SIGKILL: no clean-up code runs in the daemon
        daemon.wait(5)
        assert wait_until(lambda: _gone(pid), 5.0), "the child outlived its daemon"
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait()
