"""``sonotrackd run`` as a real process for the status tests: stderr read line by line, the
status page's and the Modbus server's ports taken from the log, ``/api/status``, ``/metrics``
and the Modbus status block read as a client would. Every wait has an upper bound."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 40.0  # imports, the Modbus child and the first frame on a loaded machine


def base_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    for k in ("JOURNAL_STREAM", "NOTIFY_SOCKET", "SONOTRACK_INSTALLED", "INVOCATION_ID"):
        env.pop(k, None)
    env["PYTHONPATH"] = str(REPO)
    env["OPENCV_NUM_THREADS"] = "1"
    env.update(extra)
    return env


class Proc:
    """A daemon child; ``argv`` defaults to ``python -m daemon run --config CONFIG``."""

    def __init__(self, config: Path, env: dict[str, str] | None = None,
                 argv: list[str] | None = None, cwd: Path | None = None) -> None:
        self.lines: list[str] = []
        self._lock = threading.Lock()
        self.proc = subprocess.Popen(
            argv or [sys.executable, "-m", "daemon", "run", "--config", str(config)],
            cwd=cwd or config.parent, env=env or base_env(), stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE, text=True, start_new_session=True,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self._lock:
                self.lines.append(line.rstrip("\n"))

    @property
    def stderr(self) -> str:
        with self._lock:
            return "\n".join(self.lines)

    def count(self, needle: str) -> int:
        with self._lock:
            return sum(needle in ln for ln in self.lines)

    def wait_for(self, needle: str, timeout_s: float = START_TIMEOUT_S, n: int = 1) -> str:
        """The ``n``-th stderr line holding ``needle`` (waiting at most ``timeout_s``)."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            with self._lock:
                hits = [ln for ln in self.lines if needle in ln]
            if len(hits) >= n:
                return hits[n - 1]
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.01)
        raise AssertionError(f"no {needle!r} (x{n}) in:\n{self.stderr[-4000:]}")

    def port(self, needle: str) -> int:
        """The port number right after ``needle`` in the log (``needle`` ends with ':')."""
        line = self.wait_for(needle)
        m = re.search(re.escape(needle) + r"(\d+)", line)
        assert m, line
        return int(m.group(1))

    def http_port(self) -> int:
        return self.port("status page at http://127.0.0.1:")

    def modbus_port(self) -> int:
        return self.port("modbus: TCP on 127.0.0.1:")

    def stop(self, timeout_s: float = 15.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            raise AssertionError(f"did not stop:\n{self.stderr[-3000:]}") from None
        self._reader.join(2.0)
        return code

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def get_json(port: int, path: str) -> Any:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as r:
        return json.loads(r.read())


def get_text(port: int, path: str) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as r:
        return r.read().decode()


def wait_until(fn: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """``fn()``'s first truthy value within ``timeout_s`` (AssertionError naming ``what``)."""
    t_end = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < t_end:
        last = fn()
        if last:
            return last
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}; last {last!r}")


def metric(text: str, name: str, labels: str = "") -> float | None:
    """One sample of the Prometheus text exposition (None if absent)."""
    want = f"{name}{{{labels}}}" if labels else name
    for line in text.splitlines():
        if line.startswith(want + " "):
            return float(line.split()[-1])
    return None
