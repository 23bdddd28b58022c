"""Who the status page answers: Host names, Origins, the bearer token, request bodies.

Pure functions of the request's headers and body, used by the server's handler threads:

* Host: on a loopback server only loopback names (a web page cannot rebind a name to it);
  beyond loopback also IP addresses (rebinding needs a name) and ``http.allowed_hosts``.
* Origin: a browser sends one with every write; it must be the page's own
  (``http://<Host>``, or one of ``http.allowed_origins`` behind a TLS reverse proxy). A
  request without one is not from a browser page (curl, a PLC gateway), and the token (when
  set) is what authenticates it.
* Token: ``Authorization: Bearer <token>`` for writes whenever ``http.token`` is set, and for
  reads with ``http.read_token_required`` (reads also take ``?access_token=`` because an
  ``<img>`` cannot send a header). Compared in constant time.
* Bodies: at most ``MAX_BODY_BYTES``, JSON objects nested at most ``MAX_JSON_DEPTH`` deep
  (checked before parsing, so a hostile body never reaches the recursive parser).
"""

from __future__ import annotations

import hmac
import ipaddress
import json
from http import HTTPStatus
from typing import Any
from urllib.parse import parse_qs, urlsplit

from daemon.drivers.http import HttpConfig, is_loopback

MAX_BODY_BYTES = 4096
#: the API's bodies are flat objects ({"x_px": 1, "y_px": 2}); a little room beyond that
MAX_JSON_DEPTH = 4
TOKEN_QUERY_KEY = "access_token"


class RequestError(Exception):
    """A request the API refuses: HTTP status and one line saying what is wrong."""

    def __init__(self, status: HTTPStatus, message: str, close: bool = False) -> None:
        super().__init__(message)
        self.status = status
        self.close = close  # the body was not read: the connection cannot be reused


def host_name(header: str) -> str:
    """The name of a Host header without its port, lower case (``[::1]`` keeps brackets)."""
    host = header.strip().lower()
    if host.startswith("["):
        return host[: host.find("]") + 1] if "]" in host else host
    return host.rsplit(":", 1)[0] if ":" in host else host


def _is_address(name: str) -> bool:
    try:
        ipaddress.ip_address(name.strip("[]"))
    except ValueError:
        return False
    return True


def host_allowed(cfg: HttpConfig, header: str | None) -> bool:
    """Whether a request naming this Host is answered (see the module's docstring)."""
    name = host_name(header or "")
    if is_loopback(name):
        return True
    if is_loopback(cfg.host):
        return False
    return _is_address(name) or name in cfg.allowed_hosts


def check_host(cfg: HttpConfig, header: str | None) -> None:
    if not host_allowed(cfg, header):
        where = "a loopback server" if is_loopback(cfg.host) else "this server (http.allowed_hosts)"
        raise RequestError(
            HTTPStatus.FORBIDDEN, f"host name {host_name(header or '')!r} not allowed on {where}"
        )


def _origin_key(scheme: str, netloc: str) -> tuple[str, str, int] | None:
    try:
        parts = urlsplit(f"{scheme}://{netloc}")
        port = parts.port or (443 if scheme == "https" else 80)
    except ValueError:
        return None
    return (scheme, (parts.hostname or "").lower(), port)


def check_origin(origin: str | None, host_header: str | None,
                 allowed: list[str] | tuple[str, ...] = ()) -> None:
    """A browser's write must come from the page itself: Origin == http://<Host>, or an
    Origin the configuration names (the page's https:// address behind a proxy)."""
    if origin is None:
        return
    try:
        o = urlsplit(origin.strip())
    except ValueError:
        o = None
    theirs = _origin_key(o.scheme, o.netloc) if o is not None and o.scheme else None
    mine = {_origin_key("http", (host_header or "").strip())}
    for a in allowed:
        scheme, _, netloc = a.partition("://")
        mine.add(_origin_key(scheme, netloc))
    if theirs is None or theirs not in mine:
        raise RequestError(
            HTTPStatus.FORBIDDEN,
            f"origin {origin.strip()[:80]!r} not allowed: writes only from this server's page",
            close=True,
        )


def _token_matches(cfg: HttpConfig, given: str | None) -> bool:
    return given is not None and hmac.compare_digest(given.encode(), cfg.token.encode())


def bearer(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header, or None."""
    if not authorization:
        return None
    scheme, _, value = authorization.strip().partition(" ")
    return value.strip() if scheme.lower() == "bearer" and value.strip() else None


def check_write_token(cfg: HttpConfig, authorization: str | None) -> None:
    if cfg.token and not _token_matches(cfg, bearer(authorization)):
        raise RequestError(
            HTTPStatus.UNAUTHORIZED,
            "token required: send Authorization: Bearer <http.token>"
            if authorization is None else "wrong token",
            close=True,
        )


def check_read_token(cfg: HttpConfig, authorization: str | None, query: str) -> None:
    if not cfg.read_token_required:
        return
    given = bearer(authorization)
    if given is None:
        given = (parse_qs(query).get(TOKEN_QUERY_KEY) or [None])[0]
    if not _token_matches(cfg, given):
        raise RequestError(
            HTTPStatus.UNAUTHORIZED,
            "token required to read (http.read_token_required): "
            "send Authorization: Bearer <http.token>",
        )


def redact(path: str) -> str:
    """A request path fit for a log: the access token's value replaced."""
    if TOKEN_QUERY_KEY + "=" not in path:
        return path
    head, _, query = path.partition("?")
    parts = [
        f"{TOKEN_QUERY_KEY}=***" if p.startswith(TOKEN_QUERY_KEY + "=") else p
        for p in query.split("&")
    ]
    return head + "?" + "&".join(parts)


def json_depth(raw: bytes, limit: int) -> int:
    """How deep arrays and objects nest in ``raw`` (strings skipped), counting up to ``limit``
    + 1 at most (a linear scan, no recursion)."""
    depth = deepest = 0
    in_string = escaped = False
    for byte in raw:
        if in_string:
            if escaped:
                escaped = False
            elif byte == 0x5C:  # backslash
                escaped = True
            elif byte == 0x22:  # quote
                in_string = False
        elif byte == 0x22:
            in_string = True
        elif byte in (0x5B, 0x7B):  # [ {
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > limit:
                    return deepest
        elif byte in (0x5D, 0x7D):
            depth -= 1
    return deepest


def body_length(content_length: str | None, transfer_encoding: str | None, path: str) -> int:
    """The announced body length, refused when absent-but-chunked, malformed or too large."""
    if transfer_encoding:
        raise RequestError(
            HTTPStatus.LENGTH_REQUIRED, f"{path}: send a Content-Length, not chunks", close=True
        )
    try:
        length = int(content_length or "0")
    except ValueError:
        raise RequestError(
            HTTPStatus.BAD_REQUEST, "Content-Length: not a number", close=True
        ) from None
    if length > MAX_BODY_BYTES or length < 0:
        raise RequestError(
            HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
            f"{path}: body of {length} bytes: at most {MAX_BODY_BYTES}",
            close=True,
        )
    return length


def parse_body(raw: bytes, ctype: str, path: str) -> dict[str, Any]:
    """The JSON object of a write's body (RequestError with one line if it is not one)."""
    if ctype != "application/json":
        raise RequestError(
            HTTPStatus.UNSUPPORTED_MEDIA_TYPE,
            f"{path}: Content-Type must be application/json (got {ctype or 'none'})",
        )
    if not raw.strip():
        return {}
    depth = json_depth(raw, MAX_JSON_DEPTH)
    if depth > MAX_JSON_DEPTH:
        raise RequestError(
            HTTPStatus.BAD_REQUEST, f"{path}: JSON nested too deep: at most {MAX_JSON_DEPTH} levels"
        )
    try:
        body = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as err:
        raise RequestError(HTTPStatus.BAD_REQUEST, f"{path}: bad JSON: {err}") from None
    if not isinstance(body, dict):
        raise RequestError(
            HTTPStatus.BAD_REQUEST,
            f"{path}: body must be a JSON object, got {type(body).__name__}",
        )
    return body
