"""The technician's status page, JSON API, MJPEG stream and Prometheus metrics (one output).

A standard-library ``ThreadingHTTPServer`` in its own thread. The real-time loop only swaps
references (``publish``/``publish_frame``: newest frame and features win) and bumps metrics;
every JPEG is drawn and encoded in a viewer's thread, only while someone watches, at most
``HttpConfig.stream_fps`` times a second, once per frame however many viewers there are.

Endpoints:
    GET  /                 the page (daemon/drivers/http/page.py)
    GET  /stream.mjpg      multipart JPEG stream with the overlay
    GET  /frame.jpg        one JPEG of the newest frame with the overlay
    GET  /api/status       flags, rates, latency, source, targets (summary)
    GET  /api/features     the newest FeatureVector.to_json_dict()
    GET  /metrics          Prometheus text format
    POST /api/acquire      {"x_px": float, "y_px": float[, "target_id": int]}
    POST /api/release      {[target_id: int]}
    POST /api/pause, /api/resume, /api/record {"action": "start"|"stop"}
    POST /api/servo        {"action": "enable"|"disable"}: the servo law (docs/servo.md)

Writes are JSON only (``Content-Type: application/json``; a cross-site form cannot send it
without a CORS preflight, which is never granted), refused with 403 when
``http.allow_writes`` is false, and turned into ``daemon.commands`` objects on the loop's
command queue. Who is answered (``guard``): Host names (loopback names on a loopback server,
plus addresses and ``http.allowed_hosts`` beyond it: no DNS rebinding), a browser's Origin
(the page's own, for writes), the bearer token (``http.token``: writes; reads too with
``http.read_token_required``), body size and JSON depth (one line, 4xx).

Expiry is enforced here too, at each request on the server's own clock: past the newest vector's
``t_expiry_s`` (its capture + ``loop.stale_periods`` periods), /api/features, /api/status, the
page and the overlay show it expired (``FeatureVector.as_expired``: not valid, source not OK,
DATA_STALE), even while the loop publishes nothing.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import select
import socket
import sys
import threading
import time
from collections.abc import Callable
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from daemon import commands as cmd
from daemon.drivers.http import HttpConfig, guard, is_loopback, overlay
from daemon.drivers.http.guard import MAX_BODY_BYTES, RequestError  # noqa: F401 (re-exported)
from daemon.drivers.http.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from daemon.drivers.http.metrics import Metrics
from daemon.drivers.http.page import PAGE_HTML, TABLE_FEATURES
from daemon.errors import OutputError
from daemon.features import FeatureVector, StatusFlags, TargetStatus
from daemon.frames import Frame
from daemon.outputs import OutputBase, RecordingStats

log = logging.getLogger("sonotrack.http")

MAX_VIEWERS = 4
MAX_TARGET_ID = 7  # TrackingConfig.max_targets is at most 8; the loop checks its own limit
SOCKET_TIMEOUT_S = 10.0  # a stalled client frees its thread after this
#: in a target of /api/status beside the page table's features (TABLE_FEATURES): the page's
#: centre in px, and the eccentricity
STATUS_EXTRA_FEATURES: tuple[str, ...] = ("eccentricity", "cx_px", "cy_px")
_BOUNDARY = "sonotrackframe"
#: with no new frame for this long, the last one is shown again under the newest status (the
#: image must not keep saying VALID while the loop says the data is stale)
STALE_REDRAW_S = 0.5
#: with nothing new, the last image is sent again this often: a browser shows a part of the
#: stream only once the next one comes, and the last one (the STALE image) must show too
REPEAT_S = 1.0
#: refused tokens, hosts and origins are logged at most this often (with a count)
REFUSAL_LOG_INTERVAL_S = 10.0


def _finite(obj: Any) -> Any:
    """The same structure with NaN and infinities replaced by None (valid JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


class _Snapshot:
    """One frame with its features: swapped in whole by the loop, read whole by viewers."""

    __slots__ = ("frame", "fv", "jpeg", "last")

    def __init__(
        self, frame: Frame, fv: FeatureVector, last: dict[int, overlay.Contour] | None = None
    ) -> None:
        self.frame = frame
        self.fv = fv
        self.jpeg: bytes | None = None  # filled once, by the first viewer that needs it
        #: the last tracked contour of each target that has none now (drawn dashed)
        self.last = last or {}


class _RateMeter:
    """Frames per second from capture times: an exponentially weighted mean interval."""

    def __init__(self, weight: float = 0.1) -> None:
        self._w = weight
        self._last_t: float | None = None
        self._dt: float | None = None
        self.last_seq: int | None = None

    def tick(self, seq: int, t_s: float) -> None:
        if seq == self.last_seq:
            return
        self.last_seq = seq
        if self._last_t is not None and t_s > self._last_t:
            dt = t_s - self._last_t
            self._dt = dt if self._dt is None else self._dt + self._w * (dt - self._dt)
        self._last_t = t_s

    @property
    def fps(self) -> float | None:
        return 1.0 / self._dt if self._dt else None


class StatusServer(OutputBase):
    """Output: the status page and API. ``port`` is the bound port (0 in the config: any)."""

    name = "http"

    def __init__(
        self,
        cfg: HttpConfig,
        metrics: Metrics | None = None,
        identity: dict[str, Any] | None = None,
    ) -> None:
        """``identity``: product, version, config checksum (shown on the page, in metrics)."""
        self.cfg = cfg
        self.metrics = metrics if metrics is not None else Metrics()
        self.identity: dict[str, Any] = {}
        if identity:
            self.set_identity(identity)
        self.port: int | None = None
        self._commands: cmd.CommandQueue | None = None
        self._httpd: _Server | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._fv: FeatureVector | None = None
        self._snap: _Snapshot | None = None
        self._stale: _Snapshot | None = None
        self._rate = _RateMeter()
        self._encode_lock = threading.Lock()
        self._viewers = 0
        self._viewers_lock = threading.Lock()
        self._recording: Callable[[], RecordingStats | None] | None = None
        self._last_contours: dict[int, overlay.Contour] = {}
        self._refusal_lock = threading.Lock()
        self._refusals = 0
        self._refusal_logged_s = -math.inf

    # ------------------------------------------------------------------ Output interface
    def start(self, commands: cmd.CommandQueue) -> None:
        """Bind and serve in a background thread; OutputError if the address is unusable."""
        self._commands = commands
        host, port = self.cfg.host, self.cfg.port
        try:
            family = socket.AF_INET6 if ":" in host else socket.AF_INET
            server_cls = _Server6 if family == socket.AF_INET6 else _Server
            self._httpd = server_cls((host.strip("[]"), port), _Handler)
        except OSError as err:
            raise OutputError(
                f"http: cannot listen on {host}:{port}: {err.strerror or err}"
            ) from None
        self._httpd.status = self
        self.port = int(self._httpd.server_address[1])
        self._stopping.clear()
        self._thread = threading.Thread(
            target=self._httpd.serve_forever,
            kwargs={"poll_interval": 0.1},
            name="sonotrack-http",
            daemon=True,
        )
        self._thread.start()
        where = f"http://{_url_host(host)}:{self.port}/"
        if is_loopback(host):
            log.info("status page at %s", where)
        else:
            log.warning("status page at %s (not loopback: reachable from the network)", where)

    def publish(self, fv: FeatureVector) -> None:
        """Newest features win: a reference swap and a few counters; never blocks."""
        self._fv = fv
        self._rate.tick(fv.seq, fv.t_capture_s)
        self.metrics.observe(fv)

    def publish_frame(self, frame: Frame, fv: FeatureVector) -> None:
        """Newest frame and features win; the JPEG is made later, only if someone watches."""
        self._snap = _Snapshot(frame, fv, self._remember_contours(fv))
        self.publish(fv)

    def _remember_contours(self, fv: FeatureVector) -> dict[int, overlay.Contour]:
        """Keep each tracked target's contour (a reference, no copy); return the remembered
        ones of the targets that have none now. A target no longer listed is forgotten."""
        known = self._last_contours
        ids = {t.target_id for t in fv.targets}
        for tid in [k for k in known if k not in ids]:
            del known[tid]
        missing: dict[int, overlay.Contour] = {}
        for t in fv.targets:
            if t.contour_px and t.status == TargetStatus.TRACKING:
                known[t.target_id] = t.contour_px
            elif not t.contour_px and t.target_id in known:
                missing[t.target_id] = known[t.target_id]
        return missing

    def stop(self) -> None:
        """Stop serving and close every stream; idempotent."""
        self._stopping.set()
        httpd, self._httpd = self._httpd, None
        if httpd is not None:
            httpd.shutdown()
            httpd.server_close()
            httpd.close_connections()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    # ------------------------------------------------------------------ wiring
    def set_identity(self, identity: dict[str, Any]) -> None:
        """Product, version and configuration checksum (the service calls it after a reload)."""
        self.identity = dict(identity)
        self.metrics.set_identity(self.identity)

    def watch_recording(self, provider: Callable[[], RecordingStats | None]) -> None:
        """Show a recorder's state on the page and in the metrics."""
        self._recording = provider
        self.metrics.watch_recording(provider)

    @property
    def url(self) -> str:
        return f"http://{_url_host(self.cfg.host)}:{self.port}/"

    @property
    def viewers(self) -> int:
        return self._viewers

    # ------------------------------------------------------------------ views (HTTP threads)
    def live(self) -> tuple[FeatureVector | None, float]:
        """The newest vector as valid now (expired past its expiry), and now."""
        fv, now_s = self._fv, time.monotonic()
        return (fv.live(now_s) if fv is not None else None), now_s

    def current(self) -> _Snapshot | None:
        """What a viewer should see now: the newest frame, under the newest status once no
        frame has come for STALE_REDRAW_S (redrawn at most once a second), or at once when
        the newest vector has expired."""
        snap, fv = self._snap, self._fv
        live = fv.live(time.monotonic()) if fv is not None else None
        if snap is not None and fv is not None and live is not fv:  # expired, or its servo
            old = self._stale
            if (old is not None and old.frame is snap.frame and old.fv.heartbeat == fv.heartbeat
                    and old.fv.valid == live.valid):
                return old
            self._stale = _Snapshot(snap.frame, live, snap.last)
            return self._stale
        if snap is None or fv is None or fv is snap.fv:
            return snap
        if fv.t_publish_s - snap.fv.t_publish_s < STALE_REDRAW_S:
            return snap
        old = self._stale
        if old is not None and old.frame is snap.frame and fv.t_publish_s - old.fv.t_publish_s < 1:
            return old
        self._stale = _Snapshot(snap.frame, fv, snap.last)
        return self._stale

    def jpeg(self, snap: _Snapshot) -> bytes:
        """The overlay JPEG of a snapshot, drawn once and shared by every viewer."""
        if snap.jpeg is None:
            with self._encode_lock:
                if snap.jpeg is None:
                    img = overlay.draw_overlay(
                        snap.frame.image, snap.fv, self._rate.fps, snap.last
                    )
                    snap.jpeg = overlay.encode_jpeg(img)
        return snap.jpeg

    def status_dict(self) -> dict[str, Any]:
        (fv, now_s), snap = self.live(), self._snap
        rec = self._recording() if self._recording is not None else None
        out: dict[str, Any] = {
            "have_data": fv is not None,
            "identity": self.identity,
            "allow_writes": self.cfg.allow_writes,
            "stream_fps": self.cfg.stream_fps,
            "viewers": self._viewers,
            "frame_size": None,
            "recording": None,
            # what the page must send: the token for writes (http.token), for reads too
            "auth": {"writes": bool(self.cfg.token), "reads": self.cfg.read_token_required},
        }
        if snap is not None:
            h, w = snap.frame.image.shape[:2]
            out["frame_size"] = [int(w), int(h)]
        if rec is not None:
            out["recording"] = {
                "active": rec.active,
                "directory": rec.directory,
                "frames_written": rec.frames_written,
                "frames_dropped": rec.frames_dropped,
                "queued": rec.queued,
                "last_error": rec.last_error,
            }
        if fv is None:
            return out
        flags = fv.flags
        out.update(
            {
                "seq": fv.seq,
                "heartbeat": fv.heartbeat,
                "age_s": max(now_s - fv.t_publish_s, 0.0),
                "data_age_ms": max(now_s - fv.t_capture_s, 0.0) * 1e3,
                "expired": fv.expired(now_s),
                "wall_time_s": fv.wall_time_s,
                "flags": int(flags),
                "flag_names": [f.name for f in StatusFlags if f in flags],
                "running": bool(flags & StatusFlags.RUNNING),
                "paused": bool(flags & StatusFlags.PAUSED),
                "simulated": bool(flags & StatusFlags.SIMULATED),
                # the active profile is a configured one, not the built-in placeholder
                "calibrated": bool(flags & StatusFlags.CALIBRATION_LOADED),
                "feature_log": {
                    "failed": bool(flags & StatusFlags.LOG_FAILED),
                    "lost_lines": fv.feature_log_lost_lines,
                },
                "valid": fv.valid,
                "servo": _servo_status(fv),
                "error_code": fv.error_code,
                "fps": self._rate.fps,
                "proc_ms": fv.proc_ms,
                "latency_ms": fv.latency_ms,
                "dropped_frames": fv.dropped_frames,
                "deadline_misses": fv.deadline_misses,
                "profile": fv.profile,
                "source": {
                    "ok": bool(flags & StatusFlags.SOURCE_OK),
                    "stale": bool(flags & StatusFlags.DATA_STALE),
                },
                "targets": [
                    {
                        "target_id": t.target_id,
                        "status": str(t.status),
                        "valid": t.valid,
                        "reason": t.reason,
                        **{key: getattr(t, f.name) for key, f in TABLE_FEATURES},
                        **{name: getattr(t, name) for name in STATUS_EXTRA_FEATURES},
                        "iterations": t.iterations,
                        "quality": t.quality,
                    }
                    for t in fv.targets
                ],
            }
        )
        return out

    def features_dict(self) -> dict[str, Any] | None:
        fv, _now_s = self.live()
        return fv.to_json_dict() if fv is not None else None

    # ------------------------------------------------------------------ commands
    def command_for(self, path: str, body: dict[str, Any]) -> cmd.Command:
        """Validate one write request and build its command (RequestError if refused)."""
        if path == "/api/acquire":
            _only(body, {"x_px", "y_px", "target_id"}, path)
            x = _number(body, "x_px", path)
            y = _number(body, "y_px", path)
            snap = self._snap
            if snap is None:
                raise RequestError(HTTPStatus.CONFLICT, f"{path}: no frame yet to acquire in")
            h, w = snap.frame.image.shape[:2]
            if not -0.5 <= x <= w - 0.5:
                raise RequestError(
                    HTTPStatus.BAD_REQUEST,
                    f"{path}: x_px = {x:g}: outside the frame (-0.5 .. {w - 0.5:g})",
                )
            if not -0.5 <= y <= h - 0.5:
                raise RequestError(
                    HTTPStatus.BAD_REQUEST,
                    f"{path}: y_px = {y:g}: outside the frame (-0.5 .. {h - 0.5:g})",
                )
            return cmd.AcquireSeed(x, y, _target_id(body, path))
        if path == "/api/release":
            _only(body, {"target_id"}, path)
            return cmd.Release(_target_id(body, path))
        if path == "/api/pause":
            _only(body, set(), path)
            return cmd.Pause()
        if path == "/api/resume":
            _only(body, set(), path)
            return cmd.Resume()
        if path == "/api/servo":
            _only(body, {"action"}, path)
            action = body.get("action")
            if action in ("enable", "disable"):
                return cmd.SetServo(action == "enable")
            raise RequestError(HTTPStatus.BAD_REQUEST,
                               f"{path}: action = {action!r}: must be 'enable' or 'disable'")
        if path == "/api/record":
            _only(body, {"action"}, path)
            action = body.get("action")
            if action == "start":
                return cmd.StartRecording()  # the configured directory: no paths from the web
            if action == "stop":
                return cmd.StopRecording()
            raise RequestError(
                HTTPStatus.BAD_REQUEST, f"{path}: action = {action!r}: must be 'start' or 'stop'"
            )
        raise RequestError(HTTPStatus.NOT_FOUND, f"{path}: no such endpoint")

    def log_refusal(self, client: str, why: str) -> None:
        """One WARNING per REFUSAL_LOG_INTERVAL_S with the count since the last one."""
        with self._refusal_lock:
            self._refusals += 1
            now_s = time.monotonic()
            if now_s - self._refusal_logged_s < REFUSAL_LOG_INTERVAL_S:
                return
            n, self._refusals, self._refusal_logged_s = self._refusals, 0, now_s
        log.warning("status page: refused %s: %s (%d refused since the last such line)",
                    client, why, n)

    def submit(self, command: cmd.Command) -> None:
        if self._commands is None or not self._commands.submit(command):
            raise RequestError(HTTPStatus.SERVICE_UNAVAILABLE, "command queue full: try again")
        log.info("status page: %s", command)

    # ------------------------------------------------------------------ stream accounting
    def _enter_viewer(self) -> bool:
        with self._viewers_lock:
            if self._viewers >= MAX_VIEWERS:
                return False
            self._viewers += 1
            self.metrics.viewers.set(self._viewers)
            return True

    def _leave_viewer(self) -> None:
        with self._viewers_lock:
            self._viewers -= 1
            self.metrics.viewers.set(self._viewers)


def _servo_status(fv: FeatureVector) -> dict[str, Any]:
    """The servo law's state and command as published (``fv`` already live): zeros unless
    valid; ``active`` is the SERVO_ACTIVE bit."""
    c = fv.servo
    v = c.velocity if c is not None else (0.0, 0.0, 0.0)
    return {"active": bool(fv.flags & StatusFlags.SERVO_ACTIVE),
            "valid": bool(c is not None and c.valid), "vx_mm_s": v[0], "vy_mm_s": v[1],
            "wz_deg_s": v[2], "limited": bool(c is not None and c.valid and c.limited),
            "reason": c.reason if c is not None else ""}


# ---------------------------------------------------------------------- validation helpers
def _only(body: dict[str, Any], allowed: set[str], path: str) -> None:
    extra = sorted(set(body) - allowed)
    if extra:
        raise RequestError(
            HTTPStatus.BAD_REQUEST,
            f"{path}: unknown key {extra[0]!r} (allowed: {sorted(allowed) or 'none'})",
        )


def _number(body: dict[str, Any], key: str, path: str) -> float:
    if key not in body:
        raise RequestError(HTTPStatus.BAD_REQUEST, f"{path}: {key} is missing")
    v = body[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise RequestError(HTTPStatus.BAD_REQUEST, f"{path}: {key} = {v!r}: not a finite number")
    return float(v)


def _target_id(body: dict[str, Any], path: str) -> int | None:
    v = body.get("target_id")
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= MAX_TARGET_ID:
        raise RequestError(
            HTTPStatus.BAD_REQUEST,
            f"{path}: target_id = {v!r}: must be an integer 0..{MAX_TARGET_ID} or absent",
        )
    return v


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


# ---------------------------------------------------------------------- HTTP plumbing
class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    status: StatusServer

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.open_connections: set[socket.socket] = set()
        self.connections_lock = threading.Lock()
        super().__init__(*args, **kwargs)

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A client that resets or times out is routine: one debug line, no traceback."""
        err = sys.exc_info()[1]
        if isinstance(err, OSError):
            log.debug("http client %s: %s", client_address, err)
        else:
            log.error(
                "http: request from %s failed: %s: %s", client_address, type(err).__name__, err
            )
            log.debug("http request failure", exc_info=True)

    def close_connections(self) -> None:
        """End every open connection (keep-alive, streams): a stopped server answers nobody."""
        with self.connections_lock:
            conns = list(self.open_connections)
        for conn in conns:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)


class _Server6(_Server):
    address_family = socket.AF_INET6


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"
    timeout = SOCKET_TIMEOUT_S
    server_version = "sonotrackd"
    sys_version = ""

    def setup(self) -> None:
        super().setup()
        with self.server.connections_lock:
            self.server.open_connections.add(self.connection)

    def finish(self) -> None:
        with self.server.connections_lock:
            self.server.open_connections.discard(self.connection)
        with contextlib.suppress(OSError):
            super().finish()

    # quiet: requests go to the debug log, not stderr
    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s %s", self.address_string(), guard.redact(format % args))

    @property
    def status(self) -> StatusServer:
        return self.server.status

    # ---------------------------------------------------------------- responses
    def _send(self, code: int, body: bytes, ctype: str, extra: dict[str, str] | None = None):
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _json(self, code: int, obj: Any) -> None:
        body = json.dumps(_finite(obj), separators=(",", ":")).encode()
        self._send(code, body, "application/json")

    def _error(self, code: int, message: str) -> None:
        self._json(code, {"error": message})

    def _refuse(self, err: RequestError) -> None:
        """Answer a refusal in one line; count it, and log a refused token, Host or Origin
        (someone is knocking) at most once per REFUSAL_LOG_INTERVAL_S."""
        self.status.metrics.refused.labels(code=str(int(err.status))).inc()
        if err.status in (HTTPStatus.UNAUTHORIZED, HTTPStatus.FORBIDDEN):
            self.status.log_refusal(self.client_address[0], str(err))
        if err.close:
            self.close_connection = True  # the body was not read: this connection is done
        extra = {"WWW-Authenticate": 'Bearer realm="sonotrack"'} if err.status == 401 else None
        body = json.dumps({"error": str(err)}, separators=(",", ":")).encode()
        self._send(err.status, body, "application/json", extra)

    def do_GET(self) -> None:  # noqa: N802
        path, _, query = self.path.partition("?")
        cfg = self.status.cfg
        try:
            guard.check_host(cfg, self.headers.get("Host"))
            if path not in ("/", "/index.html"):  # the page itself holds no data: it asks
                guard.check_read_token(cfg, self.headers.get("Authorization"), query)
        except RequestError as err:
            self._refuse(err)
            return
        self._get(path)

    def _get(self, path: str) -> None:
        st = self.status
        if path in ("/", "/index.html"):
            self._send(
                HTTPStatus.OK,
                PAGE_HTML.encode(),
                "text/html; charset=utf-8",
                {
                    "Content-Security-Policy": "default-src 'self'; "
                    "script-src 'unsafe-inline' 'self'; style-src 'unsafe-inline' 'self'; "
                    "frame-ancestors 'none'",
                    "X-Frame-Options": "DENY",
                },
            )
        elif path == "/api/status":
            self._json(HTTPStatus.OK, st.status_dict())
        elif path == "/api/features":
            feats = st.features_dict()
            if feats is None:
                self._error(HTTPStatus.SERVICE_UNAVAILABLE, "no features published yet")
            else:
                self._json(HTTPStatus.OK, feats)
        elif path == "/metrics":
            self._send(HTTPStatus.OK, st.metrics.render(), METRICS_CONTENT_TYPE)
        elif path == "/frame.jpg":
            snap = st.current()
            if snap is None:
                self._error(HTTPStatus.SERVICE_UNAVAILABLE, "no frame published yet")
            else:
                self._send(HTTPStatus.OK, st.jpeg(snap), "image/jpeg")
        elif path == "/stream.mjpg":
            self._stream()
        else:
            self._error(HTTPStatus.NOT_FOUND, f"{path}: no such page")

    def do_POST(self) -> None:  # noqa: N802
        """Host, Origin, token and allow_writes are checked before the body is read."""
        path = self.path.split("?", 1)[0]
        st = self.status
        try:
            guard.check_host(st.cfg, self.headers.get("Host"))
            guard.check_origin(self.headers.get("Origin"), self.headers.get("Host"),
                               st.cfg.allowed_origins)
            guard.check_write_token(st.cfg, self.headers.get("Authorization"))
            if not st.cfg.allow_writes:
                raise RequestError(
                    HTTPStatus.FORBIDDEN,
                    f"{path}: writes are disabled (http.allow_writes = false)",
                    close=True,
                )
            body = self._read_json(path)
            command = st.command_for(path, body)
            st.submit(command)
        except RequestError as err:
            self._refuse(err)
            return
        self._json(HTTPStatus.ACCEPTED, {"ok": True, "command": type(command).__name__})

    def do_OPTIONS(self) -> None:  # noqa: N802
        """No CORS preflight is ever granted: another site's page cannot write here."""
        self.close_connection = True
        self._error(HTTPStatus.FORBIDDEN, "cross-origin requests are not allowed")

    def _read_json(self, path: str) -> dict[str, Any]:
        ctype = (self.headers.get("Content-Type") or "").split(";", 1)[0].strip().lower()
        length = guard.body_length(
            self.headers.get("Content-Length"), self.headers.get("Transfer-Encoding"), path
        )
        raw = self.rfile.read(length) if length else b""
        return guard.parse_body(raw, ctype, path)

    def _client_gone(self, wait_s: float) -> bool:
        """Wait up to ``wait_s`` (in short steps, so stop() is prompt); True if the viewer
        closed the connection (noticed even while no new frame is being sent)."""
        end_s = time.monotonic() + wait_s
        while not self.status._stopping.is_set():
            left_s = end_s - time.monotonic()
            if left_s <= 0:
                return False
            readable, _, _ = select.select([self.connection], [], [], min(left_s, 0.25))
            if readable:
                try:
                    data = self.connection.recv(4096)  # a viewer sends nothing more
                except OSError:
                    return True
                if not data:
                    return True
        return True

    def _stream(self) -> None:
        """multipart/x-mixed-replace JPEGs at most stream_fps, each frame at most once."""
        st = self.status
        if not st._enter_viewer():
            self._error(HTTPStatus.SERVICE_UNAVAILABLE, f"at most {MAX_VIEWERS} viewers")
            return
        try:
            self.close_connection = True
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={_BOUNDARY}")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            # each part is followed at once by the next boundary: a browser shows a part only
            # once it knows the part has ended, and the last one (say, the STALE image after
            # the loop went quiet) must not wait for a frame that may never come
            self.wfile.write(f"--{_BOUNDARY}\r\n".encode())
            period_s = 1.0 / st.cfg.stream_fps
            sent: _Snapshot | None = None
            next_s = sent_s = time.monotonic()
            while not st._stopping.is_set():
                snap = st.current()
                new = snap is not None and snap is not sent
                if new or (sent is not None and time.monotonic() - sent_s >= REPEAT_S):
                    snap = snap if new else sent
                    jpeg = st.jpeg(snap)
                    self.wfile.write(
                        f"Content-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n\r\n".encode()
                        + jpeg
                        + f"\r\n--{_BOUNDARY}\r\n".encode()
                    )
                    self.wfile.flush()
                    if new:
                        st.metrics.stream_frames.inc()
                    sent, sent_s = snap, time.monotonic()
                next_s = max(next_s + period_s, time.monotonic())
                if self._client_gone(max(next_s - time.monotonic(), 0.0)):
                    break
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            pass  # the viewer went away
        finally:
            st._leave_viewer()
