"""What the daemon benchmarks share: a pinned ``sonotrackd run`` and its feature log."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import TracebackType

REPO = Path(__file__).resolve().parents[1]

PHANTOM_TOML = (
    '[source]\nkind = "phantom"\n[source.phantom]\nsequence = "lateral"\nrealtime = true\n'
    "[loop]\nfps = 25.0\n"
)


def split_cores() -> tuple[int | None, int | None]:
    """(core for the daemon, core for the load), or (None, None) on a single core."""
    cores = sorted(os.sched_getaffinity(0))
    return (cores[0], cores[1]) if len(cores) >= 2 else (None, None)


def write_config(workdir: Path, outputs_toml: str) -> Path:
    """A phantom configuration logging every frame into workdir/features."""
    cfg = workdir / "bench.toml"
    cfg.write_text(
        PHANTOM_TOML
        + f'[feature_log]\ndirectory = "{workdir / "features"}"\nflush = "every_second"\n'
        + outputs_toml
    )
    return cfg


def read_feature_log(folder: Path) -> list[dict]:
    """The processed-frame records of a feature log (rotated files included)."""
    out: list[dict] = []
    for path in sorted(folder.glob("features.jsonl*")):
        out += [json.loads(line) for line in path.read_text().splitlines() if line]
    return [r for r in out if "seq" in r and r.get("proc_ms", 0) > 0]


def fmt(x: float, nd: int = 2) -> str:
    return "-" if x != x else f"{x:.{nd}f}"  # NaN -> "-"


class Daemon:
    """``sonotrackd run --config CFG`` on ``daemon_cpu``; this process moves to ``client_cpu``
    once the daemon logs ``ready_pattern`` (its group 1 is the port it serves)."""

    def __init__(
        self,
        cfg: Path,
        ready_pattern: str,
        daemon_cpu: int | None,
        client_cpu: int | None,
        what: str,
    ) -> None:
        self.cfg, self.pattern, self.what = cfg, ready_pattern, what
        self.daemon_cpu, self.client_cpu = daemon_cpu, client_cpu
        self.stderr_path = cfg.parent / "stderr"
        self.port: int | None = None
        self._old_affinity = os.sched_getaffinity(0)

    def __enter__(self) -> Daemon:
        env = {**os.environ, "PYTHONPATH": str(REPO), "OPENCV_NUM_THREADS": "1"}
        env.pop("JOURNAL_STREAM", None)
        env.pop("NOTIFY_SOCKET", None)
        cpu = self.daemon_cpu
        pin = (lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None
        with open(self.stderr_path, "w") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "daemon", "run", "--config", str(self.cfg)],
                cwd=self.cfg.parent, env=env, stdout=subprocess.DEVNULL, stderr=err,
                preexec_fn=pin,  # noqa: PLW1509
            )  # fmt: skip
        deadline = time.monotonic() + 60.0
        while self.port is None and time.monotonic() < deadline and self.proc.poll() is None:
            m = re.search(self.pattern, self.stderr_path.read_text())
            self.port = int(m.group(1)) if m else None
            time.sleep(0.1)
        if self.port is None:
            self._stop()
            log = self.stderr_path.read_text()
            raise RuntimeError(f"{self.what}: daemon did not serve:\n{log}")
        if self.client_cpu is not None:
            os.sched_setaffinity(0, {self.client_cpu})
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        os.sched_setaffinity(0, self._old_affinity)
        self._stop()

    def _stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
