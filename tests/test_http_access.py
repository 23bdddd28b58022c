"""Who the status page answers beyond loopback: the token, the Origin, the Host, the body.

Real servers on ephemeral ports, real sockets (http.client, so Host, Origin and Authorization
are exactly what a browser, curl or an attacker's page would send).
"""

from __future__ import annotations

import http.client
import json
import logging
import socket

import numpy as np
import pytest
from http_support import make_frame, make_fv

from daemon import commands as cmd
from daemon.config import settings_from_dict
from daemon.drivers.http import HttpConfig, StatusServer
from daemon.drivers.http.guard import MAX_JSON_DEPTH, json_depth
from daemon.errors import ConfigError

TOKEN = "0123456789abcdef-cart7"


@pytest.fixture
def server():
    servers: list[StatusServer] = []

    def make(**cfg) -> tuple[StatusServer, cmd.CommandQueue]:
        cfg.setdefault("port", 0)
        srv = StatusServer(HttpConfig(**cfg))
        q = cmd.CommandQueue(maxsize=64)
        srv.start(q)
        servers.append(srv)
        fv = make_fv(1)
        srv.publish_frame(make_frame(1, np.full((480, 640), 90, np.uint8)), fv)
        return srv, q

    yield make
    for s in servers:
        s.stop()


def request(srv, method: str, path: str, body: bytes | None = None, **headers: str):
    """(status, JSON or bytes, headers) of one request to 127.0.0.1, headers as given."""
    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=5)
    try:
        hdrs = {"Host": f"127.0.0.1:{srv.port}"}
        if body is not None:
            hdrs["Content-Type"] = "application/json"
        hdrs.update({k.replace("_", "-"): v for k, v in headers.items()})
        conn.request(method, path, body=body, headers=hdrs)
        r = conn.getresponse()
        raw = r.read()
        ctype = r.getheader("Content-Type") or ""
        return r.status, (json.loads(raw) if "json" in ctype else raw), dict(r.getheaders())
    finally:
        conn.close()


def post(srv, path: str, obj=None, **headers: str):
    return request(srv, "POST", path, json.dumps(obj or {}).encode(), **headers)


def bearer(token: str = TOKEN) -> str:
    return f"Bearer {token}"


# ---------------------------------------------------------------------- configuration
@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.20", "::"])
def test_beyond_loopback_a_token_is_required_to_start(host):
    with pytest.raises(ConfigError) as err:
        settings_from_dict({"http": {"host": host}})
    line = str(err.value)
    assert "http.token: required" in line and host in line and "\n" not in line
    settings_from_dict({"http": {"host": host, "token": TOKEN}})  # with one it starts
    settings_from_dict({"http": {"host": host, "enabled": False}})  # and off it needs none


def test_a_weak_token_is_refused_without_echoing_it():
    with pytest.raises(ConfigError) as err:
        settings_from_dict({"http": {"host": "0.0.0.0", "token": "hunter2"}})
    assert "at least 16" in str(err.value) and "hunter2" not in str(err.value)
    assert TOKEN not in repr(HttpConfig(host="0.0.0.0", token=TOKEN))


def test_reads_behind_a_token_need_one_and_hosts_are_bare_names():
    with pytest.raises(ConfigError, match="read_token_required = true needs http.token"):
        settings_from_dict({"http": {"read_token_required": True}})
    with pytest.raises(ConfigError, match="bare host name"):
        settings_from_dict({"http": {"allowed_hosts": ["cart-7.local:8080"]}})


# ---------------------------------------------------------------------- writes
def test_beyond_loopback_writes_need_the_bearer_token(server):
    srv, q = server(host="0.0.0.0", token=TOKEN)
    code, reply, hdrs = post(srv, "/api/pause")
    assert code == 401 and "Authorization: Bearer" in reply["error"]
    assert hdrs.get("WWW-Authenticate", "").startswith("Bearer")
    code, reply, _ = post(srv, "/api/pause", Authorization=bearer("wrong-token-0123456789"))
    assert code == 401 and reply["error"] == "wrong token"
    code, reply, _ = post(srv, "/api/pause", Authorization=f"Basic {TOKEN}")
    assert code == 401
    assert q.drain() == []
    code, reply, _ = post(srv, "/api/pause", Authorization=bearer())
    assert code == 202, reply
    assert q.drain() == [cmd.Pause()]


def test_writes_from_a_foreign_origin_are_refused_even_with_the_token(server):
    srv, q = server(host="0.0.0.0", token=TOKEN)
    for origin in ("http://attacker.example", f"http://127.0.0.1:{srv.port + 1}", "null",
                   f"https://127.0.0.1:{srv.port}"):
        code, reply, _ = post(srv, "/api/pause", Authorization=bearer(), Origin=origin)
        assert code == 403 and "origin" in reply["error"], origin
    assert q.drain() == []
    code, _, _ = post(srv, "/api/pause", Authorization=bearer(), Origin=f"http://127.0.0.1:{srv.port}")
    assert code == 202
    assert q.drain() == [cmd.Pause()]


def test_behind_a_tls_proxy_the_configured_origin_may_write(server):
    """A reverse proxy serves the page as https://cart-7.example.org: the browser's Origin is
    that, not http://<Host>. Named in http.allowed_origins it may write; nothing else more."""
    srv, q = server(host="0.0.0.0", token=TOKEN,
                    allowed_origins=["https://Cart-7.example.org"])
    code, reply, _ = post(srv, "/api/pause", Authorization=bearer(),
                          Origin="https://cart-7.example.org")
    assert code == 202, reply
    assert q.drain() == [cmd.Pause()]
    for origin in ("http://cart-7.example.org", "https://cart-7.example.org:8443",
                   "https://evil.example", "https://cart-7.example.org.evil.example"):
        code, reply, _ = post(srv, "/api/pause", Authorization=bearer(), Origin=origin)
        assert code == 403 and "origin" in reply["error"], origin
    code, reply, _ = post(srv, "/api/pause", Origin="https://cart-7.example.org")
    assert code == 401  # the origin is no credential: the token is still needed
    assert q.drain() == []


@pytest.mark.parametrize("origin", ["cart-7.example.org", "https://cart-7/page",
                                    "ftp://cart-7", "https://*.example.org", "https://x:99999"])
def test_allowed_origins_are_plain_origins(origin):
    with pytest.raises(ConfigError) as err:
        settings_from_dict({"http": {"allowed_origins": [origin]}})
    assert "scheme://host[:port]" in str(err.value) and "\n" not in str(err.value)


def test_a_loopback_page_refuses_foreign_origins_too(server):
    srv, q = server()
    code, reply, _ = post(srv, "/api/release", Origin="http://evil.example")
    assert code == 403
    code, _, _ = post(srv, "/api/release", Origin=f"http://localhost:{srv.port}",
                      Host=f"localhost:{srv.port}")
    assert code == 202
    assert q.drain() == [cmd.Release(None)]


def test_no_cors_preflight_is_ever_granted(server):
    srv, _ = server(host="0.0.0.0", token=TOKEN)
    code, reply, hdrs = request(srv, "OPTIONS", "/api/pause", Origin="http://attacker.example",
                                Access_Control_Request_Method="POST")
    assert code == 403 and "Access-Control-Allow-Origin" not in hdrs


# ---------------------------------------------------------------------- reads
def test_reads_are_open_by_default_and_behind_the_token_when_asked(server):
    open_srv, _ = server(host="0.0.0.0", token=TOKEN)
    assert request(open_srv, "GET", "/api/status")[0] == 200
    srv, _ = server(host="0.0.0.0", token=TOKEN, read_token_required=True)
    for path in ("/api/status", "/api/features", "/metrics", "/frame.jpg"):
        code, reply, _ = request(srv, "GET", path)
        assert code == 401 and "read_token_required" in reply["error"], path
        assert request(srv, "GET", path, Authorization=bearer())[0] == 200, path
    # an <img> cannot send a header: the stream and the frame take the token in the query
    code, body, _ = request(srv, "GET", f"/frame.jpg?access_token={TOKEN}")
    assert code == 200 and body[:2] == b"\xff\xd8"
    assert request(srv, "GET", "/frame.jpg?access_token=nope")[0] == 401
    # the page itself holds no data: it is served so that it can ask for the token
    code, body, _ = request(srv, "GET", "/")
    assert code == 200 and b"sessionStorage" in body


def test_the_token_in_a_query_never_reaches_the_log(server, caplog):
    caplog.set_level(logging.DEBUG, logger="sonotrack.http")
    srv, _ = server(host="0.0.0.0", token=TOKEN, read_token_required=True)
    assert request(srv, "GET", f"/frame.jpg?access_token={TOKEN}")[0] == 200
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "access_token=***" in text and TOKEN not in text


# ---------------------------------------------------------------------- Host
def test_the_host_check_stays_on_beyond_loopback(server):
    srv, q = server(host="0.0.0.0", token=TOKEN, allowed_hosts=["cart-7.local"])
    st = "/api/status"
    assert request(srv, "GET", st, Host="rebound.attacker.example")[0] == 403
    assert request(srv, "GET", st, Host=f"cart-7.local:{srv.port}")[0] == 200
    assert request(srv, "GET", st, Host=f"CART-7.LOCAL:{srv.port}")[0] == 200
    assert request(srv, "GET", st, Host=f"192.168.1.20:{srv.port}")[0] == 200  # an address
    assert request(srv, "GET", st, Host=f"[fe80::1]:{srv.port}")[0] == 200
    assert request(srv, "GET", st, Host=f"localhost:{srv.port}")[0] == 200
    assert request(srv, "GET", st, Host="")[0] == 403
    code, reply, _ = post(srv, "/api/pause", Authorization=bearer(), Host="rebound.example")
    assert code == 403 and "rebound.example" in reply["error"]
    assert q.drain() == []


# ---------------------------------------------------------------------- bodies
def test_json_depth_is_measured_without_recursion():
    assert json_depth(b'{"x_px": 1}', 4) == 1
    assert json_depth(b'{"a": "[[[[[[{{{{ \\" [[["}', 4) == 1  # brackets in strings skipped
    assert json_depth(b"[" * 100_000, 4) == 5  # stops counting past the limit


@pytest.mark.parametrize("depth", [MAX_JSON_DEPTH + 1, 50, 2000])
def test_deeply_nested_bodies_are_400_with_one_line(server, depth):
    srv, q = server(host="0.0.0.0", token=TOKEN)
    raw = b'{"x_px": ' + b"[" * (depth - 1) + b"]" * (depth - 1) + b"}"
    code, reply, _ = request(srv, "POST", "/api/acquire", raw, Authorization=bearer())
    assert code == 400 and "nested too deep" in reply["error"] and "\n" not in reply["error"]
    raw = b"[" * 4000  # once an uncaught RecursionError and a dropped connection
    code, reply, _ = request(srv, "POST", "/api/acquire", raw, Authorization=bearer())
    assert code == 400 and "nested too deep" in reply["error"]
    assert q.drain() == []
    assert request(srv, "GET", "/api/status")[0] == 200  # the server is fine


def test_oversized_and_chunked_bodies_are_refused(server):
    srv, q = server(host="0.0.0.0", token=TOKEN)
    code, reply, _ = request(srv, "POST", "/api/pause", b" " * 5000, Authorization=bearer())
    assert code == 413 and "at most 4096" in reply["error"]
    with socket.create_connection(("127.0.0.1", srv.port), timeout=5) as s:
        s.sendall(
            f"POST /api/pause HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: {bearer()}\r\n"
            "Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n"
            "2\r\n{}\r\n0\r\n\r\n".encode()
        )
        reply = s.recv(4096).decode()
    assert reply.startswith("HTTP/1.1 411") and "Content-Length" in reply
    assert q.drain() == []


def test_refusals_are_counted_and_logged_at_most_once_per_interval(server, caplog):
    caplog.set_level(logging.WARNING, logger="sonotrack.http")
    srv, _ = server(host="0.0.0.0", token=TOKEN)
    for _ in range(20):
        assert post(srv, "/api/pause", Authorization=bearer("guess-0123456789abcd"))[0] == 401
    assert request(srv, "GET", "/api/status", Host="evil.example")[0] == 403
    lines = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
    assert len(lines) == 1 and "wrong token" in lines[0] and "127.0.0.1" in lines[0]
    metrics = request(srv, "GET", "/metrics")[1].decode()
    assert 'sonotrack_http_refused_total{code="401"} 20.0' in metrics
    assert 'sonotrack_http_refused_total{code="403"} 1.0' in metrics
