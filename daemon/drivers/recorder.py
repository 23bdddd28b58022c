"""Recording: the raw frames (lossless PNG) with their timestamps and features, for replay.

Layout of a recording directory (``sonotrackd replay DIR`` plays the PNGs in name order)::

    frame_00000000.png ...   every recorded frame, 8-bit gray, exactly as the tracker got it
    frames.jsonl             one line per published vector: frame file (or null), source seq,
                             capture and wall times, frames dropped from the recording so far,
                             and the FeatureVector (``to_json_dict``)
    recording.json           format, start and stop times, totals

The loop only puts (frame, vector) on a bounded queue (``max_queue_frames``); a writer thread
encodes and writes. When the disk is slow the queue fills and frames are dropped *from the
recording* (counted, logged), never from tracking; when the disk is full (or any write fails)
the frame is dropped, the partial file removed, and writing is retried at most once a second
until it works again. A directory that already holds a recording is never written over: the
new one goes into a ``session-<time>`` folder inside it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pydantic import Field

from daemon.commands import CommandQueue
from daemon.config import Section
from daemon.errors import OutputError
from daemon.features import FeatureVector
from daemon.frames import Frame
from daemon.outputs import OutputBase, RecordingStats
from daemon.registry import OutputContext, OutputDriver

log = logging.getLogger("sonotrack.recorder")

FORMAT = "sonotrack-recording"
FORMAT_VERSION = 1
INDEX_NAME = "frames.jsonl"
META_NAME = "recording.json"
PNG_COMPRESSION = 1  # fastest zlib level: lossless all the same
RETRY_AFTER_ERROR_S = 1.0
DROP_LOG_EVERY_S = 5.0

_STOP = object()


def frame_name(index: int) -> str:
    return f"frame_{index:08d}.png"


def session_directory(base: Path) -> Path:
    """``base`` itself if it holds no recording yet, else a new ``session-<time>`` inside."""
    if not (base / META_NAME).exists() and not any(base.glob("frame_*.png")):
        return base
    stamp = time.strftime("%Y%m%d-%H%M%S")
    cand = base / f"session-{stamp}"
    n = 1
    while cand.exists():
        n += 1
        cand = base / f"session-{stamp}-{n}"
    return cand


class Recorder(OutputBase):
    """Output recording frames and features into a directory, from its own writer thread."""

    name = "recorder"

    def __init__(self, directory: str | Path, max_queue_frames: int = 50) -> None:
        if max_queue_frames < 1:
            raise ValueError("max_queue_frames must be at least 1")
        self.base = Path(directory)
        self.directory = self.base  # the session directory, set by start()
        self.max_queue_frames = max_queue_frames
        self._q: queue.Queue[Any] = queue.Queue(maxsize=max_queue_frames)
        self._thread: threading.Thread | None = None
        self._active = False
        self._last_fv: FeatureVector | None = None
        # counters: written by the writer thread (except queue drops), read anywhere
        self.frames_written = 0
        self.dropped_queue_full = 0  # counted by the loop's thread only
        self.dropped_write_error = 0  # counted by the writer thread only
        self.lines_written = 0
        self.lines_lost = 0
        self.last_error = ""
        self._last_drop_log_s = 0.0
        self._index_fd: int | None = None
        self._index_size = 0
        self._failing_since_s: float | None = None
        self._started_wall_s = 0.0

    # ------------------------------------------------------------------ Output interface
    def start(self, commands: CommandQueue | None = None) -> None:
        """Create the session directory and start the writer; OutputError if impossible."""
        if self._active:
            return
        try:
            self.base.mkdir(parents=True, exist_ok=True)
            self.directory = session_directory(self.base)
            self.directory.mkdir(parents=True, exist_ok=True)
            self._index_fd = os.open(
                self.directory / INDEX_NAME, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644
            )
        except OSError as err:
            raise OutputError(
                f"recorder: cannot record into {self.base}: {err.strerror or err}"
            ) from None
        self._index_size = os.fstat(self._index_fd).st_size
        self._started_wall_s = time.time()
        self._write_meta(final=False)
        self._active = True
        self._thread = threading.Thread(target=self._run, name="sonotrack-recorder")
        self._thread.start()
        log.info("recording into %s (queue of %d frames)", self.directory, self.max_queue_frames)

    def publish_frame(self, frame: Frame, fv: FeatureVector) -> None:
        """Queue the frame and its features; a full queue drops the frame (never blocks)."""
        self._last_fv = fv
        self._offer((frame, fv))

    def publish(self, fv: FeatureVector) -> None:
        """Queue a vector without a frame (a heartbeat); the one just given with its frame is
        not written twice."""
        if fv is self._last_fv:
            return
        self._last_fv = fv
        self._offer((None, fv))

    def stop(self) -> None:
        """Stop taking frames; the writer finishes what is queued in the background (use
        ``join`` to wait). Idempotent; never blocks the caller."""
        if not self._active:
            return
        self._active = False
        threading.Thread(target=self._put_stop, name="sonotrack-recorder-stop", daemon=True).start()

    def join(self, timeout_s: float | None = None) -> bool:
        """Wait for the writer to finish; True when it has."""
        t = self._thread
        if t is None:
            return True
        t.join(timeout_s)
        return not t.is_alive()

    @property
    def frames_dropped(self) -> int:
        """Frames left out of the recording (queue full or write failed)."""
        return self.dropped_queue_full + self.dropped_write_error

    def recording_stats(self) -> RecordingStats:
        return self.stats()

    def stats(self) -> RecordingStats:
        return RecordingStats(
            active=self._active,
            directory=str(self.directory),
            frames_written=self.frames_written,
            frames_dropped=self.frames_dropped,
            queued=self._q.qsize(),
            last_error=self.last_error,
        )

    # ------------------------------------------------------------------ loop side
    def _offer(self, item: tuple[Frame | None, FeatureVector]) -> None:
        if not self._active:
            return
        try:
            self._q.put_nowait(item)
        except queue.Full:
            if item[0] is not None:
                self.dropped_queue_full += 1
                self._log_drop("disk too slow: recording queue full")

    def _log_drop(self, why: str) -> None:
        now = time.monotonic()
        if now - self._last_drop_log_s >= DROP_LOG_EVERY_S:
            self._last_drop_log_s = now
            log.warning(
                "recording %s: %s; %d frame(s) dropped from the recording so far "
                "(tracking is not affected)",
                self.directory,
                why,
                self.frames_dropped,
            )

    def _put_stop(self) -> None:
        self._q.put(_STOP)  # blocks this helper thread only, until the writer makes room

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        try:
            while True:
                item = self._q.get()
                if item is _STOP:
                    break
                frame, fv = item
                try:
                    self._write(frame, fv)
                except Exception as err:  # a bug must not kill the writer and fill the queue
                    self.dropped_write_error += frame is not None
                    self.last_error = f"{type(err).__name__}: {err}"
                    log.exception("recording: frame not written")
        finally:
            if self._index_fd is not None:
                os.close(self._index_fd)
                self._index_fd = None
            self._write_meta(final=True)
            log.info(
                "recording %s closed: %d frames written, %d dropped",
                self.directory,
                self.frames_written,
                self.frames_dropped,
            )

    def _write(self, frame: Frame | None, fv: FeatureVector) -> None:
        now = time.monotonic()
        if self._failing_since_s is not None and now - self._failing_since_s < RETRY_AFTER_ERROR_S:
            if frame is not None:  # still failing: drop without trying (no CPU on a full disk)
                self.dropped_write_error += 1
            else:
                self.lines_lost += 1
            return
        name: str | None = None
        if frame is not None:
            name = frame_name(self.frames_written)
            if not self._write_png(self.directory / name, frame.image):
                self.dropped_write_error += 1
                return
        line = {
            "file": name,
            "seq": fv.seq if frame is None else frame.seq,
            "t_capture_s": fv.t_capture_s if frame is None else frame.t_capture_s,
            "t_publish_s": fv.t_publish_s,
            "wall_time_s": fv.wall_time_s,
            "recording_dropped": self.frames_dropped,
            "features": fv.to_json_dict(),
        }
        if self._append_line(line):
            if name is not None:
                self.frames_written += 1
            self._recovered()
        elif name is not None:
            _unlink(self.directory / name)  # a frame without its line is no use for replay
            self.dropped_write_error += 1
        else:
            self.lines_lost += 1

    def _write_png(self, path: Path, image: np.ndarray) -> bool:
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
        if not ok:
            self._failed(path, "PNG encoding failed")
            return False
        part = path.with_name(path.name + ".part")
        try:
            with open(part, "wb") as f:
                f.write(buf.tobytes())
            os.replace(part, path)  # the replay never sees a half-written frame
        except OSError as err:
            _unlink(part)
            self._failed(path, err.strerror or str(err))
            return False
        return True

    def _append_line(self, line: dict[str, Any]) -> bool:
        data = (json.dumps(_finite(line), separators=(",", ":")) + "\n").encode()
        fd = self._index_fd
        assert fd is not None
        try:
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
        except (OSError, ValueError) as err:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, self._index_size)  # no half line left behind
            self._failed(self.directory / INDEX_NAME, getattr(err, "strerror", None) or str(err))
            return False
        self._index_size += len(data)
        self.lines_written += 1
        return True

    def _failed(self, path: Path, why: str) -> None:
        first = self._failing_since_s is None
        self._failing_since_s = time.monotonic()
        self.last_error = f"{path.name}: {why}"
        if first:
            log.error(
                "recording: cannot write %s: %s; frames are dropped from the recording until "
                "it works again (tracking is not affected)",
                path,
                why,
            )

    def _recovered(self) -> None:
        if self._failing_since_s is not None:
            self._failing_since_s = None
            log.info(
                "recording %s: writing again (%d frames dropped so far)",
                self.directory,
                self.frames_dropped,
            )

    def _write_meta(self, final: bool) -> None:
        meta: dict[str, Any] = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "frames": "frame_%08d.png, 8-bit gray PNG, lossless",
            "index": INDEX_NAME,
            "started_wall_s": self._started_wall_s,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(self._started_wall_s)),
        }
        if final:
            meta.update(
                stopped_wall_s=time.time(),
                frames_written=self.frames_written,
                frames_dropped=self.frames_dropped,
                dropped_queue_full=self.dropped_queue_full,
                dropped_write_error=self.dropped_write_error,
            )
        path = self.directory / META_NAME
        tmp = path.with_name(META_NAME + ".part")
        try:
            tmp.write_text(json.dumps(meta, indent=1) + "\n")
            os.replace(tmp, path)
        except OSError as err:
            _unlink(tmp)
            log.warning("recording: cannot write %s: %s", path, err.strerror or err)


def _finite(obj: Any) -> Any:
    """NaN and infinities as null: the index stays standard JSON."""
    if isinstance(obj, float):
        return obj if obj == obj and abs(obj) != float("inf") else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def _unlink(path: Path) -> None:
    with contextlib.suppress(OSError):
        path.unlink()


# --------------------------------------------------------------------------- the driver
#: recording folder when StartRecording names none and record.directory is empty
DEFAULT_RECORD_DIR = "out/record"


class RecordConfig(Section):
    """``[record]``: where recordings go (a StartRecording command may name another place)."""

    directory: str = ""
    max_queue_frames: int = Field(50, ge=1)


def _build(cfg: RecordConfig, ctx: OutputContext) -> Recorder:
    return Recorder(ctx.record_dir or cfg.directory or DEFAULT_RECORD_DIR,
                    max_queue_frames=cfg.max_queue_frames)


DRIVER = OutputDriver("record", RecordConfig, _build, order=90, recording=True)
