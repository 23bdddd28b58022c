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
(SIGTERM) everything queued is written. If the disk fails, one ERROR line is logged, the lines
that could not be written are counted in ``lost_lines`` and the loop goes on.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from daemon.config import Section
from daemon.errors import OutputError
from daemon.features import FeatureVector, StatusFlags
from daemon.outputs import OutputBase
from daemon.registry import OutputContext, OutputDriver

log = logging.getLogger(__name__)

FILE_NAME = "features.jsonl"
#: lines queued before the oldest are given up (about 4 minutes at 25 fps)
MAX_QUEUED_LINES = 6000


def vector_line(fv: FeatureVector, contours: bool = False) -> bytes:
    """One JSON line for ``fv`` (contour points only when asked: they are most of the size)."""
    if not contours and any(t.contour_px is not None for t in fv.targets):
        # drop the points before serialising: copying them is most of the cost
        fv = dataclasses.replace(
            fv, targets=tuple(dataclasses.replace(t, contour_px=None) for t in fv.targets)
        )
    d = fv.to_json_dict()
    if not contours:
        for t in d["targets"]:
            t.pop("contour_px", None)
    return (json.dumps(d, separators=(",", ":"), allow_nan=False) + "\n").encode()


class FeatureLog:
    """Appends JSON lines to a size-rotated file through a writer thread."""

    def __init__(self, cfg: FeatureLogConfig) -> None:
        self.cfg = cfg
        self.directory = Path(cfg.directory)
        self.path = self.directory / FILE_NAME
        self.lost_lines = 0
        self.written_lines = 0
        self._queue: deque[bytes | FeatureVector] = deque()
        self._cond = threading.Condition()
        self._closing = False
        self._file: Any = None
        self._size = 0
        self._failed = False
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ life
    def start(self) -> None:
        """Create the directory and open the file; OutputError with the path if impossible."""
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "ab")  # noqa: SIM115 (kept open by the writer)
            self._size = self._file.tell()
        except OSError as err:
            raise OutputError(
                f"feature_log.directory = {str(self.directory)!r}: cannot write "
                f"{self.path}: {err.strerror or err}"
            ) from None
        self._thread = threading.Thread(target=self._run, name="feature-log", daemon=True)
        self._thread.start()
        log.info("feature log: %s (flush %s)", self.path, self.cfg.flush)

    def close(self, timeout_s: float = 2.0) -> None:
        """Write everything queued, then close the file."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        if self._file is not None:
            with contextlib.suppress(OSError):
                self._file.close()
            self._file = None

    # ------------------------------------------------------------------ producers (loop)
    def append(self, fv: FeatureVector) -> None:
        """Queue the (immutable) vector; the writer thread serialises it, not the loop."""
        self._put(fv)

    def append_event(self, event: str, **data: Any) -> None:
        """A non-frame record (reload, source lost/back, start, stop) in the same file."""
        rec = {"event": event, "wall_time_s": time.time(), **data}
        self._put((json.dumps(rec, separators=(",", ":"), default=str) + "\n").encode())

    def _put(self, line: bytes | FeatureVector) -> None:
        with self._cond:
            if len(self._queue) >= MAX_QUEUED_LINES:
                self._queue.popleft()
                self.lost_lines += 1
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
                closing = self._closing
            if batch:
                self._write(batch)
            if closing:
                return

    def _write(self, items: list[bytes | FeatureVector]) -> None:
        if self._file is None:
            self.lost_lines += len(items)
            return
        lines = []
        for item in items:
            if isinstance(item, bytes):
                lines.append(item)
                continue
            try:
                lines.append(vector_line(item, self.cfg.contours))
            except (TypeError, ValueError) as err:  # a value JSON cannot hold: count, go on
                self.lost_lines += 1
                log.warning("feature log: frame %s not logged: %s", item.seq, err)
        try:
            for line in lines:
                if self._size > 0 and self._size + len(line) > self.cfg.max_bytes:
                    self._rotate()
                self._file.write(line)
                self._size += len(line)
                self.written_lines += 1
            self._file.flush()
            self._failed = False
        except OSError as err:
            self.lost_lines += len(lines)
            if not self._failed:
                log.error("feature log: cannot write %s: %s", self.path, err.strerror or err)
            self._failed = True

    def _rotate(self) -> None:
        self._file.close()
        if self.cfg.backups > 0:
            for i in range(self.cfg.backups - 1, 0, -1):
                src = self.path.with_name(f"{FILE_NAME}.{i}")
                if src.exists():
                    os.replace(src, self.path.with_name(f"{FILE_NAME}.{i + 1}"))
            os.replace(self.path, self.path.with_name(f"{FILE_NAME}.1"))
        self._file = open(self.path, "wb")  # noqa: SIM115
        self._size = 0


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
        self.log.start()

    def publish(self, fv: FeatureVector) -> None:
        self.log.append(fv)
        self._flags = fv.flags

    def publish_heartbeat(self, fv: FeatureVector) -> None:
        if fv.flags != self._flags:
            self.publish(fv)

    def event(self, name: str, fields: dict[str, Any]) -> None:
        self.log.append_event(name, **fields)

    def stop(self) -> None:
        self.log.close()


def _build(cfg: FeatureLogConfig, ctx: OutputContext) -> FeatureLogOutput | None:
    return FeatureLogOutput(cfg) if cfg.enabled else None


#: first in the fan-out: opened before the network outputs, so its start event comes first
DRIVER = OutputDriver("feature_log", FeatureLogConfig, _build, order=0,
                      restore_on_failure=False)
