"""Pictures for the calibration: image files, video files (every frame), or N frames grabbed
from the configured frame source. Every failure is a CalibrationError (or SourceError from a
driver) naming the file or the source."""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

# FFmpeg's own lines for damaged frames stay quiet, as in daemon.drivers.video
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "8")

import cv2  # noqa: E402
import numpy as np

from daemon import sources
from daemon.config import SettingsBase as Settings
from daemon.errors import CalibrationError
from daemon.frames import FrameSource

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = frozenset({".png", ".pgm", ".ppm", ".bmp", ".tif", ".tiff", ".jpg", ".jpeg"})
VIDEO_SUFFIXES = frozenset({".avi", ".mp4", ".mkv", ".mov", ".m4v", ".mpg", ".mpeg", ".webm"})


@dataclass(frozen=True)
class InputFrame:
    """One picture to measure and where it came from (for messages and reports)."""

    image: np.ndarray
    label: str


def load_paths(paths: list[str], max_frames_per_video: int | None = None) -> list[InputFrame]:
    """Every picture in ``paths``: image files, video files (all frames, or the first
    ``max_frames_per_video``) and folders (their image files in name order). A file with an
    unknown suffix is tried as an image, then as a video."""
    out: list[InputFrame] = []
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            try:
                files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
            except OSError as err:
                raise CalibrationError(f"{p}: cannot list: {err.strerror or err}") from None
            if not files:
                raise CalibrationError(f"{p}: folder holds no image files")
            out.extend(read_image(f) for f in files)
        elif p.suffix.lower() in VIDEO_SUFFIXES:
            out.extend(read_video(p, max_frames_per_video))
        elif p.suffix.lower() in IMAGE_SUFFIXES or not p.is_file():
            out.append(read_image(p))
        else:
            try:
                out.append(read_image(p))
            except CalibrationError:
                frames = _try_video(p, max_frames_per_video)
                if not frames:
                    raise
                out.extend(frames)
    return out


def read_image(path: Path) -> InputFrame:
    """One image file, as decoded (gray, colour or 16-bit; reduced to gray later)."""
    if not path.exists():
        raise CalibrationError(f"{path}: no such file")
    if not path.is_file():
        raise CalibrationError(f"{path}: not a file")
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as err:
        raise CalibrationError(f"{path}: cannot read: {err.strerror or err}") from None
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise CalibrationError(f"{path}: cannot read as an image (not a picture, or damaged)")
    return InputFrame(image, path.name)


def read_video(path: Path, max_frames: int | None) -> list[InputFrame]:
    """Every frame of a video file (OpenCV / FFmpeg decoding), or the first ``max_frames``."""
    if not path.is_file():
        raise CalibrationError(f"{path}: no such file")
    frames = _try_video(path, max_frames)
    if frames is None:
        raise CalibrationError(f"{path}: cannot open as a video (not a video, or damaged)")
    if not frames:
        raise CalibrationError(f"{path}: video holds no readable frame")
    return frames


def _try_video(path: Path, max_frames: int | None) -> list[InputFrame] | None:
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            return None
        frames: list[InputFrame] = []
        while max_frames is None or len(frames) < max_frames:
            ok, image = cap.read()
            if not ok or image is None:
                break
            frames.append(InputFrame(image, f"{path.name}#{len(frames)}"))
        return frames
    finally:
        cap.release()


# --------------------------------------------------------------------------- live source
def build_source(settings: Settings) -> FrameSource:
    """The configured frame source, from the daemon's one source factory (the registry's
    driver of ``source.kind``). Played as fast as read: a calibration needs no pacing."""
    source, _ = sources.build_source(settings, paced=False)
    return source


def grab_frames(settings: Settings, n: int, timeout_s: float | None = None) -> list[InputFrame]:
    """``n`` frames from the configured source (fewer if a finite source ends first).

    Frames a driver marks bad (``meta["bad"]``) are skipped. No frame within ``timeout_s``
    (default a few seconds plus two frame periods per frame asked for) is an error.
    """
    if n < 1:
        raise CalibrationError(f"--frames {n}: need at least 1 frame")
    if timeout_s is None:
        timeout_s = 5.0 + 2.0 * n / 25.0
    src = build_source(settings)
    frames: list[InputFrame] = []
    skipped = 0
    src.open()
    try:
        deadline_s = time.monotonic() + timeout_s
        while len(frames) < n:
            left_s = deadline_s - time.monotonic()
            if left_s <= 0:
                break
            try:
                frame = src.read(min(left_s, 1.0))
            except EOFError:
                break
            if frame is None:
                continue
            if frame.meta.get("bad"):
                skipped += 1
                continue
            frames.append(InputFrame(frame.image, f"{src.name} frame {frame.seq}"))
    finally:
        src.close()
    if skipped:
        log.warning("%s: skipped %d bad frame(s)", src.name, skipped)
    if not frames:
        raise CalibrationError(
            f"source {src.name}: no usable frame within {timeout_s:.0f} s"
            + (f" ({skipped} bad)" if skipped else "")
        )
    if len(frames) < n:
        log.warning("%s: ended after %d of %d frames", src.name, len(frames), n)
    return frames
