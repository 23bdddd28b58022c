"""A child process for an output that runs outside the daemon's process (the Modbus server does).

Why a child: work that would compete with the real-time loop for the interpreter lock (serving
many clients, say) runs in a process of its own at a low priority, and talks to the daemon over
one pipe. This module is the plumbing, so that an output only writes what its child does:

- daemon side, ``ChildProcess``: starts the child from a forkserver (children start fast from a
  clean, single-threaded process) with SIGINT and SIGTERM blocked meanwhile, waits for it to say
  it started, reads its messages in a thread (log records are logged again in the daemon, the
  rest go to ``on_message``), and starts it again, backing off up to 10 s, when it dies;
- child side, ``child_entry`` (run by ``ChildProcess``): hands the output's ``main`` a
  ``ChildSide`` (the channel, a receive thread, a log handler sending every record to the
  daemon); SIGINT and SIGTERM are ignored (the daemon decides when its child stops: systemd
  signals the whole cgroup, Ctrl-C the whole terminal group) and the priority is lowered.

Messages are tuples whose first item is their kind. Kinds of the plumbing: child -> daemon
``("started", payload)``, ``("error", text)`` (before ``started``: why it cannot start),
``("log", name, levelno, text, pathname, lineno)``, ``("stopped",)``; daemon -> child
``("stop",)``. Every other kind is the output's own. A child whose daemon dies sees the pipe
close and stops: it never outlives the daemon.

An output out of process, in short (``daemon.drivers.modbus`` is the worked example)::

    def main(side: ChildSide, cfg: dict) -> None:     # module level: run in the child
        done = threading.Event()
        side.receive(lambda msg: ..., done.set)        # the daemon's messages; stop
        side.started(payload)                          # or side.failed("one line"); return
        done.wait()                                    # serve until stopped

    proc = ChildProcess("name", main, lambda: (cfg,), on_message=..., role="server")
    proc.start()           # OutputError (one line) when the child cannot start
    proc.send(("x", ...))  # never raises; proc.down while a dead child is restarted
    proc.stop()
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import Connection
from typing import Any

from daemon.errors import OutputError

Message = tuple[Any, ...]
#: modules every forkserver child imports before it forks (added to by each ChildProcess)
_PRELOAD: set[str] = set()
_MAX_BACKOFF_S = 10.0


class Channel:
    """One end of the pipe; ``send`` is thread-safe and never raises (a dead peer is noticed
    by the side that receives)."""

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self._lock = threading.Lock()

    def send(self, msg: Message) -> None:
        with self._lock, contextlib.suppress(OSError, ValueError, EOFError):
            self.conn.send(msg)

    def recv(self) -> Message:
        """The next message; raises EOFError or OSError when the other end is gone."""
        return self.conn.recv()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.conn.close()


# --------------------------------------------------------------------------- the child's side
class ForwardLogs(logging.Handler):
    """In the child: every log record goes to the daemon, which logs it (add filters to drop
    or limit records before they are sent)."""

    def __init__(self, channel: Channel) -> None:
        super().__init__()
        self.channel = channel

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage()
            if record.exc_info:
                text += "\n" + logging.Formatter().formatException(record.exc_info)
            self.channel.send(("log", record.name, record.levelno, text, record.pathname,
                               record.lineno))
        except Exception:  # noqa: BLE001 - logging must never raise
            pass


class ChildSide:
    """What the child's ``main`` gets: the channel to the daemon and its log handler."""

    def __init__(self, name: str, channel: Channel) -> None:
        self.name = name
        self.channel = channel
        self.log_handler = ForwardLogs(channel)

    def send(self, msg: Message) -> None:
        self.channel.send(msg)

    def started(self, payload: Any = None) -> None:
        """Say the child serves (``ChildProcess.start`` returns, ``on_started(payload)``)."""
        self.channel.send(("started", payload))

    def failed(self, text: str) -> None:
        """Say why the child cannot start (or, once started, an error the daemon logs)."""
        self.channel.send(("error", text))

    def receive(self, on_message: Callable[[Message], None], on_end: Callable[[], None]
                ) -> threading.Thread:
        """Start a thread handing the daemon's messages to ``on_message``; ``on_end`` is called
        once on ``("stop",)`` or when the daemon is gone (the pipe closed)."""

        def run() -> None:
            while True:
                try:
                    msg = self.channel.recv()
                except (EOFError, OSError):  # the daemon is gone: stop at once
                    on_end()
                    return
                if msg[0] == "stop":
                    on_end()
                    return
                on_message(msg)

        thread = threading.Thread(target=run, name=f"{self.name}-receive", daemon=True)
        thread.start()
        return thread


def lower_priority(nice: int) -> None:
    """Yield the CPU to the daemon: normal (not real-time) scheduling, then ``nice``."""
    try:
        if os.sched_getscheduler(0) not in (os.SCHED_OTHER, os.SCHED_BATCH):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.nice(nice)
    except (OSError, AttributeError):
        pass


def child_entry(name: str, main: Callable[..., None], conn: Connection, level: int, nice: int,
                args: tuple[Any, ...]) -> None:
    """The child process: logging to the daemon, stop signals ignored, low priority, then
    ``main(side, *args)``; ``("stopped",)`` is the last message, whatever happens."""
    side = ChildSide(name, Channel(conn))
    root = logging.getLogger()
    root.handlers[:] = [side.log_handler]
    root.setLevel(level)
    lower_priority(nice)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        main(side, *args)
    except Exception as err:  # noqa: BLE001 - reported to the daemon
        side.failed(f"{type(err).__name__}: {err}")
        logging.getLogger(f"sonotrack.{name}").exception("%s: child process failed", name)
    finally:
        side.send(("stopped",))


# --------------------------------------------------------------------------- the daemon's side
@contextlib.contextmanager
def stop_signals_blocked() -> Iterator[None]:
    """SIGINT and SIGTERM blocked in this thread meanwhile. The forkserver that the first
    ``Process.start`` launches inherits the mask, so a Ctrl-C in the terminal or systemd's
    SIGTERM to the whole cgroup cannot kill it (it only ignores SIGINT after its imports, and
    never SIGTERM) and take the children with it: it ends when the daemon does. A signal sent
    to the daemon meanwhile waits, or is taken by another thread; none is lost.

    The resource tracker is started first: starting it unblocks both signals in the calling
    thread (CPython's own guard for it), which would undo the mask before the forkserver."""
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    stop = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, stop)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def mp_context(preload: Sequence[str] = ()) -> Any:
    """The forkserver context; ``preload``: modules the forkserver imports once for every
    child (only effective before it first starts)."""
    import multiprocessing

    _PRELOAD.update(preload)
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(sorted(_PRELOAD))
    return ctx


class _Child:
    """One child process and the daemon-side thread reading from it."""

    def __init__(self, proc: Any, channel: Channel) -> None:
        self.proc = proc
        self.channel = channel
        self.started = threading.Event()
        self.error: str | None = None
        self.serving = False
        self.reader: threading.Thread | None = None


class ChildProcess:
    """A supervised child process running ``main(side, *args())`` (see the module docstring).

    ``main`` must be a module-level function (it is pickled by name) and should call
    ``side.started(payload)`` once it serves, or ``side.failed(text)`` and return. ``args`` is
    called at every (re)start, so a restarted child gets the newest arguments.
    ``on_message(msg, reply)`` gets the output's own messages in the reader thread; ``reply``
    sends to the child that sent ``msg``. Log lines and errors are prefixed with ``name`` and
    speak of "the <role> process", e.g. "modbus: the server process ended ...".
    """

    def __init__(
        self,
        name: str,
        main: Callable[..., None],
        args: Callable[[], tuple[Any, ...]] = tuple,
        *,
        on_message: Callable[[Message, Callable[[Message], None]], None] | None = None,
        on_started: Callable[[Any], None] | None = None,
        role: str = "child",
        down_note: str = "",
        logger: logging.Logger | None = None,
        preload: Sequence[str] = (),
        nice: int = 19,
        start_timeout_s: float = 20.0,
        stop_timeout_s: float = 5.0,
    ) -> None:
        self.name = name
        self.role = role
        self.down_note = down_note or f"{name} is not served"
        self.log = logger or logging.getLogger(f"sonotrack.{name}")
        self.restarts = 0
        self._main = main
        self._args = args
        self._on_message = on_message
        self._on_started = on_started
        self._preload = tuple(preload)
        self._nice = nice
        self._start_timeout_s = start_timeout_s
        self._stop_timeout_s = stop_timeout_s
        self._child: _Child | None = None
        self._cond = threading.Condition()
        self._closing = False
        self._down = False

    # ------------------------------------------------------------------ interface
    def start(self) -> None:
        """Start the child and wait until it serves; OutputError (one line) when it cannot."""
        if self._child is not None:
            raise OutputError(f"{self.name}: already started")
        self._closing = False
        self._spawn()

    def send(self, msg: Message) -> None:
        """To the running child (dropped while there is none)."""
        child = self._child
        if child is not None:
            child.channel.send(msg)

    def stop(self) -> None:
        """Stop the child (and any restart under way); idempotent."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        child, self._child = self._child, None
        if child is not None:
            self._end(child)

    @property
    def down(self) -> bool:
        """The child died and is not running again yet."""
        return self._down

    @property
    def pid(self) -> int | None:
        child = self._child
        return child.proc.pid if child is not None else None

    # ------------------------------------------------------------------ life of one child
    def _spawn(self) -> None:
        ctx = mp_context([*self._preload, self._main.__module__])
        mine, theirs = ctx.Pipe(duplex=True)
        proc = ctx.Process(
            target=child_entry, name=f"sonotrack-{self.name}", daemon=True,
            args=(self.name, self._main, theirs, self.log.getEffectiveLevel(), self._nice,
                  self._args()),
        )
        try:
            with stop_signals_blocked():
                proc.start()
        except (OSError, EOFError) as err:  # EOFError: the forkserver died under us
            mine.close()
            raise OutputError(
                f"{self.name}: cannot start the {self.role} process: {err or type(err).__name__}"
            ) from None
        finally:
            theirs.close()
        child = _Child(proc, Channel(mine))
        child.reader = threading.Thread(target=self._read, args=(child,),
                                        name=f"{self.name}-read", daemon=True)
        child.reader.start()
        if not child.started.wait(self._start_timeout_s):
            child.error = child.error or f"the {self.role} did not start in time"
        if child.error:
            self._end(child)
            raise OutputError(f"{self.name}: {child.error}")
        with self._cond:
            closing = self._closing
            if not closing:
                self._child = child
                self._down = False
        if closing:  # stop() came while this one was starting
            self._end(child)

    def _end(self, child: _Child) -> None:
        child.channel.send(("stop",))
        child.proc.join(timeout=self._stop_timeout_s)
        if child.proc.is_alive():  # it ignores SIGTERM (see child_entry): kill it
            self.log.warning("%s: %s process did not stop; killing it", self.name, self.role)
            child.proc.kill()
            child.proc.join(timeout=2.0)
        # the reader ends on the child's "stopped" or on the pipe's end; the pipe is closed
        # only after that (closing it under a blocked recv breaks the reader)
        if child.reader is not None and child.reader is not threading.current_thread():
            child.reader.join(timeout=2.0)
        child.channel.close()

    def _restart(self) -> None:
        """(reader thread of the dead child) Start a new child, backing off on failure."""
        self._down = True
        backoff_s = 1.0
        while True:
            with self._cond:
                if self._closing:
                    return
                self._cond.wait(backoff_s)
                if self._closing:
                    return
            try:
                self._spawn()
            except OutputError as err:
                backoff_s = min(2 * backoff_s, _MAX_BACKOFF_S)
                self.log.error("%s; retrying in %.0f s", err, backoff_s)
                continue
            self.restarts += 1
            self.log.warning("%s: %s process restarted", self.name, self.role)
            return

    # ------------------------------------------------------------------ reader thread
    def _read(self, child: _Child) -> None:
        channel = child.channel
        while True:
            try:
                msg = channel.recv()
            except (EOFError, OSError, TypeError, ValueError):  # ended, or closed meanwhile
                break
            kind = msg[0]
            if kind == "log":
                _relog(*msg[1:])
            elif kind == "started":
                if self._on_started is not None:
                    self._on_started(msg[1])
                child.serving = True
                child.started.set()
            elif kind == "error":
                if child.serving:
                    self.log.error("%s: %s", self.name, msg[1])
                else:
                    child.error = msg[1]
                child.started.set()
            elif kind == "stopped":
                break
            elif self._on_message is not None:
                self._on_message(msg, channel.send)
        child.started.set()
        if child.serving and not self._closing and self._child is child:
            child.proc.join(timeout=1.0)
            self.log.error("%s: the %s process ended (exit code %s); %s", self.name, self.role,
                           child.proc.exitcode, self.down_note)
            self._child = None
            channel.close()
            self._restart()


def _relog(name: str, levelno: int, text: str, pathname: str, lineno: int) -> None:
    """A record from the child, logged in the daemon under its own logger name."""
    logger = logging.getLogger(name)
    if logger.isEnabledFor(levelno):
        logger.handle(logging.makeLogRecord(
            {"name": name, "levelno": levelno, "msg": text, "pathname": pathname,
             "filename": os.path.basename(pathname), "lineno": lineno,
             "levelname": logging.getLevelName(levelno)}))
