"""Soak: ``sonotrackd run`` on the phantom at 25 fps for 60 s while a CPU hog loads the other core.

The daemon runs as a real process with its default outputs (Modbus TCP and the status page on
loopback, on free ports), the feature log in a temporary folder and a notify socket; on a
machine with two or more cores it is pinned to core 0 and a busy-looping process to core 1.
The numbers come from the daemon's own feature log (every processed frame's ``proc_ms``,
``latency_ms`` and the cumulative deadline-miss and dropped-frame counters). Definitions are
those of ``daemon.watchdog``. ``SONOTRACK_SOAK_S`` shortens the run for a quick look;
``SONOTRACK_SOAK_KEEP=1`` keeps the working folder (feature log, stderr) for a closer look.
It runs twice where the user may use real-time scheduling: with normal scheduling and under
SCHED_RR priority 20, as the unit file's optional drop-in does (``SONOTRACK_SOAK_RT=0`` or
``=1`` runs only one of them). The machine should be otherwise
idle: other processes on the daemon's core show up as processing-time outliers (the tracker
itself is descheduled), not as anything the daemon did.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DURATION_S = float(os.environ.get("SONOTRACK_SOAK_S", "60"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pin(cpu: int | None, realtime: bool = False):
    def setup() -> None:
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})
        if realtime:
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(20))

    return setup if cpu is not None or realtime else None


def _config(workdir: Path) -> Path:
    cfg = workdir / "soak.toml"
    cfg.write_text(
        '[source]\nkind = "phantom"\n[source.phantom]\nsequence = "lateral"\nrealtime = true\n'
        "[loop]\nfps = 25.0\n"
        f'[feature_log]\ndirectory = "{workdir / "features"}"\n'
        f'[modbus.tcp]\nhost = "127.0.0.1"\nport = {_free_port()}\n'
        '[http]\nhost = "127.0.0.1"\nport = 0\n'
    )
    return cfg


def _records(workdir: Path) -> list[dict]:
    out = []
    folder = workdir / "features"
    def age(p: Path) -> int:  # features.jsonl.N is older the larger N; the bare file is newest
        n = p.name.removeprefix("features.jsonl").lstrip(".")
        return int(n) if n.isdigit() else 0

    for path in sorted(folder.glob("features.jsonl*"), key=age, reverse=True):
        out += [json.loads(line) for line in path.read_text().splitlines() if line]
    return out


def soak(duration_s: float = DURATION_S, realtime: bool = False) -> dict:
    """Run the soak (the daemon under SCHED_RR 20 if ``realtime``); the numbers as a dict."""
    workdir = Path(tempfile.mkdtemp(prefix="soak", dir="/tmp"))
    cores = sorted(os.sched_getaffinity(0))
    daemon_cpu, hog_cpu = (cores[0], cores[1]) if len(cores) >= 2 else (None, None)
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(workdir / "notify"))
    notify.setblocking(False)
    env = {
        **os.environ,
        "PYTHONPATH": str(REPO),
        "NOTIFY_SOCKET": str(workdir / "notify"),
        "WATCHDOG_USEC": "2000000",
        "OPENCV_NUM_THREADS": "1",
    }
    env.pop("JOURNAL_STREAM", None)
    hog = subprocess.Popen(
        [sys.executable, "-c", "while True: pass"], preexec_fn=_pin(hog_cpu)  # noqa: PLW1509
    )
    messages: list[str] = []
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "daemon", "run", "--config", str(_config(workdir))],
            cwd=workdir, env=env, stdout=subprocess.DEVNULL,
            stderr=open(workdir / "stderr", "w"),  # noqa: SIM115
            preexec_fn=_pin(daemon_cpu, realtime),  # noqa: PLW1509
        )
        t_end = time.monotonic() + duration_s + 60.0  # generous start-up allowance
        started = None
        while time.monotonic() < t_end and proc.poll() is None:
            try:
                messages.append(notify.recv(65536).decode())
            except BlockingIOError:
                time.sleep(0.05)
                continue
            if started is None and messages[-1].startswith("READY=1"):
                started = time.monotonic()
                t_end = started + duration_s
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(10)
    finally:
        hog.kill()
        hog.wait()
        notify.close()
    recs = _records(workdir)
    stderr = (workdir / "stderr").read_text()
    if os.environ.get("SONOTRACK_SOAK_KEEP"):
        print(f"soak: kept {workdir}", file=sys.stderr)
    else:
        shutil.rmtree(workdir, ignore_errors=True)
    frames = [r for r in recs if "seq" in r and r["proc_ms"] > 0]
    if rc != 0 or not frames:
        raise RuntimeError(f"soak: daemon exit {rc}, {len(frames)} frames; stderr:\n{stderr}")
    proc_ms = np.array([r["proc_ms"] for r in frames])
    lat_ms = np.array([r["latency_ms"] for r in frames])
    return {
        "duration_s": duration_s,
        "pinned": daemon_cpu is not None,
        "realtime": realtime,
        "frames": len(frames),
        "valid": sum(1 for r in frames if r["flags"] & 8),
        "proc_p50_ms": float(np.percentile(proc_ms, 50)),
        "proc_p99_ms": float(np.percentile(proc_ms, 99)),
        "proc_max_ms": float(proc_ms.max()),
        "latency_p50_ms": float(np.percentile(lat_ms, 50)),
        "latency_p99_ms": float(np.percentile(lat_ms, 99)),
        "latency_max_ms": float(lat_ms.max()),
        "deadline_misses": int(frames[-1]["deadline_misses"]),
        "dropped_frames": int(frames[-1]["dropped_frames"]),
        "watchdog_pings": sum(m == "WATCHDOG=1" for m in messages),
    }


def _mark(value: float, limit: float) -> str:
    return f"{value:g}" if value <= limit else f"**{value:g}**"


def _realtime_allowed() -> bool:
    import resource

    return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 20


def _variants() -> list[bool]:
    """Which runs: normal scheduling, and SCHED_RR where this user may (SONOTRACK_SOAK_RT:
    "0" normal only, "1" real-time only, unset both)."""
    choice = os.environ.get("SONOTRACK_SOAK_RT", "")
    if choice == "0":
        return [False]
    if choice:
        return [True]
    return [False, True] if _realtime_allowed() else [False]


def _column(r: dict) -> list[str]:
    return [
        f"{r['proc_p50_ms']:.2f} / {_mark(round(r['proc_p99_ms'], 2), 10.0)} / "
        f"{r['proc_max_ms']:.2f}",
        f"{r['latency_p50_ms']:.2f} / {_mark(round(r['latency_p99_ms'], 2), 15.0)} "
        f"({r['latency_max_ms']:.2f})",
        _mark(r["deadline_misses"], 0),
        _mark(r["dropped_frames"], 0),
        f"{r['frames']} / {r['valid']}",
        str(r["watchdog_pings"]),
    ]


def run() -> str:
    results = [soak(realtime=realtime) for realtime in _variants()]
    first = results[0]
    where = ("the daemon pinned to one core, a busy loop pinned to the other" if first["pinned"]
             else "a single core: no pinning, the busy loop shares it")
    heads = ["SCHED_RR 20" if r["realtime"] else "normal scheduling" for r in results]
    measures = [
        ("processing p50 / p99 / max (ms)", "p99 <= 10"),
        ("latency capture-to-publish p50 / p99 (max) (ms)", "p99 <= 15"),
        ("deadline misses (latency > 40 ms)", "0"),
        ("dropped frames", "0"),
        ("frames processed / with valid features", ""),
        ("WATCHDOG=1 sent (WATCHDOG_USEC 2 s)", ""),
    ]
    cols = [_column(r) for r in results]
    lines = [
        f"## soak: sonotrackd run, phantom 'lateral' at 25 fps, {first['duration_s']:g} s",
        "",
        f"Setup: {where}; default outputs (Modbus TCP, status page) on loopback; feature log on. "
        "Values over target in bold. SCHED_RR is the unit file's optional drop-in "
        "(CPUSchedulingPolicy=rr); other processes on the daemon's core show as outliers in "
        "the normal-scheduling column.",
        "",
        "| measure | " + " | ".join(heads) + " | target |",
        "|---|" + "---|" * len(heads) + "---|",
    ]
    for i, (name, target) in enumerate(measures):
        lines.append(f"| {name} | " + " | ".join(c[i] for c in cols) + f" | {target} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
