"""Frame source for a USB frame grabber through OpenCV's V4L2 backend; V4L2 device queries.

Opening asks for the configured pixel format, size and rate with two buffers
(``CAPTURE_BUFFERS``) and accepts and logs what the device negotiated: many grabbers offer
only 720x576 / 720x480 and some only UYVY. Two, not one: OpenCV's ``waitAny`` holds the first
frame it dequeues as pending and then polls for the next, so a driver that grants exactly
one buffer never has one queued again and no frame ever comes (seen on the emulated grabber,
tests/v4l2emu); with two, a frame waits at most about a period in the driver's queue, and
the latency counts that wait (below). The raw buffer is kept (``CAP_PROP_CONVERT_RGB = 0``)
and the luma plane taken as the gray frame, no colour round trip.

Reads never hang the loop: ``VideoCapture.waitAny`` waits at most the read timeout, and a device
that delivers nothing for ``STALL_PERIODS`` timeouts in a row counts as failed. Failures raise
``SourceError`` with the device and the reason; the capture thread then reopens with back-off.
Each open re-resolves the device (a ``usb_id`` is looked up in sysfs again, a by-id link is
followed again), and after ``usb_reset_after`` failed opens in a row the USB device is reset.

Each frame's ``t_capture_s`` is the driver's buffer timestamp (CLOCK_MONOTONIC, the clock of
``time.monotonic``; OpenCV hands it out as ``CAP_PROP_POS_MSEC``), so latency counts from the
capture, not from when Python got the buffer; its ``seq`` advances by the frame periods
between two timestamps, so frames the driver or OpenCV's queue dropped show as gaps. A
timestamp that is not on that clock (absent, in the future, older than a second) falls back
to the time of the read, said once. A buffer that cannot be a frame (an MJPG that does not
decode or lacks its end marker, a size that does not fit the format) is a bad frame
(``meta["bad"]``: BAD_FRAME, outputs not valid for it), not a lost source. Analog grabbers
(usbtv, stk1160) deliver interlaced frames: ``deinterlace = "bob"`` keeps the top field and
doubles its lines, ``"linear"`` interpolates the missing lines (both remove the comb of
moving edges; ``"none"`` passes the frame as it is).

``query_device`` reads the driver name, card, bus and the offered formats and frame sizes with
the V4L2 ioctls directly (OpenCV cannot enumerate them), for ``sonotrackd devices``.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import logging
import os
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

os.environ.setdefault("OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT", "2")  # seconds; if read at first use

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from pydantic import Field, ValidationInfo, field_validator  # noqa: E402

from daemon.config import Section  # noqa: E402
from daemon.drivers.usb import VideoNode, list_video_nodes, sysfs_root  # noqa: E402
from daemon.errors import SourceError  # noqa: E402
from daemon.frames import Frame  # noqa: E402
from daemon.registry import SourceDriver, SourceRequest  # noqa: E402

log = logging.getLogger(__name__)

#: driver buffers asked for: OpenCV's waitAny needs two (see the module docstring)
CAPTURE_BUFFERS = 2
#: read timeouts in a row without a frame before the device counts as stalled
STALL_PERIODS = 4
#: pixel formats the luma extraction knows (``fourcc`` must be one of them)
KNOWN_FOURCCS = ("YUYV", "YUY2", "YVYU", "UYVY", "VYUY", "HDYC", "NV12", "NV21", "YU12", "I420",
                 "YV12", "GREY", "Y800", "MJPG", "JPEG")
#: the largest frame side V4L2 drivers offer (8K); above it no grabber negotiates anything
MAX_SIDE_PX = 8192
#: a buffer timestamp further than this from the read's time is not on the monotonic clock
TIMESTAMP_TRUST_S = 1.0


def fourcc_code(text: str) -> int:
    return cv2.VideoWriter_fourcc(*text)


def fourcc_text(code: int) -> str:
    code = int(code)
    s = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4))
    return s if s.isprintable() and code else f"0x{code:08x}"


def luma_from_raw(raw: np.ndarray, fourcc: str, width: int, height: int) -> np.ndarray:
    """The gray (luma) frame from an unconverted V4L2 buffer, without a colour round trip.

    Packed 4:2:2 (YUYV/YUY2, UYVY, YVYU, VYUY): every other byte; planar 4:2:0 (NV12, NV21,
    YU12/I420, YV12) and GREY: the first ``width * height`` bytes; MJPG: decoded to gray.
    A buffer OpenCV already converted to BGR is reduced to gray. FrameError-free: a buffer of
    an unexpected size raises SourceError naming format, size and buffer length.
    """
    n = width * height
    if raw.ndim == 3 and raw.shape[2] == 3:
        return cv2.cvtColor(raw, cv2.COLOR_BGR2GRAY)
    flat = raw.reshape(-1)
    fmt = fourcc.upper()
    if fmt in ("YUYV", "YUY2", "YVYU", "UYVY", "VYUY", "HDYC") and flat.size == 2 * n:
        packed = flat.reshape(height, width, 2)
        return np.ascontiguousarray(packed[:, :, 0 if fmt in ("YUYV", "YUY2", "YVYU") else 1])
    if fmt in ("NV12", "NV21", "YU12", "I420", "YV12") and flat.size == n * 3 // 2:
        return flat[:n].reshape(height, width).copy()
    if fmt in ("GREY", "Y800", "Y8  ") and flat.size == n:
        return flat.reshape(height, width).copy()
    if fmt in ("MJPG", "JPEG"):
        img = cv2.imdecode(flat, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise SourceError(f"MJPG frame of {flat.size} bytes could not be decoded")
        return img
    if raw.ndim == 2 and raw.shape == (height, width) and raw.dtype == np.uint8:
        return raw
    raise SourceError(
        f"unsupported buffer: format {fourcc} {width}x{height}, {flat.size} bytes, "
        f"shape {raw.shape}"
    )


def deinterlace(gray: np.ndarray, method: str) -> np.ndarray:
    """The frame without the comb of two fields: ``bob`` repeats each line of the top field
    (even lines), ``linear`` puts the mean of the top field's neighbours in the odd lines;
    ``none`` returns the frame as it is."""
    if method == "none" or gray.shape[0] < 2:
        return gray
    top = gray[0::2]
    out = np.empty_like(gray)
    out[0::2] = top
    odd = out[1::2]
    if method == "bob":
        odd[:] = top[: odd.shape[0]]
        return out
    below = np.concatenate([top[1:], top[-1:]])[: odd.shape[0]]
    odd[:] = ((top[: odd.shape[0]].astype(np.uint16) + below + 1) // 2).astype(np.uint8)
    return out


def jpeg_problem(raw: np.ndarray) -> str:
    """Why an MJPG buffer is not a whole JPEG ("" when it looks whole): start and end markers
    (a driver pads with zeros after the end; a cut buffer has no end marker)."""
    flat = np.ascontiguousarray(raw).reshape(-1)
    if flat.size < 4 or flat[0] != 0xFF or flat[1] != 0xD8:
        return f"MJPG buffer of {flat.size} bytes does not start with a JPEG marker (corrupt)"
    nz = np.flatnonzero(flat)
    end = int(nz[-1]) + 1 if nz.size else 0
    if end < 2 or flat[end - 2] != 0xFF or flat[end - 1] != 0xD9:
        return f"MJPG buffer of {flat.size} bytes has no JPEG end marker (cut short)"
    return ""


def device_problem(path: str) -> str:
    """Why a device path is not usable, as far as opening it and the file system can tell."""
    open_errno = 0
    try:
        os.close(os.open(path, os.O_RDWR | os.O_NONBLOCK | os.O_CLOEXEC))
    except FileNotFoundError:
        return "no such device node"
    except OSError as err:
        open_errno = err.errno or 0
        if open_errno == errno.ENODEV:
            return "the device is gone (ENODEV: unplugged?)"
        if open_errno == errno.EBUSY:
            return "busy (another program has it open)"
    try:
        st = os.stat(path)
    except OSError:
        st = None
    if st is not None and not stat.S_ISCHR(st.st_mode):
        return "not a character device (not a V4L2 node)"
    if open_errno in (errno.EACCES, errno.EPERM):
        return "permission denied (the user needs the 'video' group)"
    if open_errno:
        return os.strerror(open_errno)
    return "OpenCV's V4L2 backend could not open it (busy, or not a capture device)"


@dataclass
class Negotiated:
    fourcc: str
    width: int
    height: int
    fps: float


class V4l2Source:
    """FrameSource for a V4L2 capture device (see the module docstring)."""

    def __init__(self, cfg: V4l2SourceConfig, sysfs_root: str | Path | None = None) -> None:
        self.cfg = cfg
        self.sysfs_root = sysfs_root if sysfs_root is not None else _sysfs_root()
        self.name = f"v4l2:{cfg.usb_id or cfg.device}"
        self.path = cfg.device
        self.negotiated: Negotiated | None = None
        self.failed_opens = 0
        self._cap: cv2.VideoCapture | None = None
        self._seq = 0
        self._last_t_s: float | None = None
        self._told_clock = False
        self._told_negotiation = ""
        self._idle_reads = 0

    # ------------------------------------------------------------------ FrameSource
    def open(self) -> None:
        self.close()
        try:
            self.path = self._resolve()
            self._cap = self._open_capture(self.path)
        except SourceError:
            self.failed_opens += 1
            self._maybe_reset()
            raise
        self.failed_opens = 0
        self._idle_reads = 0
        self._last_t_s = None
        self._told_clock = False

    def read(self, timeout_s: float) -> Frame | None:
        cap = self._cap
        if cap is None or self.negotiated is None:
            raise SourceError(f"{self.path}: V4L2 source is not open")
        timeout_s = min(timeout_s, self.cfg.read_timeout_s)
        try:
            ready, _ = cv2.VideoCapture.waitAny([cap], max(int(timeout_s * 1e9), 1))
        except cv2.error as err:  # POLLERR on the device (unplugged), or no first frame
            raise SourceError(f"{self.path}: capture failed (device error or unplugged): "
                              f"{_cv_message(err)}") from None
        if not ready:
            self._idle_reads += 1
            if self._idle_reads >= STALL_PERIODS:
                raise SourceError(
                    f"{self.path}: no frame for {self._idle_reads * timeout_s:.1f} s (stalled)"
                )
            return None
        t_read_s = time.monotonic()
        ok, raw = cap.retrieve()
        if not ok or raw is None:
            raise SourceError(f"{self.path}: device stopped delivering frames (unplugged?)")
        self._idle_reads = 0
        n = self.negotiated
        t_capture_s = self._buffer_time(cap, t_read_s)
        seq = self._next_seq(t_capture_s)
        meta: dict[str, Any] = {"device": self.path}
        try:
            if n.fourcc in ("MJPG", "JPEG") and (why := jpeg_problem(raw)):
                raise SourceError(why)
            gray = luma_from_raw(raw, n.fourcc, n.width, n.height)
            if gray.shape != (n.height, n.width):
                raise SourceError(f"{n.fourcc} frame of {gray.shape[1]}x{gray.shape[0]} px, "
                                  f"{n.width}x{n.height} negotiated")
        except SourceError as err:  # the device is there; this buffer is not a frame
            meta["bad"] = str(err)
            gray = np.zeros((n.height, n.width), np.uint8)
        else:
            gray = deinterlace(gray, self.cfg.deinterlace)
        return Frame(image=gray, seq=seq, t_capture_s=t_capture_s, meta=meta)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    # ------------------------------------------------------------------ helpers
    def _buffer_time(self, cap: cv2.VideoCapture, t_read_s: float) -> float:
        """The buffer's capture time on the monotonic clock, or the read's time if the
        driver's timestamp is not on it (said once per open)."""
        t_buf_s = float(cap.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0
        if 0.0 < t_buf_s <= t_read_s + 0.005 and t_read_s - t_buf_s < TIMESTAMP_TRUST_S:
            return t_buf_s
        if not self._told_clock:
            self._told_clock = True
            log.warning("%s: buffer timestamp %.3f s is not on the monotonic clock (now %.3f "
                        "s); latency counts from the read instead", self.path, t_buf_s,
                        t_read_s)
        return t_read_s

    def _next_seq(self, t_capture_s: float) -> int:
        """Count frame periods between buffer timestamps (a gap is frames dropped)."""
        period_s = 1.0 / self.negotiated.fps if self.negotiated and self.negotiated.fps > 0 \
            else 0.0
        if self._last_t_s is not None and period_s > 0:
            self._seq += max(1, round((t_capture_s - self._last_t_s) / period_s))
        elif self._last_t_s is not None:
            self._seq += 1
        self._last_t_s = t_capture_s
        return self._seq

    def _resolve(self) -> str:
        if self.cfg.usb_id:
            from daemon.drivers.usb import find_video_node

            return find_video_node(self.cfg.usb_id, self.sysfs_root)
        return self.cfg.device

    def _open_capture(self, path: str) -> cv2.VideoCapture:
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)  # we say it better
        try:
            cap = cv2.VideoCapture(path, cv2.CAP_V4L2)
            if not cap.isOpened():
                cap.release()
                raise SourceError(f"{path}: cannot open V4L2 device: {device_problem(path)}")
            c = self.cfg
            cap.set(cv2.CAP_PROP_FOURCC, fourcc_code(c.fourcc))
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, c.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, c.height)
            cap.set(cv2.CAP_PROP_FPS, c.fps)
            cap.set(cv2.CAP_PROP_BUFFERSIZE, CAPTURE_BUFFERS)
            cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        finally:
            cv2.utils.logging.setLogLevel(level)
        n = Negotiated(
            fourcc=fourcc_text(int(cap.get(cv2.CAP_PROP_FOURCC))),
            width=int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            height=int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            fps=float(cap.get(cv2.CAP_PROP_FPS)),
        )
        self.negotiated = n
        asked = f"{c.fourcc} {c.width}x{c.height} at {c.fps:g} fps"
        got = f"{n.fourcc} {n.width}x{n.height} at {n.fps:g} fps"
        said = f"{path}: {asked} -> {got}"
        if said == self._told_negotiation:  # a reopen that got the same: said already
            log.debug("%s: reopened, %s", path, got)
        elif got == asked:
            log.info("%s: open, %s", path, got)
        else:
            log.warning("%s: asked for %s, device negotiated %s", path, asked, got)
        self._told_negotiation = said
        return cap

    def _maybe_reset(self) -> None:
        c = self.cfg
        if not c.usb_id or c.usb_reset_after <= 0 or self.failed_opens % c.usb_reset_after:
            return
        from daemon.drivers.usb import reset_device

        try:
            reset_device(c.usb_id)
        except SourceError as err:
            log.warning("after %d failed opens: %s", self.failed_opens, err)


def _sysfs_root() -> str:
    return sysfs_root()


def _cv_message(err: cv2.error) -> str:
    text = str(err).strip().splitlines()
    return text[-1] if text else "OpenCV error"


# --------------------------------------------------------------------------- device queries
class _Capability(ctypes.Structure):
    _fields_ = [
        ("driver", ctypes.c_char * 16),
        ("card", ctypes.c_char * 32),
        ("bus_info", ctypes.c_char * 32),
        ("version", ctypes.c_uint32),
        ("capabilities", ctypes.c_uint32),
        ("device_caps", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32 * 3),
    ]


class _FmtDesc(ctypes.Structure):
    _fields_ = [
        ("index", ctypes.c_uint32),
        ("type", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("description", ctypes.c_char * 32),
        ("pixelformat", ctypes.c_uint32),
        ("mbus_code", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32 * 3),
    ]


class _FrmSizeEnum(ctypes.Structure):
    _fields_ = [
        ("index", ctypes.c_uint32),
        ("pixel_format", ctypes.c_uint32),
        ("type", ctypes.c_uint32),
        ("u", ctypes.c_uint32 * 6),  # discrete: width, height; stepwise: min/max/step w, h
        ("reserved", ctypes.c_uint32 * 2),
    ]


def _ioc(direction: int, nr: int, size: int) -> int:
    return (direction << 30) | (size << 16) | (ord("V") << 8) | nr


VIDIOC_QUERYCAP = _ioc(2, 0, ctypes.sizeof(_Capability))
VIDIOC_ENUM_FMT = _ioc(3, 2, ctypes.sizeof(_FmtDesc))
class _FrmIvalEnum(ctypes.Structure):
    _fields_ = [
        ("index", ctypes.c_uint32),
        ("pixel_format", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("type", ctypes.c_uint32),
        ("u", ctypes.c_uint32 * 6),  # discrete: numerator, denominator; stepwise: min/max/step
        ("reserved", ctypes.c_uint32 * 2),
    ]


VIDIOC_ENUM_FRAMESIZES = _ioc(3, 74, ctypes.sizeof(_FrmSizeEnum))
VIDIOC_ENUM_FRAMEINTERVALS = _ioc(3, 75, ctypes.sizeof(_FrmIvalEnum))
_BUF_TYPE_VIDEO_CAPTURE = 1
_CAP_VIDEO_CAPTURE = 0x1
_CAP_DEVICE_CAPS = 0x80000000
_FRMSIZE_DISCRETE = 1


@dataclass
class FormatInfo:
    fourcc: str
    description: str
    sizes: list[str] = field(default_factory=list)  # "720x576 (25 fps)" or "16-1920x16-1080"


@dataclass
class DeviceInfo:
    path: str
    driver: str
    card: str
    bus_info: str
    capture: bool
    formats: list[FormatInfo] = field(default_factory=list)


def query_device(path: str) -> DeviceInfo:
    """Driver, card, bus and offered capture formats/sizes; SourceError naming path and reason."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as err:
        raise SourceError(f"{path}: cannot open: {err.strerror or err}") from None
    try:
        cap = _Capability()
        try:
            fcntl.ioctl(fd, VIDIOC_QUERYCAP, cap)
        except OSError as err:
            if err.errno in (errno.ENOTTY, errno.EINVAL):
                raise SourceError(f"{path}: not a V4L2 device (VIDIOC_QUERYCAP refused)") from None
            raise SourceError(f"{path}: VIDIOC_QUERYCAP failed: {err.strerror or err}") from None
        caps = cap.device_caps if cap.capabilities & _CAP_DEVICE_CAPS else cap.capabilities
        info = DeviceInfo(
            path=path,
            driver=cap.driver.decode(errors="replace"),
            card=cap.card.decode(errors="replace"),
            bus_info=cap.bus_info.decode(errors="replace"),
            capture=bool(caps & _CAP_VIDEO_CAPTURE),
        )
        if info.capture:
            info.formats = _formats(fd)
        return info
    finally:
        os.close(fd)


def _rates(fd: int, pixelformat: int, width: int, height: int) -> str:
    """The frame rates offered at one size ("25, 30" or "1-30"; "" when not listed)."""
    rates: list[str] = []
    for k in range(32):
        v = _FrmIvalEnum(index=k, pixel_format=pixelformat, width=width, height=height)
        try:
            fcntl.ioctl(fd, VIDIOC_ENUM_FRAMEINTERVALS, v)
        except OSError:
            break
        if v.type == _FRMSIZE_DISCRETE:
            if v.u[0]:
                rates.append(f"{round(v.u[1] / v.u[0], 2):g}")
        else:  # continuous or stepwise: the slowest and fastest
            if v.u[0] and v.u[2]:
                rates.append(f"{round(v.u[3] / v.u[2], 2):g}-{round(v.u[1] / v.u[0], 2):g}")
            break
    return ", ".join(rates)


def _formats(fd: int) -> list[FormatInfo]:
    out = []
    for i in range(64):
        d = _FmtDesc(index=i, type=_BUF_TYPE_VIDEO_CAPTURE)
        try:
            fcntl.ioctl(fd, VIDIOC_ENUM_FMT, d)
        except OSError:
            break
        fmt = FormatInfo(fourcc_text(d.pixelformat), d.description.decode(errors="replace"))
        for j in range(256):
            s = _FrmSizeEnum(index=j, pixel_format=d.pixelformat)
            try:
                fcntl.ioctl(fd, VIDIOC_ENUM_FRAMESIZES, s)
            except OSError:
                break
            if s.type == _FRMSIZE_DISCRETE:
                rates = _rates(fd, d.pixelformat, s.u[0], s.u[1])
                fmt.sizes.append(f"{s.u[0]}x{s.u[1]}" + (f" ({rates} fps)" if rates else ""))
            else:
                fmt.sizes.append(f"{s.u[0]}-{s.u[1]}x{s.u[3]}-{s.u[4]}")
                break
        out.append(fmt)
    return out


# --------------------------------------------------------------------------- the driver
class V4l2SourceConfig(Section):
    """``[source.v4l2]``: a USB frame grabber through V4L2."""

    device: str = Field("/dev/video0", min_length=1)
    usb_id: str | None = Field(None, pattern=r"^[0-9a-fA-F]{4}:[0-9a-fA-F]{4}$")
    fourcc: str = Field("YUYV", min_length=4, max_length=4)
    width: int = Field(640, ge=16, le=MAX_SIDE_PX)
    height: int = Field(480, ge=16, le=MAX_SIDE_PX)
    fps: float = Field(25.0, gt=0, le=1000)
    read_timeout_s: float = Field(0.5, gt=0)
    reopen_backoff_min_s: float = Field(0.5, gt=0)
    reopen_backoff_max_s: float = Field(8.0, gt=0)
    usb_reset_after: int = Field(0, ge=0, description="failed reopens before a USB reset; 0 off")
    deinterlace: Literal["none", "bob", "linear"] = Field(
        "none", description="interlaced analog grabbers (usbtv, stk1160): bob or linear")

    @field_validator("fourcc")
    @classmethod
    def _known_fourcc(cls, value: str) -> str:
        if value.upper() not in KNOWN_FOURCCS:
            raise ValueError(f"{value!r} is not a pixel format the grabber path can read; "
                             f"one of {', '.join(KNOWN_FOURCCS)}")
        return value.upper()

    @field_validator("width")
    @classmethod
    def _even_width_for_422(cls, value: int, info: ValidationInfo) -> int:
        fourcc = info.data.get("fourcc", "")
        if fourcc in ("YUYV", "YUY2", "YVYU", "UYVY", "VYUY", "HDYC") and value % 2:
            raise ValueError(f"packed 4:2:2 ({fourcc}) needs an even width")
        return value


def _build_source(cfg: V4l2SourceConfig, req: SourceRequest) -> tuple[V4l2Source, dict]:
    """The grabber keeps its own clock; an absent device is not an error here (the capture
    thread reports the source lost and reopens it with backoff)."""
    opts = {"backoff_min_s": cfg.reopen_backoff_min_s, "backoff_max_s": cfg.reopen_backoff_max_s}
    return V4l2Source(cfg), opts


def _describe(cfg: V4l2SourceConfig) -> str:
    device = f"USB {cfg.usb_id}" if cfg.usb_id else cfg.device
    present = "" if cfg.usb_id or os.path.exists(cfg.device) else " (not present now: the " \
        "daemon reports the source lost and waits for it)"
    return f"v4l2 {device} {cfg.width}x{cfg.height} {cfg.fourcc} at {cfg.fps:g} fps{present}"


def _is_configured(node: VideoNode, settings: Any) -> bool:
    c = settings.source.v4l2
    if c.usb_id:
        return node.usb_id == c.usb_id.lower() and node.index == 0
    try:
        return os.path.realpath(c.device) == os.path.realpath(node.device)
    except OSError:
        return False


def describe(nodes: list[VideoNode], settings: Any, query=None) -> list[str]:
    """``sonotrackd devices``: the report's lines, the configured grabber marked
    (``query(path) -> DeviceInfo`` reads formats; default: the ioctls)."""
    if query is None:
        query = query_device
    c = settings.source.v4l2
    wanted = c.usb_id or c.device
    in_use = settings.source.kind == "v4l2"
    lines: list[str] = []
    if not nodes:
        lines.append("no V4L2 capture devices found on this machine "
                     "(nothing under /sys/class/video4linux)")
    found_configured = False
    for node in nodes:
        mark = _is_configured(node, settings)
        found_configured |= mark
        head = f"{'*' if mark else ' '} {node.device}  {node.name or '(no name)'}"
        details = [d for d in (node.bus, f"USB {node.usb_id}" if node.usb_id else "") if d]
        if details:
            head += f"  [{', '.join(details)}]"
        lines.append(head)
        lines.extend(_node_lines(node, query))
    use = "in use" if in_use else f"not in use: source.kind = {settings.source.kind!r}"
    state = "marked *" if found_configured else "not present"
    lines.append(f"configured grabber: {wanted} ({use}); {state}")
    return lines


def _node_lines(node: VideoNode, query: Any) -> list[str]:
    try:
        info = query(node.device)
    except SourceError as err:
        return [f"    cannot query: {err}"]
    lines = [f"    driver {info.driver}, card {info.card!r}, bus {info.bus_info}"]
    if not info.capture:
        return [*lines, "    not a capture node (metadata or output)"]
    if not info.formats:
        lines.append("    offers no capture formats")
    for fmt in info.formats:
        sizes = ", ".join(fmt.sizes) if fmt.sizes else "sizes not listed"
        lines.append(f"    {fmt.fourcc} ({fmt.description}): {sizes}")
    return lines


def _devices(settings: Any) -> list[str]:
    return describe(list_video_nodes(sysfs_root()), settings)


DRIVER = SourceDriver("v4l2", V4l2SourceConfig, _build_source, replay_key="device",
                      describe=_describe, devices=_devices)
