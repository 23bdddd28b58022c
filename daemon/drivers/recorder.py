"""Recording: the frames exactly as the tracker got them, their features and the loop's
journal, for a replay that gives the same numbers (``sonotrackd replay DIR``).

Layout of a recording directory::

    frames_000.mkv           every recorded frame, 8-bit gray, lossless FFV1 (the default,
                             ``record.format = "ffv1"``; ``record.container = "avi"`` too);
                             a new segment (frames_001...) when the frame size changes or
                             after a write error
    frame_00000000.png ...   instead, with ``record.format = "png"``: one PNG per frame
    frames.jsonl             in order: one line per published vector (file and index of its
                             frame, or null for a heartbeat; source seq, capture and wall
                             times, the gap in source seq before it, frames dropped from the
                             recording so far, the tracker step ``tick``, the FeatureVector
                             with each target's evolution stop and iteration count), and
                             before it one line per journal event (``{"event": ...}``: a
                             command, an acquisition submitted, taken or dropped) with the
                             frame it applied to and its ``phase`` (before or after the
                             tracker step)
    recording.json           format, start and stop times, totals, the settings in force

The loop only puts items on a queue; a writer thread encodes and writes (FFV1 in OpenCV's
FFmpeg writer, which releases the interpreter). At most ``max_queue_frames`` frames wait:
when the disk is slow, frames are dropped *from the recording* (counted, logged), never from
tracking; journal events are never dropped. When the disk is full (or any write fails) the
frame is dropped and writing is retried at most once a second until it works again (a video
segment is closed and a new one begun). A directory that already holds a recording is never
written over: the new one goes into a ``session-<time>`` folder inside it.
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
from typing import Any, Literal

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
FORMAT_VERSION = 2
INDEX_NAME = "frames.jsonl"
META_NAME = "recording.json"
PNG_COMPRESSION = 1  # fastest zlib level: lossless all the same
RETRY_AFTER_ERROR_S = 1.0
DROP_LOG_EVERY_S = 5.0
#: the container's nominal frame rate (timing is in the index; the video is just frames)
VIDEO_FPS = 25.0
#: frame write times kept for the statistics in recording.json (an hour at 25 fps)
MAX_TIMINGS = 90_000
#: heartbeat lines that may wait per frame slot of the queue
LINES_PER_FRAME_SLOT = 4

_STOP = object()


def frame_name(index: int) -> str:
    return f"frame_{index:08d}.png"


def session_directory(base: Path) -> Path:
    """``base`` itself if it holds no recording yet, else a new ``session-<time>`` inside."""
    if (not (base / META_NAME).exists() and not any(base.glob("frame_*.png"))
            and not any(base.glob("frames_*.*"))):
        return base
    stamp = time.strftime("%Y%m%d-%H%M%S")
    cand = base / f"session-{stamp}"
    n = 1
    while cand.exists():
        n += 1
        cand = base / f"session-{stamp}-{n}"
    return cand


class PngStore:
    """One PNG per frame; ``write`` returns (file, 0) or raises OSError."""

    kind = "png"

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.count = 0

    def write(self, image: np.ndarray) -> tuple[str, int]:
        name = frame_name(self.count)
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
        if not ok:
            raise OSError("PNG encoding failed")
        path = self.directory / name
        part = path.with_name(path.name + ".part")
        try:
            with open(part, "wb") as f:
                f.write(buf.tobytes())
            os.replace(part, path)  # the replay never sees a half-written frame
        except OSError:
            _unlink(part)
            raise
        self.count += 1
        return name, 0

    def undo(self, name: str) -> None:
        """The frame's line could not be written: a frame without its line is no use."""
        _unlink(self.directory / name)
        self.count -= 1

    def broken(self) -> None:
        """A write failed (nothing was kept)."""

    def close(self) -> None:
        pass


class VideoStore:
    """Lossless FFV1 segments (Matroska or AVI); ``write`` returns (segment, frame index)."""

    kind = "ffv1"

    def __init__(self, directory: Path, container: str = "mkv") -> None:
        self.directory = directory
        self.container = container
        self.segment = -1
        self._writer: cv2.VideoWriter | None = None
        self._shape: tuple[int, ...] = ()
        self._name = ""
        self._n = 0

    def _open(self, shape: tuple[int, ...]) -> None:
        self.close()
        self.segment += 1
        self._name = f"frames_{self.segment:03d}.{self.container}"
        h, w = shape[:2]
        writer = cv2.VideoWriter(str(self.directory / self._name), cv2.CAP_FFMPEG,
                                 cv2.VideoWriter_fourcc(*"FFV1"), VIDEO_FPS, (w, h), False)
        if not writer.isOpened():
            raise OSError(f"cannot open an FFV1 writer for {self._name} (OpenCV without FFmpeg?)")
        self._writer, self._shape, self._n = writer, shape, 0

    def write(self, image: np.ndarray) -> tuple[str, int]:
        if self._writer is None or image.shape != self._shape:
            self._open(image.shape)
        assert self._writer is not None
        self._writer.write(image)
        self._n += 1
        return self._name, self._n - 1

    def undo(self, name: str) -> None:
        """The frame's line could not be written: end this segment (a new one follows)."""
        self.close()

    def broken(self) -> None:
        """A write failed: end this segment (a new one follows)."""
        self.close()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None


def open_store(directory: Path, fmt: str, container: str) -> PngStore | VideoStore:
    return PngStore(directory) if fmt == "png" else VideoStore(directory, container)


class Recorder(OutputBase):
    """Output recording frames, features and the journal into a directory, from its own
    writer thread."""

    name = "recorder"

    def __init__(self, directory: str | Path, max_queue_frames: int = 50, fmt: str = "ffv1",
                 container: str = "mkv", settings: dict[str, Any] | None = None) -> None:
        if max_queue_frames < 1:
            raise ValueError("max_queue_frames must be at least 1")
        self.base = Path(directory)
        self.directory = self.base  # the session directory, set by start()
        self.max_queue_frames = max_queue_frames
        self.format, self.container, self.settings = fmt, container, settings
        self._q: queue.Queue[Any] = queue.Queue()  # frames bounded by _slots, events never
        self._slots = threading.Semaphore(max_queue_frames)
        #: heartbeat lines waiting at most (a hung disk must not grow the queue for ever)
        self._line_slots = threading.Semaphore(LINES_PER_FRAME_SLOT * max_queue_frames)
        self._store: PngStore | VideoStore | None = None
        self._thread: threading.Thread | None = None
        self._active = False
        self._last_fv: FeatureVector | None = None
        # counters: written by the writer thread (except queue drops), read anywhere
        self.frames_written = 0
        self.dropped_queue_full = 0  # counted by the loop's thread only
        self.dropped_write_error = 0  # counted by the writer thread only
        self.lines_written = 0
        self.lines_lost = 0
        self.lines_dropped_queue_full = 0  # heartbeat lines, counted by the loop's thread
        self.events_written = 0
        self.last_error = ""
        self._last_drop_log_s = 0.0
        self._index_fd: int | None = None
        self._index_size = 0
        self._failing_since_s: float | None = None
        self._started_wall_s = 0.0
        # the writer's state: events waiting for their frame, the tracker step, last seq
        self._events: list[tuple[str, dict[str, Any], str]] = []
        self._tick: dict[str, Any] | None = None
        self._last_seq: int | None = None
        self._encode_ms: list[float] = []  # per frame, for recording.json (bench/record_drops)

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
        self._store = open_store(self.directory, self.format, self.container)
        self._index_size = os.fstat(self._index_fd).st_size
        self._started_wall_s = time.time()
        self._write_meta(final=False)
        self._active = True
        self._thread = threading.Thread(target=self._run, name="sonotrack-recorder")
        self._thread.start()
        log.info("recording into %s (%s, queue of %d frames)", self.directory, self.format,
                 self.max_queue_frames)

    def publish_frame(self, frame: Frame, fv: FeatureVector) -> None:
        """Queue the frame and its features; too many frames waiting drops it (never
        blocks)."""
        self._last_fv = fv
        if not self._active:
            return
        if not self._slots.acquire(blocking=False):
            self.dropped_queue_full += 1
            self._log_drop("disk too slow: recording queue full")
            return
        self._q.put_nowait((frame, fv))

    def publish(self, fv: FeatureVector) -> None:
        """Queue a vector without a frame (a heartbeat); the one just given with its frame is
        not written twice."""
        if fv is self._last_fv:
            return
        self._last_fv = fv
        if not self._active:
            return
        if not self._line_slots.acquire(blocking=False):
            self.lines_dropped_queue_full += 1
            return
        self._q.put_nowait((None, fv))

    def record_event(self, name: str, fields: dict[str, Any]) -> None:
        """A journal note (``daemon.journal``), written with the frame it applies to."""
        if self._active:
            self._q.put_nowait((name, dict(fields)))

    def event(self, name: str, fields: dict[str, Any]) -> None:
        """A reload during the recording is noted: its replay keeps the first settings."""
        if name == "reload":
            self.record_event("reload", fields)

    def stop(self) -> None:
        """Stop taking frames; the writer finishes what is queued in the background (use
        ``join`` to wait). Idempotent; never blocks the caller."""
        if not self._active:
            return
        self._active = False
        self._q.put_nowait(_STOP)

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

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        try:
            while True:
                item = self._q.get()
                if item is _STOP:
                    break
                self._handle(item)
        finally:
            self._flush_events(None)
            if self._store is not None:
                self._store.close()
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

    def _handle(self, item: tuple[Any, Any]) -> None:
        head, body = item
        if isinstance(head, str):  # a journal note
            if "blob" in body:  # bytes (the tracker's state): a file of their own
                body = self._blob(head, body)
            if head == "tick":
                self._tick = body
            else:
                self._events.append((head, body, "after" if self._tick is not None else "before"))
            return
        try:
            self._write(head, body)
        except Exception as err:  # a bug must not kill the writer and fill the queue
            self.dropped_write_error += head is not None
            self.last_error = f"{type(err).__name__}: {err}"
            log.exception("recording: frame not written")
        finally:
            (self._slots if head is not None else self._line_slots).release()

    def _write(self, frame: Frame | None, fv: FeatureVector) -> None:
        now = time.monotonic()
        if self._failing_since_s is not None and now - self._failing_since_s < RETRY_AFTER_ERROR_S:
            if frame is not None:  # still failing: drop without trying (no CPU on a full disk)
                self.dropped_write_error += 1
                self._tick = None
            else:
                self.lines_lost += 1
            return
        if frame is None:
            self._line(None, fv)
            return
        seq = frame.seq
        self._flush_events(seq)
        assert self._store is not None
        t0 = time.perf_counter()
        try:
            name, index = self._store.write(frame.image)
            if len(self._encode_ms) < MAX_TIMINGS:
                self._encode_ms.append((time.perf_counter() - t0) * 1e3)
        except OSError as err:
            self._store.broken()
            self.dropped_write_error += 1
            self._tick = None
            self._failed(self.directory / "frames", err.strerror or str(err))
            return
        line = self._line(frame, fv, name, index)
        if line:
            self.frames_written += 1
            self._last_seq = seq
            self._recovered()
        else:
            self._store.undo(name)
            self.dropped_write_error += 1

    def _line(self, frame: Frame | None, fv: FeatureVector, name: str | None = None,
              index: int = 0) -> bool:
        """The index line of a published vector (with its frame, or a heartbeat)."""
        line: dict[str, Any] = {
            "file": name,
            "index": index if name is not None else None,
            "seq": fv.seq if frame is None else frame.seq,
            "t_capture_s": fv.t_capture_s if frame is None else frame.t_capture_s,
            "t_publish_s": fv.t_publish_s,
            "wall_time_s": fv.wall_time_s,
            "gap": (0 if frame is None or self._last_seq is None
                    else max(frame.seq - self._last_seq - 1, 0)),
            "source_dropped": fv.dropped_frames,
            "recording_dropped": self.frames_dropped,
            "tick": self._tick if frame is not None else None,
            "features": fv.to_json_dict(),
        }
        if frame is not None:
            self._tick = None
        ok = self._append_line(line)
        if not ok and frame is None:
            self.lines_lost += 1
        return ok

    def _blob(self, name: str, body: dict[str, Any]) -> dict[str, Any]:
        fields = {k: v for k, v in body.items() if k != "blob"}
        path = self.directory / f"{name}-{self.events_written:06d}.pickle"
        try:
            path.write_bytes(body["blob"])
            fields["file"] = path.name
        except OSError as err:
            self.last_error = f"{path.name}: {err.strerror or err}"
            fields["file"] = None
        return fields

    def _flush_events(self, seq: int | None) -> None:
        """Write the journal notes that applied to the frame ``seq`` (None: at the end)."""
        for name, fields, phase in self._events:
            if self._append_line({"event": name, "frame": seq, "phase": phase, **fields}):
                self.events_written += 1
        self._events = []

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
        frames = ("frames_NNN.<container>, 8-bit gray FFV1, lossless" if self.format == "ffv1"
                  else "frame_%08d.png, 8-bit gray PNG, lossless")
        meta: dict[str, Any] = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "frame_format": self.format,
            "frames": frames,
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
                events_written=self.events_written,
                lines_dropped=self.lines_lost + self.lines_dropped_queue_full,
                write_ms=_quantiles(self._encode_ms),
            )
        if self.settings is not None:
            meta["settings"] = self.settings
        path = self.directory / META_NAME
        tmp = path.with_name(META_NAME + ".part")
        try:
            tmp.write_text(json.dumps(_finite(meta), indent=1) + "\n")
            os.replace(tmp, path)
        except OSError as err:
            _unlink(tmp)
            log.warning("recording: cannot write %s: %s", path, err.strerror or err)


def _quantiles(ms: list[float]) -> dict[str, float] | None:
    """Median, p99 and max of the frame write times (encoding and writing), in ms."""
    if not ms:
        return None
    v = np.sort(np.asarray(ms))
    return {"median": float(np.median(v)), "p99": float(v[min(int(0.99 * len(v)), len(v) - 1)]),
            "max": float(v[-1])}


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
    """``[record]``: where recordings go (a StartRecording command may name another place),
    and how frames are kept: lossless FFV1 video (``container`` mkv or avi) or PNG files."""

    directory: str = ""
    max_queue_frames: int = Field(50, ge=1)
    format: Literal["ffv1", "png"] = "ffv1"
    container: Literal["mkv", "avi"] = "mkv"


def _build(cfg: RecordConfig, ctx: OutputContext) -> Recorder:
    settings = None
    with contextlib.suppress(Exception):  # the settings in force, for the replay
        settings = ctx.settings.model_dump(mode="json")
    return Recorder(ctx.record_dir or cfg.directory or DEFAULT_RECORD_DIR,
                    max_queue_frames=cfg.max_queue_frames, fmt=cfg.format,
                    container=cfg.container, settings=settings)


DRIVER = OutputDriver("record", RecordConfig, _build, order=90, recording=True)
