"""The feature log: every processed frame's FeatureVector as one JSON line, for later audit.

File ``<directory>/features.jsonl``, rotated by size like ``logging.RotatingFileHandler``
(``features.jsonl.1`` is the newest full file, up to ``backups`` kept; with ``backups = 0`` the
file is started afresh). A new run appends to what an earlier run left.

The loop only serialises the vector (a few hundred microseconds) and appends the line to an
in-memory queue; a writer thread does the file I/O, so a slow disk never stalls the loop.

Flush policy (``feature_log.flush``):

- ``every_frame``: the writer hands each line to the operating system as soon as it is queued,
  so a crash of the daemon loses nothing that was published;
- ``every_second``: lines are handed to the operating system at least once a second, so a crash
  of the daemon loses at most the last second (fewer system calls on slow media).

Neither calls fsync: a power cut can lose what the OS had not written yet. On a clean stop
(SIGTERM) everything queued is written; the ``stop`` record carries the log's own counts
(``log_lines_written``, ``log_lines_lost``, ``log_frame_lines_lost``) and those over the
daemon's life, the logs a reload replaced included (``log_lines_lost_total``,
``log_frame_lines_lost_total``).

No line is lost silently. A disk full, a read-only or vanished directory (at start too: the
daemon runs, flagged), a queue overflowing behind a slow disk: the loop goes on, the lines are
counted (``lost_lines``; ``FeatureVector.feature_log_lost_lines``, the metric
``sonotrack_feature_log_lost_lines_total``), LOG_FAILED is up while it fails and for
``FAILED_HOLD_S`` after the last loss, one ERROR line says so and one INFO line says when
writing resumes, with the count. Never a byte taken back from a reader tailing the file: the
room for each chunk is reserved before it is written (``fallocate``), so a full disk writes the
whole lines that fit and no part of the next. A file whose path vanished is started again (the chunk
written again: nothing lost if the directory can be made again). A rotation that fails keeps
the file growing past ``max_bytes`` (flagged), losing nothing. A reload keeps the old log
until the new one is open; a reload in the same directory hands it over (the old one closed,
then the new one opened, the lines meanwhile queued in the new one): one writer per file.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import errno
import itertools
import json
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from daemon.config import Section
from daemon.errors import OutputError
from daemon.features import FeatureVector, StatusFlags
from daemon.outputs import LogHealth, OutputBase
from daemon.registry import OutputContext, OutputDriver

log = logging.getLogger(__name__)

FILE_NAME = "features.jsonl"
#: lines queued before the oldest are given up (about 4 minutes at 25 fps)
MAX_QUEUED_LINES = 6000
#: LOG_FAILED stays up this long after the last lost line (a short outage is seen by a poll)
FAILED_HOLD_S = 5.0


def vector_line(fv: FeatureVector, contours: bool = False, heartbeat: bool = False) -> bytes:
    """One JSON line for ``fv`` (contour points only when asked: they are most of the size).
    ``heartbeat``: a tick without a frame (``"heartbeat_only": true``), so that an audit can
    count the processed frames' lines apart."""
    if not contours and any(t.contour_px is not None for t in fv.targets):
        # drop the points before serialising: copying them is most of the cost
        fv = dataclasses.replace(
            fv, targets=tuple(dataclasses.replace(t, contour_px=None) for t in fv.targets)
        )
    d = fv.to_json_dict()
    if heartbeat:
        d["heartbeat_only"] = True
    if not contours:
        for t in d["targets"]:
            t.pop("contour_px", None)
    return (json.dumps(d, separators=(",", ":"), allow_nan=False) + "\n").encode()


#: what the writer is handed: a ready line, a processed frame's vector, a heartbeat's
#: vector (in a 1-tuple), or a line made when it is written (a record with the log's counts)
_Item = bytes | FeatureVector | tuple[FeatureVector] | Callable[[], bytes]


class _WriteFailedError(Exception):
    """A chunk could not be written completely: ``written`` whole lines of it made it."""

    def __init__(self, err: OSError, written: int) -> None:
        super().__init__(str(err))
        self.err = err
        self.written = written


def _why(err: OSError) -> str:
    return err.strerror or str(err)


#: fallocate(2)'s mode: reserve the blocks, leave the file's size (what a reader sees) alone
_FALLOC_FL_KEEP_SIZE = 1
#: a file system that cannot reserve (then a chunk cut by the disk is truncated away instead)
_NO_RESERVE = frozenset({errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL, errno.ESPIPE, errno.ENODEV})
#: a file system that is full: reserve fewer lines
_FULL = frozenset({errno.ENOSPC, errno.EDQUOT})


def _libc_fallocate() -> Callable[[int, int, int, int], int] | None:
    try:
        fn = ctypes.CDLL(None, use_errno=True).fallocate
    except (OSError, AttributeError):  # not glibc/Linux: the truncating fallback only
        return None
    fn.argtypes = (ctypes.c_int, ctypes.c_int, ctypes.c_int64, ctypes.c_int64)
    fn.restype = ctypes.c_int
    return fn


_fallocate = _libc_fallocate()


def reserve(fd: int, offset: int, length: int) -> None:
    """Reserve ``length`` bytes of ``fd`` from ``offset`` without changing its size (Linux
    ``fallocate(FALLOC_FL_KEEP_SIZE)``), so that writing them cannot fail for want of space.
    Raises OSError (``EOPNOTSUPP`` where the file system or the platform cannot)."""
    if _fallocate is None:
        raise OSError(errno.EOPNOTSUPP, os.strerror(errno.EOPNOTSUPP))
    if _fallocate(fd, _FALLOC_FL_KEEP_SIZE, offset, length) != 0:
        e = ctypes.get_errno()
        raise OSError(e, os.strerror(e))


def lines_that_fit(fd: int, offset: int, lengths: list[int], lead: int = 0
                   ) -> tuple[int, OSError | None] | OSError | None:
    """Reserve room at ``offset`` for the longest head of lines (``lengths``, after ``lead``
    bytes) that fits: (its lines, the error that stopped the rest or None). The error itself
    where the file system cannot reserve at all; None on another error (the write then meets
    it and says so)."""
    ends = list(itertools.accumulate(lengths, initial=lead))

    def fits(n: int) -> OSError | None:
        try:
            reserve(fd, offset, ends[n])
        except OSError as err:
            return err
        return None

    err = fits(len(lengths))
    if err is None:
        return len(lengths), None
    if err.errno in _NO_RESERVE:
        return err
    if err.errno not in _FULL:
        return None
    lo, hi = 0, len(lengths)  # lo lines fit, hi do not
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if fits(mid) is None:
            lo = mid
        else:
            hi = mid
    return lo, err


class FeatureLog:
    """Appends JSON lines to a size-rotated file through a writer thread.

    Never loses a line silently: a line that cannot be written (disk full, read-only or
    vanished directory, a queue overflowing behind a slow disk) is counted in ``lost_lines``;
    the first loss of an outage is one ERROR line, the first line written again one INFO line
    with the count. A file whose path vanished is noticed after each write (the chunk is
    written again to a new file, so nothing is lost when the directory can be made again).
    Whole lines only, and never a byte taken back from a reader: the room for a chunk is
    reserved before it is written (``reserve``), so a full disk writes the whole lines that
    fit and nothing of the next. (Truncating a cut line away, the fallback where the file
    system cannot reserve, is seen by a reader tailing the file: it has read the cut bytes and
    reads on past them, into the middle of the next line — one mixed line, one line missed.)
    """

    def __init__(self, cfg: FeatureLogConfig) -> None:
        self.cfg = cfg
        self.directory = Path(cfg.directory)
        self.path = self.directory / FILE_NAME
        self.lost_lines = 0
        self.written_lines = 0
        self.lost_frame_lines = 0  # of lost_lines: vectors of processed frames
        self._queue: deque[_Item] = deque()
        self._cond = threading.Condition()
        self._closing = False
        self._fd: int | None = None
        self._ident: tuple[int, int] | None = None  # (st_dev, st_ino) of the open file
        self._size = 0
        self._overflow = 0  # lines the queue gave up (counted by the writer)
        self._overflow_frames = 0
        self._failing = False
        self._lost_at_failure = 0
        self._last_loss_s = -math.inf
        self._rotation_failing = False
        self._cut = False  # a cut line could not be truncated away: start the next on its own
        self._can_reserve = True  # False once the file system refused fallocate
        self._thread: threading.Thread | None = None
        self._started = False  # before ``start`` lines queue and the log is not failing

    # ------------------------------------------------------------------ life
    def start(self, must_open: bool = True) -> None:
        """Create the directory, open the file, start the writer. ``must_open``: raise
        OutputError with the path if impossible; else log one ERROR line, count every line as
        lost until the file can be opened (retried with each batch) and go on."""
        try:
            self._open()
        except OSError as err:
            if must_open:
                raise OutputError(
                    f"feature_log.directory = {str(self.directory)!r}: cannot write "
                    f"{self.path}: {_why(err)}"
                ) from None
            self._fail(0, f"cannot open it: {_why(err)}")
        self._started = True
        self._thread = threading.Thread(target=self._run, name="feature-log", daemon=True)
        self._thread.start()
        if self._fd is not None:
            log.info("feature log: %s (flush %s)", self.path, self.cfg.flush)

    def close(self, timeout_s: float = 2.0) -> None:
        """Write everything queued, then close the file. A writer still busy after
        ``timeout_s`` (a stalled disk, a frozen process) closes the file itself once done:
        a descriptor closed under it could be reused by the next open (a reload's new log)
        and the old writer's lines would land in the new file."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout_s)
            if thread.is_alive():
                log.warning("feature log: %s still writing after %.1f s; it closes the file "
                            "when done", self.path, timeout_s)
                return
        self._close_fd()

    def health(self) -> LogHealth:
        """Failing (cannot write now, or lost a line in the last ``FAILED_HOLD_S``), the lines
        lost so far (of them, processed frames'), and whether the file is open (not started
        yet: it only queues, a reload's handover). Cheap: read every loop tick."""
        failing = (self._failing or self._rotation_failing
                   or time.monotonic() - self._last_loss_s < FAILED_HOLD_S)
        return LogHealth(failing, self.lost_lines, self._fd is not None or not self._started,
                         lost_frame_lines=self.lost_frame_lines)

    # ------------------------------------------------------------------ producers (loop)
    def append(self, fv: FeatureVector, frame: bool = True) -> None:
        """Queue the (immutable) vector; the writer thread serialises it, not the loop.
        ``frame``: the vector of a processed frame (False: a heartbeat), counted apart."""
        self._put(fv if frame else (fv,))

    def append_event(self, event: str, counts: bool = False, **data: Any) -> None:
        """A non-frame record (reload, source lost/back, start, stop) in the same file.
        ``counts``: with the log's own counts of the lines before it (written, lost, lost
        frames), taken when it is written (the stop record: an audit can check the file);
        ``lost_before``: (lines, frame lines) lost by the logs a reload replaced, added to
        give the daemon's life-long ``log_lines_lost_total`` and
        ``log_frame_lines_lost_total``."""
        before = data.pop("lost_before", None)
        rec = {"event": event, "wall_time_s": time.time(), **data}
        if not counts:
            self._put((json.dumps(rec, separators=(",", ":"), default=str) + "\n").encode())
            return

        def late() -> bytes:
            full = {**rec, "log_lines_written": self.written_lines,
                    "log_lines_lost": self.lost_lines,
                    "log_frame_lines_lost": self.lost_frame_lines}
            if before is not None:
                full["log_lines_lost_total"] = int(before[0]) + self.lost_lines
                full["log_frame_lines_lost_total"] = int(before[1]) + self.lost_frame_lines
            return (json.dumps(full, separators=(",", ":"), default=str) + "\n").encode()

        self._put(late)

    def _put(self, line: _Item) -> None:
        with self._cond:
            if len(self._queue) >= MAX_QUEUED_LINES:
                gone = self._queue.popleft()
                self._overflow += 1
                self._overflow_frames += isinstance(gone, FeatureVector)
            self._queue.append(line)
            if self.cfg.flush == "every_frame":
                self._cond.notify()

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        every_frame = self.cfg.flush == "every_frame"
        next_flush_s = time.monotonic() + 1.0
        while True:
            with self._cond:
                if every_frame:
                    while not self._queue and not self._closing:
                        self._cond.wait(0.5)
                else:
                    while not self._closing and (now := time.monotonic()) < next_flush_s:
                        self._cond.wait(next_flush_s - now)
                    next_flush_s = time.monotonic() + 1.0
                batch = list(self._queue)
                self._queue.clear()
                overflow, overflow_frames = self._overflow, self._overflow_frames
                self._overflow = self._overflow_frames = 0
                closing = self._closing
            if overflow:
                self._fail(overflow, "the queue overflowed (the disk is too slow)",
                           frames=overflow_frames)
            if batch:
                self._write(batch)
            if closing:
                self._close_fd()
                return

    def _serialise(self, items: list[_Item]
                   ) -> list[tuple[bytes, bool]]:
        """(line, is a processed frame's vector) for each item; unserialisable ones counted."""
        lines = []
        for item in items:
            if isinstance(item, bytes):
                lines.append((item, False))
                continue
            if callable(item):  # not reached: _write makes these lines itself
                lines.append((item(), False))
                continue
            fv = item[0] if isinstance(item, tuple) else item
            try:
                beat = isinstance(item, tuple)
                lines.append((vector_line(fv, self.cfg.contours, heartbeat=beat), not beat))
            except (TypeError, ValueError) as err:  # a value JSON cannot hold: count, go on
                self._count_lost(1, frames=int(not isinstance(item, tuple)))
                log.warning("feature log: frame %s not logged: %s", fv.seq, err)
        return lines

    def _write(self, items: list[_Item]) -> None:
        """Write a batch; a line made at write time sees the counts of every line before it."""
        pending: list[_Item] = []
        for item in items:
            if callable(item):
                self._write_lines(self._serialise(pending))
                pending = [item()]
            else:
                pending.append(item)
        self._write_lines(self._serialise(pending))

    def _write_lines(self, lines: list[tuple[bytes, bool]]) -> None:
        while lines:
            if self._fd is None:
                try:
                    self._open()
                except OSError as err:
                    self._fail_lines(lines, f"cannot open it: {_why(err)}")
                    return
            chunk = self._chunk(lines)
            try:
                self._write_chunk(chunk)
            except _WriteFailedError as err:
                self._wrote(chunk[:err.written])
                self._fail_lines(chunk[err.written:], _why(err.err))
                lines = lines[len(chunk):]
                continue
            if self._vanished():  # written into a file no longer reachable: write it again
                log.warning("feature log: %s vanished (deleted, or its directory removed); "
                            "starting it again", self.path)
                self._close_fd()
                continue
            self._wrote(chunk)
            lines = lines[len(chunk):]

    def _chunk(self, lines: list[tuple[bytes, bool]]) -> list[tuple[bytes, bool]]:
        """The lines that fit before the next rotation (rotating first if due)."""
        if self._size > 0 and self._size + len(lines[0][0]) > self.cfg.max_bytes:
            self._rotate()
        room = self.cfg.max_bytes - self._size
        n, used = 0, 0
        for line, _ in lines:
            if n and used + len(line) > room and not self._rotation_failing:
                break
            n, used = n + 1, used + len(line)
        return lines[:n]

    def _write_chunk(self, chunk: list[tuple[bytes, bool]]) -> None:
        """Write whole lines: the room for them reserved first (on a full disk the lines that
        fit, then _WriteFailedError); where it cannot be reserved, a cut line truncated away."""
        assert self._fd is not None
        lead = b"\n" if self._cut else b""
        fit = self._reserved(chunk, len(lead))
        if fit is not None and fit[0] < len(chunk):
            n, err = fit
            if n:
                self._write_chunk(chunk[:n])
            raise _WriteFailedError(err, n)
        data = lead + b"".join(line for line, _ in chunk)
        start, done = self._size, 0
        try:
            while done < len(data):
                done += os.write(self._fd, memoryview(data)[done:])
        except OSError as err:
            keep, whole = (1 if self._cut and done else 0), 0
            for line, _ in chunk:
                if keep + len(line) > done:
                    break
                keep, whole = keep + len(line), whole + 1
            if keep < done:
                try:
                    os.ftruncate(self._fd, start + keep)
                    self._cut = False
                except OSError:
                    self._cut = True
                    keep = done
            elif self._cut and keep:
                self._cut = False
            self._size = start + keep
            raise _WriteFailedError(err, whole) from None
        self._cut = False
        self._size = start + len(data)

    def _reserved(self, chunk: list[tuple[bytes, bool]], lead: int
                  ) -> tuple[int, OSError | None] | None:
        """``lines_that_fit`` at the file's end; None once the file system refused."""
        if not self._can_reserve:
            return None
        assert self._fd is not None
        fit = lines_that_fit(self._fd, self._size, [len(line) for line, _ in chunk], lead)
        if isinstance(fit, OSError):
            self._can_reserve = False
            log.info("feature log: %s cannot reserve room (%s); a line cut by a full disk "
                     "is truncated away", self.directory, _why(fit))
            return None
        return fit

    def _wrote(self, chunk: list[tuple[bytes, bool]]) -> None:
        if not chunk:
            return
        with self._cond:
            self.written_lines += len(chunk)
        if self._failing:
            self._failing = False
            log.info("feature log: writing to %s again; %d lines lost meanwhile", self.path,
                     self.lost_lines - self._lost_at_failure)

    def _fail_lines(self, lines: list[tuple[bytes, bool]], why: str) -> None:
        self._fail(len(lines), why, frames=sum(f for _, f in lines))

    def _count_lost(self, n: int, frames: int) -> None:
        with self._cond:
            self.lost_lines += n
            self.lost_frame_lines += frames
        self._last_loss_s = time.monotonic()

    def _fail(self, n: int, why: str, frames: int = 0) -> None:
        """Count ``n`` lost lines; the first of an outage is one ERROR line."""
        if not self._failing:
            self._failing = True
            self._lost_at_failure = self.lost_lines
            log.error("feature log: cannot write %s: %s; tracking goes on, lines are counted "
                      "as lost (LOG_FAILED) until it can", self.path, why)
        self._count_lost(n, frames)

    # ------------------------------------------------------------------ the file
    def _open(self) -> None:
        """Open (create) the file for appending; the directory's parents must exist once the
        daemon runs (a vanished mount is not made again on the disk beneath)."""
        if not self._started:
            self.directory.mkdir(parents=True, exist_ok=True)
        else:
            self.directory.mkdir(exist_ok=True)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o666)
        st = os.fstat(fd)
        self._fd, self._ident, self._size = fd, (st.st_dev, st.st_ino), st.st_size

    def _close_fd(self) -> None:
        with self._cond:  # the writer (at its end) and close() may both come here
            fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)

    def _vanished(self) -> bool:
        try:
            st = os.stat(self.path)
        except OSError:
            return True
        return (st.st_dev, st.st_ino) != self._ident

    def _rotate(self) -> None:
        """Rename the full file away and open a new one. A rename that fails (one ERROR line,
        LOG_FAILED up, tried again at the next line) keeps the current file growing: nothing
        is lost, the size bound is exceeded until it works again."""
        try:
            if self.cfg.backups > 0:
                for i in range(self.cfg.backups - 1, 0, -1):
                    src = self.path.with_name(f"{FILE_NAME}.{i}")
                    if src.exists():
                        os.replace(src, self.path.with_name(f"{FILE_NAME}.{i + 1}"))
                os.replace(self.path, self.path.with_name(f"{FILE_NAME}.1"))
            else:
                os.unlink(self.path)
        except OSError as err:
            if not self._rotation_failing:
                self._rotation_failing = True
                log.error("feature log: cannot rotate %s: %s; it grows past max_bytes "
                          "(LOG_FAILED) until it can", self.path, _why(err))
            return
        if self._rotation_failing:
            self._rotation_failing = False
            log.info("feature log: rotating %s again", self.path)
        self._close_fd()
        with contextlib.suppress(OSError):  # else the next chunk finds no file: counted there
            self._open()


# --------------------------------------------------------------------------- the driver
class FeatureLogConfig(Section):
    """``[feature_log]``: the JSON-lines audit log."""

    enabled: bool = True
    directory: str = "out/features"
    max_bytes: int = Field(20_000_000, ge=4096)
    backups: int = Field(10, ge=0)
    flush: Literal["every_frame", "every_second"] = "every_second"
    contours: bool = Field(False, description="also log contour points (about 10 kB a frame)")


class FeatureLogOutput(OutputBase):
    """The feature log as an output: every processed frame's vector, heartbeats only where
    the flags changed (a frozen source is one line, not 25 a second), and service events."""

    name = "feature_log"

    def __init__(self, cfg: FeatureLogConfig) -> None:
        self.log = FeatureLog(cfg)
        self._flags: StatusFlags | None = None

    def start(self, commands: Any) -> None:
        """Never refuses the daemon's start: an unwritable directory is one ERROR line, the
        LOG_FAILED bit and lines counted as lost until it can be written."""
        self.log.start(must_open=False)

    def publish(self, fv: FeatureVector) -> None:
        self.log.append(fv)
        self._flags = fv.flags

    def publish_heartbeat(self, fv: FeatureVector) -> None:
        if fv.flags != self._flags:
            self.log.append(fv, frame=False)
            self._flags = fv.flags

    def event(self, name: str, fields: dict[str, Any]) -> None:
        self.log.append_event(name, counts=name == "stop", **fields)

    def log_health(self) -> LogHealth:
        return self.log.health()

    def stop(self) -> None:
        self.log.close()


def _build(cfg: FeatureLogConfig, ctx: OutputContext) -> FeatureLogOutput | None:
    return FeatureLogOutput(cfg) if cfg.enabled else None


#: first in the fan-out: opened before the network outputs, so its start event comes first
#: a reload starts the new log beside the old one and swaps only once the new file is open
#: a reload in the same directory builds the new log at once (it queues) and opens it once the
#: old one is closed: one writer per file, no line missed
DRIVER = OutputDriver("feature_log", FeatureLogConfig, _build, order=0,
                      restore_on_failure=False, keep_old_until_open=True,
                      queues_before_start=True)
