"""Frame source for a video file or a folder of images (played in name order).

``realtime`` plays at the file's own frame rate (an image folder at ``fps``, default 25), as a
scanner would deliver it; otherwise frames come as fast as they are read. ``loop`` starts over
at the end; without it the end raises ``EOFError``.

A frame that cannot be decoded in the middle of the stream (a corrupt chunk in a file, an
unreadable image in a folder) is delivered as a ``Frame`` whose ``meta["bad"]`` says why, so
the loop reports that frame as not valid and goes on; its image is black, of the size of the
other frames. Files are decoded by OpenCV (FFmpeg); colour is reduced to gray.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

# FFmpeg prints its own lines for every damaged frame ("slice CRC mismatch ..."); a damaged
# frame is reported once, as a bad frame, so only its fatal messages pass (read by OpenCV when
# it first uses FFmpeg; set OPENCV_FFMPEG_LOGLEVEL=16 to see them again)
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "8")

import cv2  # noqa: E402
import numpy as np

from daemon.errors import SourceError
from daemon.frames import Frame

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = frozenset({".png", ".pgm", ".bmp", ".tif", ".tiff", ".jpg", ".jpeg"})
DEFAULT_FPS = 25.0
#: failed reads in a row before a file counts as ended (truncated rather than damaged)
MAX_BAD_IN_A_ROW = 4


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 HxW from what OpenCV decoded (gray, BGR or BGRA)."""
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


class VideoSource:
    """FrameSource for a video file or an image folder (see the module docstring)."""

    def __init__(
        self, path: str | Path, realtime: bool = True, loop: bool = False, fps: float | None = None
    ) -> None:
        self.path = Path(path)
        self.realtime = bool(realtime)
        self.loop = bool(loop)
        self.name = f"video:{self.path.name}"
        self._fps_override = fps
        self.fps = fps or DEFAULT_FPS
        self._cap: cv2.VideoCapture | None = None
        self._files: list[Path] | None = None
        self._index = 0  # position within the file or folder (next frame)
        self._frame_count = 0
        self._seq = 0  # frames delivered since open (continues across loops)
        self._t0_s = 0.0
        self._shape: tuple[int, int] | None = None
        self._pending: np.ndarray | None = None  # a good frame read ahead past a bad one
        self.bad_frames = 0

    # ------------------------------------------------------------------ FrameSource
    def open(self) -> None:
        self.close()
        p = self.path
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise SourceError(f"{p}: no image files ({', '.join(sorted(IMAGE_SUFFIXES))})")
            self._files = files
            self._frame_count = len(files)
            self.fps = self._fps_override or DEFAULT_FPS
        elif p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
            # one picture: decoded as an image, not through FFmpeg (which warns about colour)
            if cv2.imread(str(p), cv2.IMREAD_UNCHANGED) is None:
                raise SourceError(f"{p}: cannot be decoded as an image")
            self._files = [p]
            self._frame_count = 1
            self.fps = self._fps_override or DEFAULT_FPS
        elif p.is_file():
            self._open_file()
        elif p.exists():
            raise SourceError(f"{p}: neither a video file nor an image folder")
        else:
            raise SourceError(f"{p}: no such file or folder")
        self._index = 0
        self._seq = 0
        self._t0_s = time.monotonic()
        log.info(
            "video source %s: %d frames at %g fps (%s%s)",
            p, self._frame_count, self.fps,
            "real time" if self.realtime else "as fast as read", ", looping" if self.loop else "",
        )

    def read(self, timeout_s: float) -> Frame | None:
        if self._cap is None and self._files is None:
            raise SourceError(f"{self.path}: video source is not open")
        if self.realtime:
            due_s = self._t0_s + self._seq / self.fps
            wait_s = due_s - time.monotonic()
            if wait_s > timeout_s:
                time.sleep(max(timeout_s, 0.0))
                return None
            if wait_s > 0:
                time.sleep(wait_s)
        image, bad = self._next_image()
        if image is None:  # end of the file or folder
            if not self.loop or self._seq == 0:
                raise EOFError(f"{self.path}: end after {self._index} frames")
            self._rewind()
            image, bad = self._next_image()
            if image is None:
                raise EOFError(f"{self.path}: no frame after rewinding")
        seq = self._seq
        self._seq += 1
        meta: dict[str, object] = {"path": str(self.path), "index": self._index - 1}
        if bad:
            meta["bad"] = bad
            self.bad_frames += 1
        return Frame(image=image, seq=seq, t_capture_s=time.monotonic(), meta=meta)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        self._files = None
        self._pending = None

    # ------------------------------------------------------------------ helpers
    def _open_file(self) -> None:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"{self.path}: OpenCV cannot open it as a video")
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)  # gray codecs come out as HxW without a round trip
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps = self._fps_override or (fps if 0 < fps < 1000 else DEFAULT_FPS)
        self._frame_count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self._cap = cap

    def _rewind(self) -> None:
        self._index = 0
        self._pending = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None
            self._open_file()

    def _next_image(self) -> tuple[np.ndarray | None, str]:
        """(image, "") for a good frame, (black image, reason) for a bad one, (None, "") at end."""
        if self._files is not None:
            return self._next_file_image()
        assert self._cap is not None
        if self._pending is not None:
            image, self._pending = self._pending, None
            self._index += 1
            return image, ""
        ok, raw = self._cap.read()
        if ok and raw is not None:
            self._index += 1
            return self._remember(to_gray(raw)), ""
        # a failed read before the announced end: a damaged frame, or a truncated file
        if self._index >= self._frame_count:
            return None, ""
        for _ in range(MAX_BAD_IN_A_ROW):
            ok, raw = self._cap.read()
            if ok and raw is not None:
                self._pending = self._remember(to_gray(raw))
                bad_index = self._index
                self._index += 1
                reason = f"{self.path.name}: frame {bad_index} could not be decoded"
                log.debug("%s; skipped", reason)  # the frame says it: meta["bad"]
                return self._black(), reason
        log.warning(
            "%s: ends at frame %d of %d announced (truncated?)",
            self.path, self._index, self._frame_count,
        )
        return None, ""

    def _next_file_image(self) -> tuple[np.ndarray | None, str]:
        assert self._files is not None
        if self._index >= len(self._files):
            return None, ""
        f = self._files[self._index]
        self._index += 1
        image = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if image is None or image.dtype != np.uint8 or image.ndim not in (2, 3):
            why = "cannot be decoded" if image is None else f"unsupported pixel type {image.dtype}"
            reason = f"{f.name}: {why}"
            log.warning("%s; skipped", reason)
            return self._black(), reason
        gray = to_gray(image)
        if self._shape is not None and gray.shape != self._shape:
            reason = f"{f.name}: size {gray.shape[1]}x{gray.shape[0]} differs from the first " \
                     f"image's {self._shape[1]}x{self._shape[0]}"
            log.warning("%s; skipped", reason)
            return self._black(), reason
        return self._remember(gray), ""

    def _remember(self, gray: np.ndarray) -> np.ndarray:
        if self._shape is None:
            self._shape = (int(gray.shape[0]), int(gray.shape[1]))
        return np.ascontiguousarray(gray)

    def _black(self) -> np.ndarray:
        h, w = self._shape or (480, 640)
        return np.zeros((h, w), np.uint8)


# --------------------------------------------------------------------------- the driver
from daemon.config import Section as _Section  # noqa: E402
from daemon.registry import SourceDriver, SourceRequest  # noqa: E402


class VideoSourceConfig(_Section):
    """``[source.video]``: a video file or a folder of images."""

    path: str = ""
    realtime: bool = True
    loop: bool = False


def _check(cfg: VideoSourceConfig) -> None:
    if not cfg.path:
        raise ValueError("source.video.path: kind 'video' needs a file or folder path")


def _build_source(cfg: VideoSourceConfig, req: SourceRequest) -> tuple[VideoSource, dict]:
    from daemon.errors import ConfigError

    if not Path(cfg.path).exists():
        raise ConfigError(f"{req.where()}source.video.path = {cfg.path!r}: no such file or folder")
    realtime = cfg.realtime and req.paced
    source = VideoSource(cfg.path, realtime=realtime, loop=cfg.loop and not req.finite)
    return source, {"lossless": not realtime}


def _describe(cfg: VideoSourceConfig) -> str:
    return f"video {cfg.path}"


DRIVER = SourceDriver("video", VideoSourceConfig, _build_source, replay_key="path",
                      takes_paths=True, check=_check, describe=_describe)
