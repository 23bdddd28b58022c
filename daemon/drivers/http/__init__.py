"""The status page output: the technician's page, JSON API, MJPEG stream and metrics.

``server`` (the HTTP server, the Output), ``page`` (the HTML document), ``guard`` (who is
answered: Host, Origin, token, bodies), ``overlay`` (the image
drawn for the stream), ``metrics`` (Prometheus). This module holds only what the registry
reads (the ``[http]`` model and ``DRIVER``); the server and OpenCV load when it is built.
"""

from __future__ import annotations

import ipaddress
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

from pydantic import Field, field_validator, model_validator

from daemon.config import Section
from daemon.registry import OutputContext, OutputDriver

if TYPE_CHECKING:
    from daemon.drivers.http.server import StatusServer


#: host names that are always the machine itself
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1", "[::1]"})
#: the shortest token accepted (a guessable token is no lock)
MIN_TOKEN_CHARS = 16


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address, IPv6 with or without brackets) is loopback."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class HttpConfig(Section):
    """``[http]``: where the status page listens and what it allows.

    Beyond loopback (``host`` not 127.0.0.1/::1) a ``token`` is required: writes then need
    ``Authorization: Bearer <token>`` (and, from a browser, an Origin equal to the page's), and
    with ``read_token_required`` reads too. ``allowed_hosts``: the names the page may be reached
    by beyond loopback (besides IP addresses and loopback names; DNS rebinding needs a name).
    ``allowed_origins``: the page's address as a browser sees it when a reverse proxy serves it
    (``https://cart-7.example.org``): browsers send that Origin, which is not ``http://<Host>``."""

    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = Field(8080, ge=0, le=65535)
    allow_writes: bool = True
    stream_fps: float = Field(10.0, gt=0, le=25)
    token: str = Field(
        "", repr=False, description="the page's shared secret (required beyond loopback)"
    )
    read_token_required: bool = Field(False, description="reads need the token too")
    allowed_hosts: list[str] = Field(
        default_factory=list, description="host names answered beyond loopback (e.g. cart-7.local)"
    )

    allowed_origins: list[str] = Field(
        default_factory=list,
        description="extra Origins writes may come from (a TLS reverse proxy's https://name)")

    @field_validator("allowed_origins")
    @classmethod
    def _origins_plain(cls, v: list[str]) -> list[str]:
        out = []
        for origin in v:
            try:
                parts = urlsplit(origin)
                parts.port  # noqa: B018 (raises on a bad port)
            except ValueError:
                parts = None
            if (parts is None or parts.scheme not in ("http", "https") or not parts.hostname
                    or parts.path not in ("", "/") or parts.query or parts.username
                    or "*" in origin):
                raise ValueError(
                    f"{origin!r}: give an origin as scheme://host[:port] (e.g. "
                    "https://cart-7.example.org), no path or wildcard")
            out.append(f"{parts.scheme}://{parts.netloc.lower()}")
        return out

    @field_validator("token")
    @classmethod
    def _token_strong(cls, v: str) -> str:
        if v and (len(v) < MIN_TOKEN_CHARS or not v.isprintable() or " " in v):
            raise ValueError(  # the message names the key itself: the value is never echoed
                f"http.token: must be at least {MIN_TOKEN_CHARS} printable characters without "
                "spaces (e.g. the output of: openssl rand -hex 16)"
            )
        return v

    @field_validator("allowed_hosts")
    @classmethod
    def _hosts_plain(cls, v: list[str]) -> list[str]:
        for name in v:
            if not name or any(c in name for c in "/:@ *") or name != name.strip():
                raise ValueError(f"{name!r}: give a bare host name (no port, scheme or wildcard)")
        return [name.lower() for name in v]

    @model_validator(mode="after")
    def _token_beyond_loopback(self) -> HttpConfig:
        if self.enabled and not is_loopback(self.host) and not self.token:
            raise ValueError(
                f"http.token: required when http.host = {self.host!r} is not loopback "
                "(set token = a secret of 16+ characters, or host = \"127.0.0.1\")"
            )
        if self.read_token_required and not self.token:
            raise ValueError("http.read_token_required = true needs http.token")
        return self


def _build(cfg: HttpConfig, ctx: OutputContext) -> StatusServer | None:
    if not cfg.enabled:
        return None
    from daemon.drivers.http.server import StatusServer

    return StatusServer(cfg, identity=ctx.identity)


DRIVER = OutputDriver("http", HttpConfig, _build, order=30)


def __getattr__(name: str) -> Any:
    """``StatusServer`` on first use (keeps the server out of the registry's imports)."""
    if name == "StatusServer":
        from daemon.drivers.http.server import StatusServer

        return StatusServer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
