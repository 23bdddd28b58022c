"""Shared test machinery: one bounded polling helper, one daemon-process harness, the markers.

- ``wait_until(predicate, timeout_s, interval_s)``: poll until ``predicate()`` is truthy and
  return that value, or fail with a message naming what was awaited and the last value seen.
  Every test waits on an event this way, with an upper bound; none sleeps a fixed time and
  then asserts, none asserts on the wall clock of a possibly loaded machine.
- ``DaemonProcess``: ``python -m daemon run --config FILE`` (or any argv, e.g. a unit's
  ExecStart) as a real child process, its stderr collected line by line, an optional systemd
  notify socket (``NotifySocket``), readiness waited for by an event (a log line, a notify
  message, a port answering, the feature log growing) within an upper bound, stopped cleanly.
  The ``daemon_process`` fixture starts them and closes whatever the test left running.

Markers (registered in pyproject.toml):

- ``integration``: the test starts another process (the daemon, a CLI run, the Modbus server's
  child, socat, mbpoll, Chromium, systemd tools) or drives the daemon's real-time threads for
  seconds. Applied here, at collection: to every test of a module listed in
  ``INTEGRATION_MODULES``, and to every test that uses the ``daemon_process`` fixture.
- ``unit``: every other test (one process, no peers, no real-time waits); ``pytest -m unit``
  runs in well under a minute. A module may also say ``pytestmark = pytest.mark.integration``
  (or ``unit``) itself; an explicit mark wins over the list.

Import the helpers with ``from conftest import wait_until, DaemonProcess`` (tests/ is on
``sys.path``, as for ``http_support``).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import pytest

REPO = Path(__file__).resolve().parents[1]

#: imports, phantom set-up and the first frame of a daemon on a loaded, shared 2-core machine
START_TIMEOUT_S = 60.0

#: modules whose tests are integration tests (see the module docstring for the rule)
INTEGRATION_MODULES = frozenset({
    "test_calibrate_cli",  # the real CLI as a subprocess
    "test_calibrate_reload",  # the daemon process, SIGHUP
    "test_capture",  # capture threads on real-time sources
    "test_cli_errors",  # the daemon process, signals to its group
    "test_http",  # the status page's server threads on real sockets, streams for seconds
    "test_modbus",  # the Modbus server's child process
    "test_modbus_e2e",  # the daemon process, mbpoll, socat
    "test_modbus_load",  # eight clients for seconds, socat, mbpoll
    "test_modbus_mbpoll",  # mbpoll, socat
    "test_recorder_e2e",  # the daemon process, the replay CLI
    "test_registers",  # the registers CLI as a subprocess
    "test_replay",  # the replay CLI as a subprocess
    "test_serial",  # socat pty pairs
    "test_service",  # the real-time loop on real-time sources for seconds
    "test_service_process",  # the daemon process, a notify socket
    "test_status_page",  # headless Chromium
    "test_status_page_e2e",  # the daemon process and headless Chromium
    "test_systemd",  # systemd-analyze, udevadm, the unit's ExecStart, install scripts
    "test_v4l2",  # capture threads, v4l2-ctl
})

T = TypeVar("T")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark every test ``unit`` or ``integration`` by the rule in the module docstring."""
    for item in items:
        if item.get_closest_marker("unit") or item.get_closest_marker("integration"):
            continue
        module = item.module.__name__.rpartition(".")[2] if item.module else ""
        fixtures = getattr(item, "fixturenames", ())
        if module in INTEGRATION_MODULES or "daemon_process" in fixtures:
            item.add_marker(pytest.mark.integration)
        else:
            item.add_marker(pytest.mark.unit)


# --------------------------------------------------------------------------- polling
def wait_until(
    predicate: Callable[[], T],
    timeout_s: float,
    interval_s: float = 0.02,
    what: str | None = None,
    *,
    ignore: tuple[type[BaseException], ...] = (),
    abort: Callable[[], str | None] | None = None,
    detail: Callable[[], str] | None = None,
) -> T:
    """Poll ``predicate`` every ``interval_s`` until it returns a truthy value; return it.

    Fails (AssertionError) after ``timeout_s`` with ``what`` (default: the predicate's source
    name) and the last value; at once when ``abort()`` returns a reason (a process that died).
    Exceptions of the ``ignore`` types count as "not yet" (an element not on the page yet).
    ``detail()`` is appended to the failure (a process's stderr, say).
    """
    what = what or getattr(predicate, "__qualname__", "a condition")
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while True:
        try:
            last = predicate()
        except ignore as err:
            last = err
        else:
            if last:
                return last
        reason = abort() if abort is not None else None
        if reason:
            raise AssertionError(_failure(f"gave up waiting for {what}: {reason}", last, detail))
        if time.monotonic() >= deadline:
            raise AssertionError(
                _failure(f"timed out after {timeout_s:g} s waiting for {what}", last, detail)
            )
        time.sleep(interval_s)


def _failure(head: str, last: object, detail: Callable[[], str] | None) -> str:
    text = f"{head} (last: {last!r:.1500})"
    if detail is not None:
        text += "\n" + detail()
    return text


# --------------------------------------------------------------------------- notify socket
class NotifySocket:
    """An AF_UNIX datagram socket standing in for systemd's NOTIFY_SOCKET; keeps every
    message with the monotonic time it arrived."""

    def __init__(self) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="snt", dir="/tmp"))  # short: AF_UNIX path limit
        self.path = self.dir / "notify"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(self.path))
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True, name="notify-reader")
        self._reader.start()

    def _read(self) -> None:
        while not self._done.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.messages.append((time.monotonic(), data.decode()))

    def received(self, since_s: float = 0.0) -> list[str]:
        """Messages that arrived at or after monotonic time ``since_s``, oldest first."""
        with self._lock:
            return [m for t, m in self.messages if t >= since_s]

    def timed(self) -> list[tuple[float, str]]:
        with self._lock:
            return list(self.messages)

    def close(self) -> None:
        self._done.set()
        self._reader.join(1.0)
        self.sock.close()
        shutil.rmtree(self.dir, ignore_errors=True)


# --------------------------------------------------------------------------- the daemon
def daemon_env(extra: Mapping[str, str | None] | None = None) -> dict[str, str]:
    """This environment for a daemon child: the repository importable, one OpenCV thread, no
    journal or notify socket inherited from whatever runs the tests; ``extra`` on top (None
    removes a variable)."""
    env = dict(os.environ)
    for name in ("JOURNAL_STREAM", "NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID",
                 "SONOTRACK_INSTALLED", "INVOCATION_ID"):
        env.pop(name, None)
    env["PYTHONPATH"] = str(REPO)
    env["OPENCV_NUM_THREADS"] = "1"
    for k, v in (extra or {}).items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    return env


class DaemonProcess:
    """A real ``sonotrackd`` child: started at once, stderr collected, stopped cleanly.

    ``DaemonProcess(config)`` runs ``python -m daemon run --config config``; ``args`` are added
    after it (``"--record", DIR``). ``argv`` replaces the whole command line (a unit's
    ExecStart). ``env`` is added to ``daemon_env()``, or is the complete environment with
    ``inherit_env=False``. ``notify`` gives it a NOTIFY_SOCKET (``self.notify``),
    ``watchdog_usec`` sets WATCHDOG_USEC.
    ``new_session`` puts it in its own process group (``signal_group``).
    """

    def __init__(
        self,
        config: Path | None = None,
        *args: str,
        argv: Sequence[str] | None = None,
        cwd: Path | None = None,
        env: Mapping[str, str | None] | None = None,
        inherit_env: bool = True,
        notify: bool = False,
        watchdog_usec: int | None = None,
        new_session: bool = False,
    ) -> None:
        if argv is None:
            if config is None:
                raise ValueError("DaemonProcess needs a config path or an argv")
            argv = [sys.executable, "-m", "daemon", "run", "--config", str(config), *args]
        full_env = daemon_env(env) if inherit_env else {k: v for k, v in (env or {}).items()
                                                        if v is not None}
        self.notify: NotifySocket | None = None
        if notify or watchdog_usec:
            self.notify = NotifySocket()
            full_env["NOTIFY_SOCKET"] = str(self.notify.path)
        if watchdog_usec:
            full_env["WATCHDOG_USEC"] = str(watchdog_usec)
        self.argv = list(argv)
        self._lines: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self.proc = subprocess.Popen(
            self.argv,
            cwd=cwd or (config.parent if config is not None else REPO),
            env=full_env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            errors="replace",
            start_new_session=new_session,
        )
        self._reader = threading.Thread(target=self._read, daemon=True, name="stderr-reader")
        self._reader.start()

    # ------------------------------------------------------------------ what it said
    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self._lock:
                self._lines.append((time.monotonic(), line.rstrip("\n")))

    @property
    def lines(self) -> list[str]:
        """Every stderr line so far."""
        with self._lock:
            return [ln for _, ln in self._lines]

    def lines_since(self, since_s: float) -> list[str]:
        with self._lock:
            return [ln for t, ln in self._lines if t >= since_s]

    @property
    def stderr(self) -> str:
        return "\n".join(self.lines)

    def tail(self, n: int = 40) -> str:
        return "stderr (last lines):\n" + "\n".join(self.lines[-n:])

    # ------------------------------------------------------------------ waiting
    def _exited(self) -> str | None:
        code = self.proc.poll()
        if code is None:
            return None
        self._reader.join(2.0)  # the last lines
        return f"the daemon exited with status {code}"

    def wait_until(
        self,
        predicate: Callable[[], T],
        timeout_s: float = START_TIMEOUT_S,
        what: str | None = None,
        interval_s: float = 0.02,
        *,
        ignore: tuple[type[BaseException], ...] = (),
        while_running: bool = True,
    ) -> T:
        """``wait_until`` that gives up at once if the daemon exits (``while_running``), and
        shows its last stderr lines on failure."""
        return wait_until(
            predicate, timeout_s, interval_s, what, ignore=ignore,
            abort=self._exited if while_running else None, detail=self.tail,
        )  # fmt: skip

    def wait_for_line(
        self, pattern: str | re.Pattern[str], timeout_s: float = START_TIMEOUT_S,
        since_s: float = 0.0,
    ) -> re.Match[str]:
        """The first stderr line (arrived at or after ``since_s``) matching ``pattern`` (a
        regular expression; a plain string is matched literally)."""
        rx = re.compile(re.escape(pattern)) if isinstance(pattern, str) else pattern

        def found() -> re.Match[str] | None:
            for ln in self.lines_since(since_s):
                m = rx.search(ln)
                if m:
                    return m
            return None

        return self.wait_until(found, timeout_s, f"a stderr line matching {rx.pattern!r}")

    def wait_notify(
        self, predicate: Callable[[str], bool], timeout_s: float = START_TIMEOUT_S,
        since_s: float = 0.0,
    ) -> str:
        """The first notify message (arrived at or after ``since_s``) meeting ``predicate``."""
        assert self.notify is not None, "started without notify=True"
        notify = self.notify

        def found() -> str | None:
            return next((m for m in notify.received(since_s) if predicate(m)), None)

        try:
            return self.wait_until(found, timeout_s, "a notify message", while_running=False)
        except AssertionError as err:
            raise AssertionError(
                f"{err}\nnotify messages: {notify.received(since_s)[-5:]!r}; "
                f"exit {self.proc.poll()}"
            ) from None

    def count(self, needle: str) -> int:
        """How many stderr lines so far hold ``needle``."""
        return sum(needle in ln for ln in self.lines)

    def port(self, needle: str, timeout_s: float = START_TIMEOUT_S) -> int:
        """The port number logged right after ``needle`` (e.g. ``"modbus: TCP on
        127.0.0.1:"``), waiting for that line."""
        return int(self.wait_for_line(re.compile(re.escape(needle) + r"(\d+)"),
                                      timeout_s).group(1))

    def http_port(self) -> int:
        return self.port("status page at http://127.0.0.1:")

    def modbus_port(self) -> int:
        return self.port("modbus: TCP on 127.0.0.1:")

    # ------------------------------------------------------------------ stopping
    def send_signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def signal_group(self, sig: int) -> None:
        """``sig`` to its whole process group (needs ``new_session``): Ctrl-C, systemd stop."""
        os.killpg(self.proc.pid, sig)

    def wait(self, timeout_s: float = 15.0) -> int:
        """Its exit status, waiting up to ``timeout_s``; killed (and failed) past that."""
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._kill()
            raise AssertionError(
                f"the daemon did not exit within {timeout_s:g} s\n{self.tail()}"
            ) from None
        self._reader.join(5.0)
        return code

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 15.0) -> int:
        """``sig`` (SIGTERM: systemctl stop), then its exit status (see ``wait``)."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        return self.wait(timeout_s)

    def _kill(self) -> None:
        if self.proc.poll() is None:
            try:
                if self.proc.pid == os.getpgid(self.proc.pid):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                else:
                    self.proc.kill()
            except ProcessLookupError:
                pass
            self.proc.wait(10)

    def close(self) -> None:
        """Kill it if still running, release the reader and the notify socket; idempotent."""
        self._kill()
        self._reader.join(5.0)
        # a reader still blocked means something the daemon left behind holds its stderr
        # open: closing the pipe under the blocked read would hang here
        if self.proc.stderr is not None and not self._reader.is_alive():
            self.proc.stderr.close()
        if self.notify is not None:
            self.notify.close()
            self.notify = None

    def __enter__(self) -> DaemonProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@pytest.fixture
def daemon_process() -> Iterator[Callable[..., DaemonProcess]]:
    """Start ``DaemonProcess(...)`` children; every one is closed after the test."""
    made: list[DaemonProcess] = []

    def start(*args: Any, **kwargs: Any) -> DaemonProcess:
        d = DaemonProcess(*args, **kwargs)
        made.append(d)
        return d

    yield start
    for d in made:
        d.close()


# --------------------------------------------------------------------------- real filesystems
def mount_tmpfs(where: Path, options: str) -> None:
    """A real small filesystem (``mount -t tmpfs -o OPTIONS``) at ``where``; the test is
    skipped where that is not possible (not root, no mount(8), refused)."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root and mount(8) for a real small filesystem")
    where.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)],
                       capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()[:200]}")


def remount(where: Path, options: str) -> None:
    """``mount -o remount,OPTIONS`` (``ro``, ``rw``, ``size=...``)."""
    subprocess.run(["mount", "-o", f"remount,{options}", str(where)], check=True, timeout=30)
