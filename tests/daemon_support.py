"""What the status tests read of a running daemon (started with ``conftest.DaemonProcess``):
``/api/status``, ``/metrics`` and the Modbus status block as a client would.

``Proc`` is the shared harness with this module's defaults (its own session, the runner's
systemd variables dropped); waits go through ``conftest.wait_until``.
"""

from __future__ import annotations

import json
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

from conftest import START_TIMEOUT_S, DaemonProcess, daemon_env
from conftest import wait_until as _wait_until

__all__ = ["START_TIMEOUT_S", "Proc", "base_env", "get_json", "get_text", "metric",
           "wait_until"]


def base_env(**extra: str) -> dict[str, str]:
    """The daemon child's environment (``conftest.daemon_env``) with ``extra`` on top."""
    return daemon_env(extra)


class Proc(DaemonProcess):
    """``python -m daemon run --config CONFIG`` (or ``argv``) in a session of its own."""

    def __init__(self, config: Path, env: dict[str, str] | None = None,
                 argv: list[str] | None = None, cwd: Path | None = None) -> None:
        super().__init__(config, argv=argv, cwd=cwd, env=env or base_env(),
                         inherit_env=False, new_session=True)

    def wait_for(self, needle: str, timeout_s: float = START_TIMEOUT_S, n: int = 1) -> str:
        """The ``n``-th stderr line holding ``needle`` (waiting at most ``timeout_s``)."""

        def nth() -> str | None:
            hits = [ln for ln in self.lines if needle in ln]
            return hits[n - 1] if len(hits) >= n else None

        return self.wait_until(nth, timeout_s, f"{needle!r} (x{n}) on stderr",
                               interval_s=0.01, while_running=False)

    def kill(self) -> None:
        self.close()


def get_json(port: int, path: str) -> Any:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as r:
        return json.loads(r.read())


def get_text(port: int, path: str) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as r:
        return r.read().decode()


def wait_until(fn: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """``conftest.wait_until`` with ``what`` as the third argument (as these tests call it)."""
    return _wait_until(fn, timeout_s, what=what)


def metric(text: str, name: str, labels: str = "") -> float | None:
    """One sample of the Prometheus text exposition (None if absent)."""
    want = f"{name}{{{labels}}}" if labels else name
    for line in text.splitlines():
        if line.startswith(want + " "):
            return float(line.split()[-1])
    return None
