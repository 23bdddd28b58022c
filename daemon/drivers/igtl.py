"""OpenIGTLink output (``[igtl]``): the targets for 3D Slicer, PLUS and ROS bridges.

A TCP server (loopback, port 18944 by default: OpenIGTLink's and Slicer's) that sends, per
processed frame and to every connected client:

- ``STATUS`` ``sonotrack``: code 1 (OK) when the frame's features are valid, 13 (not ready)
  when not, 7 (time out) once expired; the sub-code is the status flags (``StatusFlags``), the
  error name the first flag that is wrong;
- per target: ``STATUS`` ``sonotrack/target<N>`` (the same codes for that target, its reason);
  only when it is publishable (``features.target_publishable``) also ``TRANSFORM``
  ``sonotrack/target<N>`` (translation: the centre in mm in the image frame, z = 0;
  rotation: about the image plane's normal z = x x y by the major axis's angle, so the first
  column is the major axis) and the contour in mm as ``POLYDATA`` (a closed line) or
  ``POINT`` ``sonotrack/contour<N>`` (``igtl.contour``);
- the servo velocity, when the vector carries one (``FeatureVector.servo``): ``STRING``
  ``sonotrack/servo`` and its ``STATUS``;
- optionally ``IMAGE`` ``sonotrack/image`` (the grabber's frame, mm spacing) at
  ``igtl.image_fps``.

A not-valid or expired target sends its STATUS, never a stale TRANSFORM: every message is
built on this output's own thread from ``fv.live(now)`` at sending time, and when a vector's
expiry comes before a newer vector the thread sends the expired statuses on its own clock.

Messages are packed by pyigtl (MIT; TRANSFORM, POINT, POLYDATA, STRING, IMAGE; STATUS, which
pyigtl lacks, by a small subclass of its ``MessageBase``). pyigtl's own server is not used:
it installs process-wide SIGTERM/SIGINT handlers (the daemon has its own, and it refuses to
start off the main thread), serves one client at a time, queues messages while nobody is
connected (a client connecting later would get stale TRANSFORMs), binds only 127.0.0.1 or
eth0's address, and prints tracebacks to stderr. The server here is one thread and a
selector: any number of clients up to ``max_clients``, latest wins per client (a slow client
skips vectors, never gets a queue of old ones), whole messages only, never blocking the loop.
"""

from __future__ import annotations

import contextlib
import logging
import math
import selectors
import socket
import struct
import threading
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import Field

from daemon.config import Section
from daemon.errors import OutputError
from daemon.features import FeatureVector, StatusFlags, TargetFeatures, target_publishable
from daemon.outputs import OutputBase
from daemon.registry import OutputContext, OutputDriver

if TYPE_CHECKING:
    from daemon.commands import CommandQueue
    from daemon.frames import Frame

log = logging.getLogger(__name__)

DEVICE_PREFIX = "sonotrack"
STATUS_OK, STATUS_TIME_OUT, STATUS_NOT_READY = 1, 7, 13
#: flags whose presence is an error, and those whose absence is, for the error name
_BAD_IF_SET = (StatusFlags.ERROR, StatusFlags.DATA_STALE, StatusFlags.TRACKING_LOST,
               StatusFlags.PAUSED, StatusFlags.LOG_FAILED)
_BAD_IF_CLEAR = (StatusFlags.SOURCE_OK, StatusFlags.FEATURES_VALID)


class IgtlConfig(Section):
    """``[igtl]``: the OpenIGTLink server (docs/igtl.md)."""

    enabled: bool = False
    host: str = Field("127.0.0.1", min_length=1, description="address to listen on")
    port: int = Field(18944, ge=0, le=65535, description="0: any free port")
    contour: Literal["polydata", "point", "none"] = "polydata"
    image_fps: float = Field(0.0, ge=0, le=25, description="IMAGE messages a second; 0: none")
    max_clients: int = Field(4, ge=1, le=64)
    client_timeout_s: float = Field(2.0, gt=0, description="a client that takes nothing for "
                                    "this long is dropped")


# --------------------------------------------------------------------------- messages
def _pyigtl() -> Any:
    import pyigtl

    return pyigtl


@lru_cache(maxsize=1)
def _status_class() -> type:
    """pyigtl's MessageBase with a STATUS body (pyigtl has no STATUS message)."""
    base = _pyigtl().MessageBase

    class StatusMessage(base):  # type: ignore[misc, valid-type]
        def __init__(self, device: str, code: int, subcode: int, error_name: str, text: str,
                     timestamp: float) -> None:
            super().__init__(timestamp=timestamp, device_name=device)
            self._message_type = "STATUS"
            self._valid_message = True
            self.body = struct.pack(">Hq20s", code, subcode,
                                    error_name.encode("ascii", "replace")[:19]) + (
                text.encode("utf-8") + b"\0")

        def _pack_content(self) -> bytes:
            return self.body

    return StatusMessage


def status_message(device: str, code: int, subcode: int, error_name: str, text: str,
                   timestamp: float) -> Any:
    """An OpenIGTLink STATUS (code uint16, sub-code int64, error name char[20], text + NUL)."""
    return _status_class()(device, code, subcode, error_name, text, timestamp)


def transform_matrix(t: TargetFeatures) -> np.ndarray:
    """Target -> image frame (mm): rotation about z by the major axis's angle (theta is
    counter-clockwise on screen, z points into the screen: the rotation is by -theta about
    z), translation to the centre."""
    th = math.radians(t.theta_mm_deg)
    c, s = math.cos(th), math.sin(th)
    m = np.eye(4, dtype=np.float32)
    m[:2, :2] = [[c, s], [-s, c]]
    m[0, 3], m[1, 3] = t.cx_mm, t.cy_mm
    return m


def flags_status(fv: FeatureVector) -> tuple[int, str]:
    """(code, error name) of the vector's flags."""
    flags = fv.flags
    name = next((f.name for f in _BAD_IF_SET if f in flags), None) or next(
        (f"NOT_{f.name}" for f in _BAD_IF_CLEAR if f not in flags), "")
    if flags & StatusFlags.DATA_STALE:
        return STATUS_TIME_OUT, name or ""
    return (STATUS_OK, "") if fv.valid else (STATUS_NOT_READY, name or "NOT_FEATURES_VALID")


@dataclass
class Calibration:
    """What the contour needs to go to mm: the spacing, and the image area's corner (px),
    found from a valid target (cx_mm = sx (cx_px - x0), and likewise y)."""

    sx: float = 0.1
    sy: float = 0.1
    x0_px: float = 0.0
    y0_px: float = 0.0

    def learn(self, t: TargetFeatures) -> None:
        self.x0_px = t.cx_px - t.cx_mm / self.sx
        self.y0_px = t.cy_px - t.cy_mm / self.sy

    def to_mm(self, xy: Any) -> np.ndarray:
        a = np.asarray(xy, dtype=np.float64)
        return np.column_stack([(a[:, 0] - self.x0_px) * self.sx, (a[:, 1] - self.y0_px) * self.sy,
                                np.zeros(len(a))]).astype(np.float32)


def messages_for(fv: FeatureVector, now_s: float, cfg: IgtlConfig, cal: Calibration,
                 frame_heartbeat: bool) -> list[Any]:
    """Every message of one vector as valid at ``now_s`` (a heartbeat: statuses only)."""
    pyigtl = _pyigtl()
    out = fv.live(now_s)
    ts = fv.wall_time_s - (fv.t_publish_s - fv.t_capture_s)  # the capture, on the wall clock
    code, name = flags_status(out)
    text = f"seq={out.seq} flags=0x{int(out.flags):04x} " + "|".join(
        f.name or "" for f in StatusFlags if f in out.flags)
    msgs = [status_message(DEVICE_PREFIX, code, int(out.flags), name, text, ts)]
    for t in out.targets:
        if t.target_id < 0:
            continue
        dev = f"{DEVICE_PREFIX}/target{t.target_id}"
        ok = target_publishable(out, t)
        if not ok:
            tcode = STATUS_TIME_OUT if out is not fv else STATUS_NOT_READY
            msgs.append(status_message(dev, tcode, int(out.flags), str(t.status).upper()[:19],
                                       t.reason or str(t.status), ts))
            continue
        msgs.append(status_message(dev, STATUS_OK, int(out.flags), "", "tracking", ts))
        if frame_heartbeat:
            continue
        cal.learn(t)
        msgs.append(pyigtl.TransformMessage(transform_matrix(t), timestamp=ts, device_name=dev))
        if cfg.contour != "none" and t.contour_px:
            msgs.append(_contour(pyigtl, t, cfg, cal, ts))
    servo = getattr(out, "servo", None)
    if servo is not None and servo.active:
        cmd = servo.live(now_s)
        dev = f"{DEVICE_PREFIX}/servo"
        v = cmd.velocity
        msgs.append(pyigtl.StringMessage(
            f"valid={int(cmd.valid)} vx_mm_s={v[0]:.4f} vy_mm_s={v[1]:.4f} wz_deg_s={v[2]:.4f}",
            timestamp=ts, device_name=dev))
        msgs.append(status_message(dev, STATUS_OK if cmd.valid else STATUS_NOT_READY, 0,
                                   "" if cmd.valid else "NOT_VALID", cmd.reason or "active", ts))
    return msgs


def _contour(pyigtl: Any, t: TargetFeatures, cfg: IgtlConfig, cal: Calibration, ts: float
             ) -> Any:
    pts = cal.to_mm(t.contour_px)
    dev = f"{DEVICE_PREFIX}/contour{t.target_id}"
    if cfg.contour == "point":
        return pyigtl.PointMessage(positions=pts, names=f"target{t.target_id}",
                                   groups="contour", timestamp=ts, device_name=dev)
    n = len(pts)
    lines = np.array([n + 1, *range(n), 0], dtype=np.uint32)  # one closed polyline
    return pyigtl.PolyDataMessage(points=pts, lines=lines, timestamp=ts, device_name=dev)


def image_message(frame: Frame, cal: Calibration, ts: float) -> Any:
    """The grabber frame with mm spacing, its image area's corner at the origin."""
    pyigtl = _pyigtl()
    m = np.diag([cal.sx, cal.sy, 1.0, 1.0]).astype(np.float32)
    m[0, 3], m[1, 3] = -cal.x0_px * cal.sx, -cal.y0_px * cal.sy
    img = np.ascontiguousarray(frame.image[np.newaxis, ...])
    # flagged RAS: a receiver takes the numbers as they are, as it does a TRANSFORM's (LPS
    # would have it negate x and y of the image alone, and the contour would not lie on it)
    return pyigtl.ImageMessage(img, ijk_to_world_matrix=m, world_coordinate_system="ras",
                               timestamp=ts, device_name=f"{DEVICE_PREFIX}/image")


# --------------------------------------------------------------------------- the server
@dataclass
class _Client:
    sock: socket.socket
    addr: str
    pending: bytes = b""  # the rest of the packet being sent (whole messages only)
    next: bytes = b""  # the newest packet, sent when pending is done (latest wins)
    stuck_since_s: float = math.inf


class IgtlOutput(OutputBase):
    """Output driver: ``start`` binds and starts the server thread; ``publish`` never blocks."""

    name = "igtl"

    def __init__(self, cfg: IgtlConfig, cal: Calibration,
                 profiles: dict[str, tuple[float, float]] | None = None) -> None:
        self.cfg = cfg
        self.cal = cal
        self.profiles = profiles or {}  # name -> (sx, sy) mm/px: the vector names its profile
        self._cond = threading.Lock()
        self._latest: tuple[FeatureVector, bool] | None = None
        self._frame: Frame | None = None
        self._next_image_s = 0.0
        self._vouching: FeatureVector | None = None
        self._listener: socket.socket | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._clients: dict[int, _Client] = {}
        self.port = cfg.port
        self.sent_packets = 0
        self.skipped_packets = 0  # a slow client's vectors replaced by newer ones
        self.expired_sends = 0

    # ------------------------------------------------------------------ Output interface
    def start(self, commands: CommandQueue | None = None) -> None:
        if self._thread is not None:
            return
        try:
            ls = socket.create_server((self.cfg.host, self.cfg.port), reuse_port=False)
        except OSError as err:
            raise OutputError(f"igtl: cannot listen on {self.cfg.host}:{self.cfg.port} "
                              f"(igtl.host, igtl.port): {err.strerror or err}") from None
        ls.setblocking(False)
        self._listener = ls
        self.port = ls.getsockname()[1]
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="igtl-server", daemon=True)
        self._thread.start()
        log.info("igtl: OpenIGTLink server on %s:%d", self.cfg.host, self.port)

    def publish(self, fv: FeatureVector) -> None:
        """Hand the vector to the server thread (latest wins); OutputError (the fan-out's
        OUTPUT_FAILED) if that thread has died."""
        if self._thread is not None and not self._thread.is_alive():
            raise OutputError("igtl: the server thread has stopped (see the log)")
        self._put(fv, False)

    def publish_heartbeat(self, fv: FeatureVector) -> None:
        self._put(fv, True)

    def publish_frame(self, frame: Frame, fv: FeatureVector) -> None:
        if self.cfg.image_fps > 0 and frame.t_capture_s >= self._next_image_s:
            self._next_image_s = frame.t_capture_s + 1.0 / self.cfg.image_fps
            with self._cond:
                self._frame = frame

    def stop(self) -> None:
        self._stopping = True
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for c in list(self._clients.values()):
            self._drop(c, "")
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def stats(self) -> dict[str, Any]:
        return {"clients": len(self._clients), "sent_packets": self.sent_packets,
                "skipped_packets": self.skipped_packets, "expired_sends": self.expired_sends}

    # ------------------------------------------------------------------ the thread
    def _put(self, fv: FeatureVector, heartbeat: bool) -> None:
        with self._cond:
            self._latest = (fv, heartbeat)
        self._wake()

    def _wake(self) -> None:
        with contextlib.suppress(BlockingIOError, OSError):  # one is already pending
            self._wake_w.send(b"\0")

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        assert self._listener is not None
        sel.register(self._listener, selectors.EVENT_READ, "listen")
        sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        try:
            while not self._stopping:
                for key, events in sel.select(self._timeout()):
                    self._event(sel, key, events)
                self._send_due(sel)
        except Exception:  # never let the thread die silently
            log.exception("igtl: server thread failed")
        finally:
            sel.close()

    def _timeout(self) -> float:
        fv = self._vouching
        if fv is None:
            return 0.5
        return min(max(fv.t_expiry_s - time.monotonic(), 0.0), 0.5)

    def _event(self, sel: selectors.BaseSelector, key: selectors.SelectorKey, events: int
               ) -> None:
        if key.data == "wake":
            try:
                while self._wake_r.recv(4096):
                    pass
            except (BlockingIOError, OSError):
                pass
        elif key.data == "listen":
            self._accept(sel)
        else:
            client = self._clients.get(key.fd)
            if client is None:
                return
            if events & selectors.EVENT_READ and not self._discard_input(client):
                self._drop(client, "closed", sel)
                return
            if events & selectors.EVENT_WRITE:
                self._flush(client, sel)

    def _accept(self, sel: selectors.BaseSelector) -> None:
        assert self._listener is not None
        try:
            sock, addr = self._listener.accept()
        except (BlockingIOError, OSError):
            return
        if len(self._clients) >= self.cfg.max_clients:
            log.warning("igtl: refused %s: igtl.max_clients = %d reached", addr[0],
                        self.cfg.max_clients)
            sock.close()
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        c = _Client(sock, f"{addr[0]}:{addr[1]}")
        self._clients[sock.fileno()] = c
        sel.register(sock, selectors.EVENT_READ, "client")
        log.info("igtl: client %s connected", c.addr)

    def _discard_input(self, c: _Client) -> bool:
        """Read what a client sends (queries we do not answer); False at its end."""
        try:
            return bool(c.sock.recv(65536))
        except (BlockingIOError, InterruptedError):
            return True
        except OSError:
            return False

    def _send_due(self, sel: selectors.BaseSelector) -> None:
        """Build the newest vector's packet (or the expired form of the last one, when its
        expiry has come) and hand it to every client."""
        now = time.monotonic()
        with self._cond:
            latest, self._latest = self._latest, None
            frame, self._frame = self._frame, None
        if latest is not None:
            fv, heartbeat = latest
        elif self._vouching is not None and self._vouching.expired(now):
            fv, heartbeat = self._vouching, True
            self.expired_sends += 1
        else:
            return
        out = fv.live(now)
        self._vouching = out if out.vouches else None
        if not self._clients:
            return
        if fv.profile in self.profiles:
            self.cal.sx, self.cal.sy = self.profiles[fv.profile]
        msgs = messages_for(fv, now, self.cfg, self.cal, heartbeat)
        if frame is not None:
            msgs.append(image_message(frame, self.cal, fv.wall_time_s))
        packet = b"".join(m.pack() for m in msgs)
        self.sent_packets += 1
        for c in list(self._clients.values()):
            if c.pending:
                if c.next:
                    self.skipped_packets += 1
                c.next = packet
            else:
                c.pending = packet
            self._flush(c, sel)

    def _flush(self, c: _Client, sel: selectors.BaseSelector) -> None:
        now = time.monotonic()
        while c.pending:
            try:
                n = c.sock.send(c.pending)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as err:
                self._drop(c, f"send failed ({err.strerror or err})", sel)
                return
            if n == 0:
                break
            c.pending = c.pending[n:]
            c.stuck_since_s = math.inf
            if not c.pending:
                c.pending, c.next = c.next, b""
        if c.pending:
            c.stuck_since_s = min(c.stuck_since_s, now)
            if now - c.stuck_since_s > self.cfg.client_timeout_s:
                self._drop(c, f"took nothing for {self.cfg.client_timeout_s:g} s", sel)
                return
        mask = selectors.EVENT_READ | (selectors.EVENT_WRITE if c.pending else 0)
        with contextlib.suppress(KeyError, ValueError):
            sel.modify(c.sock, mask, "client")

    def _drop(self, c: _Client, why: str, sel: selectors.BaseSelector | None = None) -> None:
        self._clients.pop(c.sock.fileno(), None)
        if sel is not None:
            with contextlib.suppress(KeyError, ValueError):
                sel.unregister(c.sock)
        c.sock.close()
        if why:
            log.info("igtl: client %s %s", c.addr, why)


def _build(cfg: IgtlConfig, ctx: OutputContext) -> IgtlOutput | None:
    if not cfg.enabled:
        return None
    cal = ctx.settings.calibration
    profiles = {k: (p.sx_mm_per_px, p.sy_mm_per_px) for k, p in cal.profiles.items()}
    return IgtlOutput(cfg, Calibration(*profiles[cal.active]), profiles)


#: not restore_on_failure: a reload whose new [igtl] cannot start keeps the old server alone,
#: and does not roll the robot-facing outputs (modbus, serial, http) back with it
DRIVER = OutputDriver("igtl", IgtlConfig, _build, order=60, restore_on_failure=False)
