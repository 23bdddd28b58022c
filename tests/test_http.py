"""Status server over real sockets: JSON API, overlay JPEG, MJPEG stream, metrics, writes."""

from __future__ import annotations

import dataclasses
import http.client
import json
import logging
import math
import select
import socket
import threading
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest
from conftest import wait_until
from http_support import make_frame, make_fv, truth_targets
from prometheus_client.parser import text_string_to_metric_families

from daemon import commands as cmd
from daemon.drivers.http import HttpConfig, StatusServer
from daemon.errors import OutputError
from daemon.features import StatusFlags, TargetStatus
from daemon.outputs import RecordingStats


@pytest.fixture
def server():
    servers: list[StatusServer] = []

    def make(**cfg) -> tuple[StatusServer, cmd.CommandQueue]:
        qsize = cfg.pop("_qsize", 64)
        cfg.setdefault("port", 0)
        srv = StatusServer(HttpConfig(**cfg))
        q = cmd.CommandQueue(maxsize=qsize)
        srv.start(q)
        servers.append(srv)
        return srv, q

    yield make
    for s in servers:
        s.stop()


def _get(srv: StatusServer, path: str, headers: dict | None = None) -> tuple[int, bytes, dict]:
    req = urllib.request.Request(srv.url.rstrip("/") + path, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, r.read(), dict(r.headers)
    except urllib.error.HTTPError as err:
        return err.code, err.read(), dict(err.headers)


def _post(srv, path, body=None, raw: bytes | None = None, ctype="application/json"):
    data = raw if raw is not None else json.dumps(body if body is not None else {}).encode()
    req = urllib.request.Request(
        srv.url.rstrip("/") + path,
        data=data,
        method="POST",
        headers={"Content-Type": ctype} if ctype else {},
    )
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def _feed(srv: StatusServer, n: int, t0_s: float = 50.0, period_s: float = 0.04, **fv_kw):
    targets = fv_kw.pop("targets", truth_targets(0))
    fv = None
    for i in range(n):
        fv = make_fv(i, targets, t_capture_s=t0_s + i * period_s, **fv_kw)
        srv.publish_frame(make_frame(i), fv)
        srv.publish(fv)  # as the fan-out does: publish_frame then publish, same vector
    return fv


def test_ephemeral_ports_let_servers_run_side_by_side(server, caplog):
    caplog.set_level(logging.INFO, logger="sonotrack.http")
    a, _ = server()
    b, _ = server()
    assert a.port and b.port and a.port != b.port
    assert any(f":{a.port}/" in r.getMessage() for r in caplog.records)
    assert _get(a, "/api/status")[0] == 200 and _get(b, "/api/status")[0] == 200


def test_busy_port_is_one_clear_output_error(server):
    a, _ = server()
    other = StatusServer(HttpConfig(port=a.port))
    with pytest.raises(OutputError) as err:
        other.start(cmd.CommandQueue())
    assert f"127.0.0.1:{a.port}" in str(err.value) and "\n" not in str(err.value)


def test_before_any_data_the_api_says_so(server):
    srv, _ = server()
    code, body, _ = _get(srv, "/api/status")
    st = json.loads(body)
    assert code == 200 and st["have_data"] is False and st["frame_size"] is None
    assert _get(srv, "/api/features")[0] == 503
    assert _get(srv, "/frame.jpg")[0] == 503
    code, body, headers = _get(srv, "/")
    assert code == 200 and b"<title>sonotrack" in body
    assert headers["Content-Type"].startswith("text/html")
    assert _get(srv, "/nope")[0] == 404


def test_status_and_features_describe_the_newest_vector(server):
    srv, _ = server()
    last = _feed(srv, 30)
    st = json.loads(_get(srv, "/api/status")[1])
    assert st["have_data"] and st["valid"] and st["running"] and not st["paused"]
    assert st["seq"] == 29 and st["frame_size"] == [640, 480]
    assert st["source"] == {"ok": True, "stale": False}
    assert st["fps"] == pytest.approx(25.0, rel=1e-6)  # from the capture times fed in
    assert st["latency_ms"] == last.latency_ms and st["proc_ms"] == last.proc_ms
    assert "FEATURES_VALID" in st["flag_names"]
    by_id = {t["target_id"]: t for t in st["targets"]}
    truth = {t.target_id: t for t in last.targets}
    assert set(by_id) == {0, 1}
    for tid, t in truth.items():
        assert by_id[tid]["area_mm2"] == pytest.approx(t.area_mm2)
        assert by_id[tid]["cx_mm"] == pytest.approx(t.cx_mm)
        assert by_id[tid]["theta_deg"] == pytest.approx(t.theta_mm_deg)
        assert by_id[tid]["status"] == "tracking" and by_id[tid]["valid"] is True
    feats = json.loads(_get(srv, "/api/features")[1])
    assert feats == json.loads(json.dumps(last.to_json_dict()))


def _jpeg(srv) -> np.ndarray:
    code, body, headers = _get(srv, "/frame.jpg")
    assert code == 200 and headers["Content-Type"] == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (480, 640, 3)
    return img


def _is_green(px) -> bool:
    b, g, r = (int(v) for v in px)
    return g > 150 and g > r + 60 and g > b + 60


def test_overlay_draws_contour_centre_and_axes_where_the_target_is(server):
    srv, _ = server()
    _feed(srv, 1)
    img = _jpeg(srv)
    for t in truth_targets(0):
        on = [p for p in t.contour_px[::8]]
        hits = sum(_is_green(img[int(round(y)), int(round(x))]) for x, y in on)
        assert hits >= 0.8 * len(on), f"target {t.target_id}: contour not drawn"
        c = img[int(round(t.cy_px)), int(round(t.cx_px))]
        assert c[2] > 150 and c[2] > c[1] + 60  # the red centre marker
    # the tilted target (30 deg CCW on screen): its major axis runs up-right, not down-right
    t1 = next(t for t in truth_targets(0) if t.target_id == 1)
    th = math.radians(t1.theta_deg)
    d = 0.6 * t1.semi_major_px
    up_right = img[int(round(t1.cy_px - d * math.sin(th))), int(round(t1.cx_px + d * math.cos(th)))]
    down_right = img[
        int(round(t1.cy_px + d * math.sin(th))), int(round(t1.cx_px + d * math.cos(th)))
    ]
    assert _is_green(up_right) and not _is_green(down_right)


def test_overlay_marks_lost_targets_and_invalid_data(server):
    srv, _ = server()
    lost = truth_targets(0, status=TargetStatus.LOST)
    flags = StatusFlags.RUNNING | StatusFlags.SOURCE_OK | StatusFlags.TRACKING_LOST
    _feed(srv, 1, targets=lost, flags=flags)
    img = _jpeg(srv)
    t = lost[0]
    x, y = t.contour_px[0]
    b, g, r = (int(v) for v in img[int(round(y)), int(round(x))])
    assert r > 150 and r > g + 60  # drawn red, not green
    st = json.loads(_get(srv, "/api/status")[1])
    assert st["valid"] is False and st["targets"][0]["status"] == "lost"


class _StreamClient:
    """A minimal MJPEG client on a raw socket (so "nothing more arrived" can be checked)."""

    def __init__(self, srv: StatusServer) -> None:
        self.sock = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
        self.sock.sendall(b"GET /stream.mjpg HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        self.buf = b""
        head = self._until(b"\r\n\r\n").decode()
        assert head.startswith("HTTP/1.1 200"), head
        assert "multipart/x-mixed-replace" in head
        self.boundary = head.split("boundary=", 1)[1].split("\r\n", 1)[0].strip()
        assert self._until(b"\r\n") == f"--{self.boundary}".encode()  # the first one at once

    def _fill(self) -> None:
        chunk = self.sock.recv(65536)
        if not chunk:
            raise EOFError("stream closed")
        self.buf += chunk

    def _until(self, sep: bytes) -> bytes:
        while sep not in self.buf:
            self._fill()
        out, self.buf = self.buf.split(sep, 1)
        return out

    def _exactly(self, n: int) -> bytes:
        while len(self.buf) < n:
            self._fill()
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def part(self) -> bytes:
        """The next JPEG."""
        headers = self._until(b"\r\n\r\n").decode().strip().splitlines()
        length = next(
            int(h.split(":")[1]) for h in headers if h.lower().startswith("content-length")
        )
        data = self._exactly(length)
        assert data[:2] == b"\xff\xd8"
        # the part is closed by the next boundary at once (a browser shows it only then)
        closing = f"\r\n--{self.boundary}\r\n".encode()
        assert self._exactly(len(closing)) == closing
        return data

    def quiet_for(self, seconds: float) -> bool:
        """True when nothing at all arrives for that long."""
        if self.buf:
            return False
        ready, _, _ = select.select([self.sock], [], [], seconds)
        return not ready

    def close(self) -> None:
        self.sock.close()


def _metric(srv, name: str, labels: dict | None = None) -> float | None:
    text = _get(srv, "/metrics")[1].decode()
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            if s.name == name and (
                labels is None or all(s.labels.get(k) == v for k, v in labels.items())
            ):
                return s.value
    return None


def test_stream_is_encoded_only_for_viewers_and_each_frame_at_most_once(server):
    srv, _ = server(stream_fps=20.0)
    _feed(srv, 5)
    assert _metric(srv, "sonotrack_http_stream_frames_total") == 0  # nobody watched
    client = _StreamClient(srv)
    try:
        first = client.part()
        img = cv2.imdecode(np.frombuffer(first, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (480, 640, 3)
        assert json.loads(_get(srv, "/api/status")[1])["viewers"] == 1
        assert client.quiet_for(0.5)  # no new frame: nothing sent (10 stream periods)
        srv.publish_frame(make_frame(99), make_fv(99, truth_targets(1)))
        second = client.part()
        assert second != first
    finally:
        client.close()
    assert wait_until(lambda: json.loads(_get(srv, "/api/status")[1])["viewers"] == 0, 20.0, 0.05)
    assert _metric(srv, "sonotrack_http_stream_frames_total") == 2


def test_stream_rate_is_capped_below_the_frame_rate(server):
    srv, _ = server(stream_fps=2.0)
    stop = threading.Event()

    def loop():
        i = 0
        while not stop.is_set():
            srv.publish_frame(make_frame(i), make_fv(i))
            i += 1
            time.sleep(0.02)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    client = _StreamClient(srv)
    try:
        t0 = time.monotonic()
        parts = 0
        while time.monotonic() - t0 < 1.6:
            client.part()
            parts += 1
    finally:
        stop.set()
        client.close()
        th.join()
    # about 1.6 s * 2 fps (+1 at once, +1 in flight); frames were published at ~50 fps
    assert 2 <= parts <= 6


def _body_ok(srv, path, body, expected):
    code, reply = _post(srv, path, body)
    assert code == 202, reply
    assert reply["command"] == type(expected).__name__


def test_writes_become_commands_on_the_queue(server):
    srv, q = server()
    _feed(srv, 1)
    _body_ok(srv, "/api/acquire", {"x_px": 268.5, "y_px": 227.0}, cmd.AcquireSeed(0, 0))
    _body_ok(srv, "/api/acquire", {"x_px": 10, "y_px": 20, "target_id": 1}, cmd.AcquireSeed(0, 0))
    _body_ok(srv, "/api/pause", None, cmd.Pause())
    _body_ok(srv, "/api/resume", {}, cmd.Resume())
    _body_ok(srv, "/api/release", {"target_id": 0}, cmd.Release())
    _body_ok(srv, "/api/release", {}, cmd.Release())
    _body_ok(srv, "/api/record", {"action": "start"}, cmd.StartRecording())
    _body_ok(srv, "/api/record", {"action": "stop"}, cmd.StopRecording())
    assert q.drain() == [
        cmd.AcquireSeed(268.5, 227.0, None),
        cmd.AcquireSeed(10.0, 20.0, 1),
        cmd.Pause(),
        cmd.Resume(),
        cmd.Release(0),
        cmd.Release(None),
        cmd.StartRecording(None),
        cmd.StopRecording(),
    ]


@pytest.mark.parametrize(
    ("path", "raw", "code", "words"),
    [
        ("/api/acquire", b"{x_px: 1}", 400, "bad JSON"),
        ("/api/acquire", b"[1, 2]", 400, "JSON object"),
        ("/api/acquire", b'{"x_px": 640, "y_px": 10}', 400, "x_px = 640"),
        ("/api/acquire", b'{"x_px": 10, "y_px": -3}', 400, "y_px = -3"),
        ("/api/acquire", b'{"x_px": true, "y_px": 10}', 400, "x_px = True"),
        ("/api/acquire", b'{"x_px": "1", "y_px": 10}', 400, "not a finite number"),
        ("/api/acquire", b'{"x_px": NaN, "y_px": 10}', 400, "not a finite number"),
        ("/api/acquire", b'{"y_px": 10}', 400, "x_px is missing"),
        ("/api/acquire", b'{"x_px": 1, "y_px": 1, "id": 1}', 400, "unknown key 'id'"),
        ("/api/acquire", b'{"x_px": 1, "y_px": 1, "target_id": 99}', 400, "target_id = 99"),
        ("/api/release", b'{"target_id": -1}', 400, "target_id = -1"),
        ("/api/pause", b'{"now": 1}', 400, "unknown key 'now'"),
        ("/api/record", b'{"action": "erase"}', 400, "'start' or 'stop'"),
        ("/api/record", b'{"directory": "/etc"}', 400, "unknown key 'directory'"),
        ("/api/shutdown", b"{}", 404, "no such endpoint"),
    ],
)
def test_bad_writes_are_refused_with_one_line_and_nothing_queued(server, path, raw, code, words):
    srv, q = server()
    _feed(srv, 1)
    got, reply = _post(srv, path, raw=raw)
    assert got == code
    assert words in reply["error"] and "\n" not in reply["error"]
    assert q.drain() == []


def test_writes_need_json_content_type_and_a_small_body(server):
    srv, q = server()
    _feed(srv, 1)
    code, reply = _post(srv, "/api/pause", raw=b"x=1", ctype="application/x-www-form-urlencoded")
    assert code == 415 and "application/json" in reply["error"]
    code, reply = _post(srv, "/api/pause", raw=b" " * 10000)
    assert code == 413
    assert q.drain() == []


def test_acquire_before_any_frame_is_a_conflict(server):
    srv, q = server()
    code, reply = _post(srv, "/api/acquire", {"x_px": 1, "y_px": 1})
    assert code == 409 and "no frame" in reply["error"]
    assert q.drain() == []


def test_read_only_server_refuses_every_write(server):
    srv, q = server(allow_writes=False)
    _feed(srv, 1)
    for path, body in (
        ("/api/acquire", {"x_px": 5, "y_px": 5}),
        ("/api/pause", {}),
        ("/api/release", {}),
        ("/api/record", {"action": "start"}),
    ):
        code, reply = _post(srv, path, body)
        assert code == 403 and "allow_writes" in reply["error"]
    assert q.drain() == []
    assert json.loads(_get(srv, "/api/status")[1])["allow_writes"] is False


def test_full_command_queue_is_503_not_a_hang(server):
    srv, q = server(_qsize=1)
    _feed(srv, 1)
    assert _post(srv, "/api/pause", {})[0] == 202
    code, reply = _post(srv, "/api/resume", {})
    assert code == 503 and "queue full" in reply["error"]
    assert q.drain() == [cmd.Pause()]


def test_loopback_server_refuses_foreign_host_names(server):
    srv, q = server()
    _feed(srv, 1)
    assert _get(srv, "/api/status", {"Host": "attacker.example:80"})[0] == 403
    assert _get(srv, "/api/status", {"Host": f"localhost:{srv.port}"})[0] == 200
    req = urllib.request.Request(
        srv.url + "api/pause",
        data=b"{}",
        method="POST",
        headers={"Content-Type": "application/json", "Host": "rebound.example"},
    )
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(req, timeout=5)
    assert err.value.code == 403
    assert q.drain() == []


def test_binding_beyond_loopback_is_explicit_and_warned(server, caplog):
    caplog.set_level(logging.INFO, logger="sonotrack.http")
    srv, _ = server(host="0.0.0.0", token="0123456789abcdef", allowed_hosts=["cart-7.example"])
    assert any(
        r.levelno == logging.WARNING and "not loopback" in r.getMessage() for r in caplog.records
    )
    with socket.create_connection(("127.0.0.1", srv.port), timeout=5):
        pass
    # the names the operator allowed are answered, others not (tests/test_http_access.py)
    assert _get(srv, "/api/status", {"Host": "cart-7.example:8080"})[0] == 200
    assert _get(srv, "/api/status", {"Host": "other.example:8080"})[0] == 403


def test_metrics_count_frames_drops_misses_and_track_targets(server):
    srv, _ = server()
    targets = truth_targets(0)
    for i in range(10):  # cumulative counters from the loop: 3 drops, 1 miss by the end
        fv = make_fv(
            i, targets, dropped=min(i, 3), misses=1 if i >= 7 else 0, proc_ms=12.0, latency_ms=30.0
        )
        srv.publish_frame(make_frame(i), fv)
        srv.publish(fv)
    srv.publish(make_fv(9, targets))  # a heartbeat, same frame: not a frame
    assert _metric(srv, "sonotrack_frames_total") == 10
    assert _metric(srv, "sonotrack_heartbeats_total") == 11
    assert _metric(srv, "sonotrack_dropped_frames_total") == 3
    assert _metric(srv, "sonotrack_deadline_misses_total") == 1
    assert _metric(srv, "sonotrack_processing_seconds_count") == 10
    assert _metric(srv, "sonotrack_processing_seconds_sum") == pytest.approx(0.12)
    assert _metric(srv, "sonotrack_latency_seconds_bucket", {"le": "0.025"}) == 0
    assert _metric(srv, "sonotrack_latency_seconds_bucket", {"le": "0.03"}) == 10
    assert _metric(srv, "sonotrack_source_ok") == 1
    assert _metric(srv, "sonotrack_target_valid", {"target": "1"}) == 1
    assert (
        _metric(
            srv, "sonotrack_target_status", {"target": "0", "sonotrack_target_status": "tracking"}
        )
        == 1
    )
    # the source goes away and target 1 is released
    flags = StatusFlags.RUNNING | StatusFlags.DATA_STALE
    srv.publish(make_fv(10, (targets[0],), flags=flags))
    assert _metric(srv, "sonotrack_source_ok") == 0
    assert _metric(srv, "sonotrack_data_stale") == 1
    assert _metric(srv, "sonotrack_target_valid", {"target": "1"}) == 0
    assert (
        _metric(srv, "sonotrack_target_status", {"target": "1", "sonotrack_target_status": "idle"})
        == 1
    )
    assert _metric(srv, "sonotrack_status_flag", {"flag": "DATA_STALE"}) == 1


def test_recording_state_shows_in_status_and_metrics(server):
    srv, _ = server()
    stats = RecordingStats(
        active=True,
        directory="/var/lib/sonotrack/rec",
        frames_written=41,
        frames_dropped=2,
        queued=3,
    )
    srv.watch_recording(lambda: stats)
    st = json.loads(_get(srv, "/api/status")[1])
    assert st["recording"]["frames_written"] == 41 and st["recording"]["active"] is True
    assert _metric(srv, "sonotrack_recording_dropped_frames_total") == 2
    assert _metric(srv, "sonotrack_recording_active") == 1
    srv.watch_recording(lambda: None)  # recording stopped
    assert _metric(srv, "sonotrack_recording_active") == 0
    assert json.loads(_get(srv, "/api/status")[1])["recording"] is None


def test_stop_closes_the_port_and_ends_streams(server):
    srv, _ = server()
    _feed(srv, 1)
    client = _StreamClient(srv)
    client.part()
    keep_alive = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=5)
    keep_alive.request("GET", "/api/status")
    assert keep_alive.getresponse().read()  # HTTP/1.1: the connection stays open
    port = srv.port
    srv.stop()
    srv.stop()  # idempotent
    with pytest.raises(EOFError):  # the stream ends, no hang
        while True:
            client._fill()
    client.close()
    with pytest.raises((OSError, http.client.HTTPException)):  # nobody answers any more
        keep_alive.request("GET", "/api/status")
        keep_alive.getresponse()
    keep_alive.close()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=2).close()


def test_the_daemon_builds_the_server_with_its_identity():
    from daemon.config import settings_checksum, settings_from_dict
    from daemon.outputs import build_outputs

    settings = settings_from_dict({"http": {"port": 0}, "modbus": {"tcp": {"enabled": False}}})
    servers = [o for o in build_outputs(settings) if isinstance(o, StatusServer)]
    assert len(servers) == 1
    srv = servers[0]
    srv.start(cmd.CommandQueue())
    try:
        ident = json.loads(_get(srv, "/api/status")[1])["identity"]
        assert ident["config_checksum"] == settings_checksum(settings)
        assert (
            _metric(
                srv,
                "sonotrack_info",
                {"config_checksum": f"{ident['config_checksum']:08x}", "version": ident["version"]},
            )
            == 1
        )
        srv.set_identity({**ident, "config_checksum": 0xABCDEF01})  # after a reload
        assert json.loads(_get(srv, "/api/status")[1])["identity"]["config_checksum"] == 0xABCDEF01
        assert _metric(srv, "sonotrack_info", {"config_checksum": "abcdef01"}) == 1
    finally:
        srv.stop()


def test_without_new_frames_the_image_follows_the_newest_status(server):
    """A source that stops: the last frame is shown again without its (now stale) contours
    once heartbeats say the data is stale, so the image never keeps saying VALID."""
    srv, _ = server(stream_fps=20.0)
    _feed(srv, 1)
    client = _StreamClient(srv)
    try:
        first = cv2.imdecode(np.frombuffer(client.part(), np.uint8), cv2.IMREAD_COLOR)
        t = truth_targets(0)[0]
        on_contour = [(int(round(y)), int(round(x))) for x, y in t.contour_px[::8]]
        assert sum(_is_green(first[p]) for p in on_contour) >= 0.8 * len(on_contour)
        stale = tuple(
            dataclasses.replace(x, valid=False, status=TargetStatus.LOST, contour_px=None)
            for x in truth_targets(0)
        )
        flags = StatusFlags.RUNNING | StatusFlags.DATA_STALE
        end = time.monotonic() + 0.7
        while time.monotonic() < end:  # heartbeats only, no frame
            srv.publish(make_fv(0, stale, flags=flags))
            time.sleep(0.05)
        again = cv2.imdecode(np.frombuffer(client.part(), np.uint8), cv2.IMREAD_COLOR)
    finally:
        client.close()
    assert sum(_is_green(again[p]) for p in on_contour) == 0
    # same frame underneath: away from the overlay the pixels agree
    assert np.abs(again[100:140, 200:260].astype(int) - first[100:140, 200:260]).mean() < 3


def _red(view: np.ndarray) -> np.ndarray:
    b, g, r = (view[:, :, i].astype(int) for i in range(3))
    return (r > 180) & (g < 120) & (b < 120)


def test_a_lost_target_is_drawn_dashed_red_at_its_last_contour_with_the_reason(server):
    from http_support import scene_image, scene_target

    from daemon.drivers.http import overlay

    srv, _ = server()
    image = scene_image(2)
    tracked = (scene_target(0), scene_target(1))
    srv.publish_frame(make_frame(1, image), make_fv(1, tracked))
    lost = (scene_target(0, TargetStatus.LOST, "quality 0.1 below 0.3"), scene_target(1))
    srv.publish_frame(make_frame(2, image), make_fv(2, lost))
    img = _jpeg(srv)
    assert srv.current().last == {0: tracked[0].contour_px}  # only the one without a contour
    pts = np.asarray(tracked[0].contour_px)
    dense = np.concatenate([np.linspace(p, q, 6, endpoint=False)
                            for p, q in zip(pts, np.roll(pts, -1, axis=0), strict=True)])
    on_contour = [_red(img[round(y) : round(y) + 1, round(x) : round(x) + 1]).any()
                  for x, y in dense]
    assert 0.3 < np.mean(on_contour) < 0.9  # red along the old contour, with gaps: dashed
    x1, y1 = tracked[1].contour_px[0]
    assert not _red(img[int(y1) - 2 : int(y1) + 3, int(x1) - 2 : int(x1) + 3]).any()
    # the label says why (drawn by the overlay beside the old contour)
    plain = overlay.draw_overlay(image, make_fv(2, lost), None)
    with_reason = overlay.draw_overlay(image, make_fv(2, lost), None, srv.current().last)
    assert (plain != with_reason).any()
    # released: forgotten
    srv.publish_frame(make_frame(3, image), make_fv(3, (scene_target(1),)))
    assert srv.current().last == {} and 0 not in srv._last_contours


def test_stale_data_is_drawn_as_stale_not_as_a_lost_source():
    from daemon.drivers.http import overlay

    fv = make_fv(1)
    assert overlay.state_of(fv.as_expired()) == "STALE"
    lost = dataclasses.replace(fv, flags=fv.flags & ~StatusFlags.SOURCE_OK)
    assert overlay.state_of(lost) == "SOURCE LOST"
    paused = dataclasses.replace(fv, flags=fv.flags | StatusFlags.PAUSED)
    assert overlay.state_of(paused) == "PAUSED"
    assert len({overlay.STATE_COLOURS[s] for s in ("STALE", "SOURCE LOST", "PAUSED")}) == 3
