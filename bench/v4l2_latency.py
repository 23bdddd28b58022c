"""Capture-to-publish latency through the grabber path: ``sonotrackd run`` on the emulated
V4L2 device (tests/v4l2emu, LD_PRELOAD) at 25 fps, tracking the phantom's lateral sequence.

The latency the daemon publishes counts from the buffer's timestamp (the driver's
CLOCK_MONOTONIC time of the frame), so it includes the time the frame waited in the driver's
queue before OpenCV dequeued it; the emulator's log gives that dequeue time, which splits it
in two: buffer -> DQBUF (queue, poll wake-up) and DQBUF -> publish (luma, tracking, outputs).
Run with a driver that grants the two buffers the daemon asks for and with one that insists
on four (vb2 drivers set their own minimum whatever OpenCV asks). ``SONOTRACK_V4L2_BENCH_S``
sets the seconds per run (default 20).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DURATION_S = float(os.environ.get("SONOTRACK_V4L2_BENCH_S", "20"))
FPS = 25


def _grabber(work: Path, min_buffers: int):
    sys.path.insert(0, str(REPO / "tests"))
    from v4l2emu import EmulatedGrabber, library

    from daemon.drivers.phantom import render

    if library() is None:
        return None
    seq = [render("lateral", i, seed=1)[0] for i in range(100)]
    frames = np.stack(seq + seq[::-1])  # there and back: the loop has no jump
    return EmulatedGrabber(work / "emu", frames, min_buffers=min_buffers)


def measure(min_buffers: int) -> dict | None:
    with tempfile.TemporaryDirectory(prefix="sonotrack-v4l2-bench-") as tmp:
        work = Path(tmp)
        g = _grabber(work, min_buffers)
        if g is None:
            return None
        cfg = work / "c.toml"
        cfg.write_text(f'[source]\nkind = "v4l2"\n[source.v4l2]\ndevice = "{g.device}"\n'
                       f"fps = {FPS}\n[loop]\nfps = {FPS}\n"
                       f'[feature_log]\ndirectory = "{work / "f"}"\nflush = "every_second"\n'
                       "[modbus.tcp]\nport = 0\n[http]\nport = 0\n")
        env = {**os.environ, **g.env, "PYTHONPATH": str(REPO), "OPENCV_NUM_THREADS": "1"}
        for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "JOURNAL_STREAM"):
            env.pop(k, None)
        proc = subprocess.Popen([sys.executable, "-m", "daemon", "run", "--config", str(cfg)],
                                env=env, cwd=REPO, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 60.0
            while not g.lines("dqbuf ") and time.monotonic() < deadline:
                time.sleep(0.2)
            time.sleep(DURATION_S)
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
        load = os.getloadavg()[0]
        dq = {int(e.fields["ts_us"]): int(e.fields["at_us"]) for e in g.events("dqbuf")}
        rows = []
        for line in (work / "f" / "features.jsonl").read_text().splitlines():
            v = json.loads(line)
            if "seq" not in v or v.get("heartbeat_only"):
                continue
            ts_us = round(v["t_capture_s"] * 1e6)
            if ts_us in dq:
                rows.append((v["latency_ms"], (dq[ts_us] - ts_us) / 1e3,
                             v["t_publish_s"] * 1e3 - dq[ts_us] / 1e3,
                             any(t["valid"] for t in v["targets"])))
        produced = len(g.lines("frame ")) + len(g.lines("drop "))
        lat = np.array([r[0] for r in rows])
        return {
            "buffers": min_buffers, "frames": len(rows), "produced": produced,
            "valid": sum(r[3] for r in rows), "load": load,
            "lat": np.percentile(lat, [50, 99]).tolist() + [float(lat.max())],
            "queue": np.percentile([r[1] for r in rows], [50, 99]).tolist(),
            "after": np.percentile([r[2] for r in rows], [50, 99]).tolist(),
        }


def run() -> str:
    results = [measure(n) for n in (1, 4)]
    if results[0] is None:
        return "## v4l2 latency\n\nnot available: no C compiler to build tests/v4l2emu"
    lines = [
        "## v4l2 latency (sonotrackd run on the emulated grabber, 640x480 YUYV at 25 fps)",
        "",
        f"{DURATION_S:g} s per run; latency from the buffer's timestamp to the publication.",
        "",
        "| driver's minimum buffers | frames published / produced | valid "
        "| capture->publish p50 / p99 / max (ms) | buffer->DQBUF p50 / p99 (ms) "
        "| DQBUF->publish p50 / p99 (ms) | load avg |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        assert r is not None
        lines.append(
            f"| {r['buffers']} | {r['frames']} / {r['produced']} | {r['valid']} | "
            f"{r['lat'][0]:.1f} / {r['lat'][1]:.1f} / {r['lat'][2]:.1f} | "
            f"{r['queue'][0]:.1f} / {r['queue'][1]:.1f} | "
            f"{r['after'][0]:.1f} / {r['after'][1]:.1f} | {r['load']:.1f} |")
    return "\n".join(lines)
