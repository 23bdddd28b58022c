"""The status page output: the technician's page, JSON API, MJPEG stream and metrics.

``server`` (the HTTP server, the Output), ``page`` (the HTML document), ``overlay`` (the image
drawn for the stream), ``metrics`` (Prometheus). This module holds only what the registry
reads (the ``[http]`` model and ``DRIVER``); the server and OpenCV load when it is built.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pydantic import Field

from daemon.config import Section
from daemon.registry import OutputContext, OutputDriver

if TYPE_CHECKING:
    from daemon.drivers.http.server import StatusServer


class HttpConfig(Section):
    """``[http]``: where the status page listens and what it allows."""

    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = Field(8080, ge=0, le=65535)
    allow_writes: bool = True
    stream_fps: float = Field(10.0, gt=0, le=25)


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
