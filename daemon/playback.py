"""Replay a recording as the live loop ran it: the same frames, the same events at the same
frames, the same iteration limits, so the features come out the same, bit for bit.

A recording (``daemon.drivers.recorder``) holds the frames the tracker got, the published
vectors, and the loop's journal (``daemon.journal``): commands applied, acquisition jobs
submitted, taken (adopted) or dropped, and whether the tracker ran on each frame. Here the
journal is followed: a job is computed at once on the frame it was submitted with and
adopted at the frame the live loop took its result; a target the live budget cut after N
iterations is cut after N iterations again (``MultiTracker.step(iteration_limits=...)``).

A recording started while targets were tracked begins with the tracker's state (a ``state``
note and its pickle, ``daemon.journal.snapshot``), restored here with an unpickler that admits
only the tracker's classes, numpy arrays and plain containers.

What a replay cannot reproduce it says, once, on stderr: frames dropped from the recording,
a recording begun with targets already tracked but no state saved, a configuration reloaded
during it.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import pickle
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from daemon import commands as cmd
from daemon.errors import SonotrackError, SourceError
from daemon.features import StatusFlags, TargetFeatures, TargetStatus
from daemon.frames import Frame
from daemon.journal import command_from, json_lines
from daemon.status import invalid
from daemon.tracker.tracker import area_depth, compute_acquisition

log = logging.getLogger("sonotrack.replay")

META_NAME = "recording.json"  # as daemon.drivers.recorder writes them
INDEX_NAME = "frames.jsonl"
FORMAT = "sonotrack-recording"


def is_recording(path: str | Path) -> bool:
    """True when ``path`` is a directory holding a sonotrack recording."""
    p = Path(path)
    try:
        return p.is_dir() and json.loads((p / META_NAME).read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def read_meta(path: str | Path) -> dict[str, Any]:
    return json.loads((Path(path) / META_NAME).read_text())


@dataclass(slots=True)
class Entry:
    """One recorded frame with the journal events that applied to it."""

    line: dict[str, Any]
    before: list[dict[str, Any]] = field(default_factory=list)
    after: list[dict[str, Any]] = field(default_factory=list)


def entries(path: str | Path) -> Iterator[Entry]:
    """The recorded frames in order, each with its events (heartbeat lines are skipped)."""
    index = Path(path) / INDEX_NAME
    pending: list[dict[str, Any]] = []
    for _n, line in json_lines(index):
        if "event" in line:
            pending.append(line)
        elif line.get("file"):
            e = Entry(line)
            for ev in pending:
                (e.after if ev.get("phase") == "after" else e.before).append(ev)
            pending = []
            yield e


class FrameReader:
    """The images of a recording, by (file, index): PNG files or FFV1 segments read in order."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self._cap: cv2.VideoCapture | None = None
        self._file = ""
        self._next = 0

    def image(self, name: str, index: int) -> np.ndarray:
        path = self.directory / name
        if name.endswith(".png"):
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise SourceError(f"{path}: cannot read the frame")
            return img
        if name != self._file or index < self._next:
            self.close()
            self._cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
            if not self._cap.isOpened():
                raise SourceError(f"{path}: cannot open the recorded video")
            self._cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
            self._file, self._next = name, 0
        assert self._cap is not None
        img = None
        while self._next <= index:
            ok, img = self._cap.read()
            self._next += 1
            if not ok:
                raise SourceError(f"{path}: frame {index} missing (the recording is cut short)")
        assert img is not None
        return img if img.ndim == 2 else np.ascontiguousarray(img[:, :, 0])

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class RecordingSource:
    """A recording's frames as a finite ``FrameSource`` (for a replay with new seeds)."""

    def __init__(self, directory: str | Path) -> None:
        self.name = f"recording:{directory}"
        self.directory = Path(directory)
        self._reader = FrameReader(directory)
        self._entries: Iterator[Entry] | None = None

    def open(self) -> None:
        self._entries = entries(self.directory)

    def read(self, timeout_s: float) -> Frame | None:
        assert self._entries is not None
        e = next(self._entries, None)
        if e is None:
            raise EOFError
        return frame_of(e, self._reader)

    def close(self) -> None:
        self._reader.close()


def frame_of(e: Entry, reader: FrameReader) -> Frame:
    ln = e.line
    return Frame(reader.image(ln["file"], int(ln.get("index") or 0)), int(ln["seq"]),
                 float(ln["t_capture_s"]))


class Follower:
    """Applies a recording's journal to ``pipeline`` frame by frame, as the live loop did."""

    def __init__(self, pipeline: Any, auto_targets: int = 1,
                 directory: str | Path = ".") -> None:
        self.pipeline = pipeline
        self.directory = Path(directory)
        self.auto_targets = auto_targets
        self.paused = False
        self.last_image: np.ndarray | None = None
        self._jobs: dict[int, tuple[str, Any, Any]] = {}
        self.warnings: list[str] = []

    def warn(self, text: str) -> None:
        if text not in self.warnings:
            self.warnings.append(text)

    def step(self, e: Entry, frame: Frame, contour: bool) -> tuple[TargetFeatures, ...]:
        """Events before the tracker step, the step (with the recorded limits), then the
        events after it; the targets as the live loop published them."""
        live = e.line["features"]
        for ev in e.before:
            self.event(ev, frame.image)
        tick = e.line.get("tick")
        if self.paused:
            targets: tuple[TargetFeatures, ...] = tuple(
                TargetFeatures(tid, TargetStatus.IDLE, False, reason="not tracked")
                for tid in self.pipeline.targets)
        elif tick is not None and tick.get("tracked"):
            deferred = bool(tick.get("deferred"))
            self.pipeline.defer_reacquire = deferred
            targets = self.pipeline.process(frame, None, with_contour=contour,
                                            iteration_limits=budget_limits(live))
            if deferred:
                self.pipeline.take_reacquire_wanted()
        else:
            targets = ()
        for ev in e.after:
            self.event(ev, frame.image)
        self.last_image = frame.image
        flags = int(live.get("flags", 0))
        if not flags & StatusFlags.SOURCE_OK or flags & StatusFlags.PAUSED:
            targets = invalid(targets, "not valid in the live run")
        return targets

    def event(self, ev: dict[str, Any], image: np.ndarray) -> None:
        kind = ev.get("event")
        try:
            if kind == "command":
                self.command(command_from(ev))
            elif kind == "acquire_submit":
                self.submit(ev, image)
            elif kind == "acquire_taken":
                self.take(int(ev["job"]))
            elif kind == "acquire_dropped":
                self._jobs.pop(int(ev["job"]), None)
            elif kind == "auto_in_loop":
                self.pipeline.auto_acquire(image)
            elif kind == "initial_ellipse":
                self.pipeline.acquire_ellipse(image, *ev["ellipse"], int(ev["target_id"]))
            elif kind == "initial_polygon":
                self.pipeline.acquire_polygon(np.asarray(ev["polygon"]), int(ev["target_id"]))
            elif kind == "state":
                if not ev.get("file"):
                    raise ValueError("the tracker's state was not saved")
                restore(self, load_state(self.directory / ev["file"]))
            elif kind == "reload":
                self.warn("the configuration was reloaded during the recording: the replay "
                          "keeps the settings it started with")
        except (SonotrackError, ValueError, TypeError, KeyError) as err:
            self.warn(f"event {kind} at frame {ev.get('frame')} not replayed: {err}")

    def command(self, c: cmd.Command) -> None:
        p = self.pipeline
        if isinstance(c, cmd.AcquireEllipse):
            p.acquire_ellipse(self.last_image, c.cx_px, c.cy_px, c.a_px, c.b_px, c.theta_deg,
                              c.target_id)
        elif isinstance(c, cmd.Release):
            p.release(c.target_id)
        elif isinstance(c, cmd.Pause | cmd.Resume):
            self.paused = isinstance(c, cmd.Pause)
        elif isinstance(c, cmd.SelectProfile):
            p.select_profile(c.name)
        # AcquireSeed: its job's own events follow; the rest do not touch the tracking

    def submit(self, ev: dict[str, Any], image: np.ndarray) -> None:
        what, tid = ev["what"], ev.get("target_id")
        seed = tuple(ev["seed_xy"]) if ev.get("seed_xy") is not None else None
        if what == "seed":
            if self.last_image is None:
                raise ValueError("a seed before the first recorded frame")
            job = self.pipeline.seed_job(self.last_image, seed, tid)
        elif what == "auto":
            job = self.pipeline.seed_job(image, None)
        elif what == "initial":  # on the frame at hand (daemon.initialtargets)
            job = self.pipeline.seed_job(image, seed, tid)
        else:
            job = self.pipeline.reacquire_job(int(tid), image)
        if job is not None:
            self._jobs[int(ev["job"])] = (what, job, compute_acquisition(job))

    def take(self, job_id: int) -> None:
        """Adopt a job's result where the live loop took it (``Acquisitions._adopt``)."""
        got = self._jobs.pop(job_id, None)
        if got is None:
            self.warn(f"acquisition job {job_id} was submitted before the recording began")
            return
        what, job, out = got
        if what == "auto" and len(list(self.pipeline.targets)) >= self.auto_targets:
            return
        with contextlib.suppress(SonotrackError, ValueError):  # refused live too
            self.pipeline.adopt(job, out)


#: what a saved state may hold: the tracker's own classes, numpy arrays, plain containers
_SAFE_MODULES = ("daemon.tracker.",)
_SAFE_GLOBALS = {
    ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "slice"),
    ("builtins", "complex"), ("copyreg", "_reconstructor"), ("copyreg", "__newobj__"),
    ("builtins", "object"), ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
}


class _StateUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _SAFE_GLOBALS or module.startswith(_SAFE_MODULES):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"{module}.{name} is not tracker state")


def load_state(path: Path) -> dict[str, Any]:
    """A saved tracker state (SourceError when unreadable or holding anything else)."""
    try:
        state = _StateUnpickler(io.BytesIO(path.read_bytes())).load()
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError) as err:
        raise SourceError(f"{path}: not a tracker state: {err}") from None
    if not isinstance(state, dict):
        raise SourceError(f"{path}: not a tracker state")
    return state


def restore(follower: Follower, state: dict[str, Any]) -> None:
    """Put the saved state into the follower's pipeline (as the live one was then)."""
    p = follower.pipeline
    t = p.tracker
    t._targets = dict(state.get("targets") or {})
    roi = state.get("roi")
    if roi is not None:
        t._roi, t._roi_depth, t._roi_shape = roi, area_depth(roi), roi.shape
        p._roi_seen = roi
    t.reacquire_wanted = set(state.get("reacquire_wanted") or ())
    p._image_origin = tuple(state.get("image_origin") or (0.0, 0.0))
    if state.get("profile"):
        p.select_profile(state["profile"])
    follower.paused = bool(state.get("paused"))
    for job_id, what, job in state.get("jobs") or ():
        follower._jobs[int(job_id)] = (what, job, compute_acquisition(job))


def budget_limits(live: dict[str, Any]) -> dict[int, int]:
    """The targets the live budget cut, with the iterations they had: the replay's limits."""
    return {int(t["target_id"]): int(t.get("iterations") or 0)
            for t in live.get("targets", ()) if t.get("stop") == "budget"}


def follow(directory: str | Path, pipeline: Any, contour: bool = False,
           max_frames: int | None = None, warn: Any = None,
           ) -> Iterator[tuple[Frame, tuple[TargetFeatures, ...]]]:
    """Each recorded frame and the targets the replay gives for it; ``warn(text)`` is told
    once of each thing that keeps the replay from the live numbers."""
    reader = FrameReader(directory)
    f = Follower(pipeline, pipeline.settings.tracking.auto_targets, directory)
    n = 0
    try:
        for e in entries(directory):
            if max_frames is not None and n >= max_frames:
                break
            if int(e.line.get("recording_dropped") or 0):
                f.warn("frames were dropped from the recording: the replay differs after them")
            frame = frame_of(e, reader)
            n += 1
            targets = f.step(e, frame, contour)
            if n == 1 and {t["target_id"] for t in e.line["features"].get("targets", ())
                           if t["target_id"] >= 0} - set(pipeline.targets):
                f.warn("the recording began with targets already tracked: they are not "
                       "replayed until acquired again")
            yield frame, targets
    finally:
        reader.close()
        for w in f.warnings:
            (warn or log.warning)(w)
