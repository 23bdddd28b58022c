"""Status page viewers: ``sonotrackd run`` on the phantom at 25 fps, watched on its MJPEG stream.

Three phases of ``SONOTRACK_VIEWER_BENCH_S`` seconds each (default 15) after a warm-up: nobody
watching, one viewer on /stream.mjpg, and the most viewers the server admits (4), each reading
as fast as the stream sends (``http.stream_fps``, default 10). Reported per phase: the loop's
processing time p50/p99 and latency p99 (from the daemon's feature log, definitions of
``daemon.watchdog``), deadline misses, JPEG frames received per second per viewer and their
size. The target: the loop's p99 processing time with a viewer within 20 % of the unwatched one
(the overlay is drawn and encoded in the viewers' threads, once per frame, never in the loop).

On a machine with two or more cores the daemon is pinned to core 0 (its JPEG encoding competes
with the loop for that core: the harsh case) and the viewers (this process) to core 1.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.daemon_proc import Daemon, fmt, read_feature_log, split_cores, write_config

PHASE_S = float(os.environ.get("SONOTRACK_VIEWER_BENCH_S", "20"))
WARMUP_S = 4.0
MAX_VIEWERS = 4
ROUNDS = 5  # alternating no-viewer / one-viewer slices
STREAM_FPS = 10.0
TARGET_P99_INCREASE = 0.20


class _Viewer(threading.Thread):
    """Reads /stream.mjpg as a browser does, counting JPEG parts and bytes."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.parts = 0
        self.bytes = 0
        self.error = ""
        self._halt = threading.Event()

    def run(self) -> None:
        sock: socket.socket | None = None
        try:
            sock = socket.create_connection(("127.0.0.1", self.port), timeout=5)
            sock.sendall(b"GET /stream.mjpg HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            buf = b""
            while b"\r\n\r\n" not in buf:
                buf += sock.recv(65536)
            head, buf = buf.split(b"\r\n\r\n", 1)
            if not head.startswith(b"HTTP/1.1 200"):
                self.error = head.split(b"\r\n", 1)[0].decode()
                return
            while not self._halt.is_set():
                while b"\r\n\r\n" not in buf:
                    chunk = sock.recv(65536)
                    if not chunk:
                        return
                    buf += chunk
                hdr, buf = buf.split(b"\r\n\r\n", 1)
                length = int(re.search(rb"Content-Length: (\d+)", hdr).group(1))
                while len(buf) < length + 2:
                    chunk = sock.recv(65536)
                    if not chunk:
                        return
                    buf += chunk
                buf = buf[length + 2 :]
                self.parts += 1
                self.bytes += length
        except OSError as err:
            self.error = str(err)
        finally:
            if sock is not None:
                sock.close()

    def stop(self) -> None:
        self._halt.set()


def _phase(port: int, viewers: int, duration_s: float) -> dict:
    vs = [_Viewer(port) for _ in range(viewers)]
    t0 = time.time()
    for v in vs:
        v.start()
    time.sleep(duration_s)
    t1 = time.time()
    for v in vs:
        v.stop()
    for v in vs:
        v.join(6)
    parts = sum(v.parts for v in vs)
    return {
        "t": (t0 + 0.5, t1),  # the first half second is the viewers connecting
        "viewers": viewers,
        "jpeg_per_s": parts / max(viewers, 1) / duration_s if viewers else 0.0,
        "jpeg_kb": (sum(v.bytes for v in vs) / parts / 1024.0) if parts else float("nan"),
        "errors": [v.error for v in vs if v.error],
    }


def _loop_stats(recs: list[dict], windows: list[tuple[float, float]]) -> dict:
    """Loop timings of the frames published inside any of the time windows."""
    parts = [[r for r in recs if t0 <= r["wall_time_s"] <= t1] for t0, t1 in windows]
    sel = [r for part in parts for r in part]
    if not sel:
        nan = float("nan")
        return {"frames": 0, "proc_p50_ms": nan, "proc_p99_ms": nan, "latency_p99_ms": nan,
                "misses": 0}  # fmt: skip
    proc = np.array([r["proc_ms"] for r in sel])
    lat = np.array([r["latency_ms"] for r in sel])
    return {
        "frames": len(sel),
        "proc_p50_ms": float(np.percentile(proc, 50)),
        "proc_p99_ms": float(np.percentile(proc, 99)),
        "latency_p99_ms": float(np.percentile(lat, 99)),
        "misses": sum(int(p[-1]["deadline_misses"] - p[0]["deadline_misses"]) for p in parts if p),
    }


def measure(phase_s: float = PHASE_S) -> dict:
    """Run the daemon and the three phases; the numbers as a dict."""
    workdir = Path(tempfile.mkdtemp(prefix="viewerbench", dir="/tmp"))
    daemon_cpu, client_cpu = split_cores()
    cfg = write_config(
        workdir, f"[http]\nport = 0\nstream_fps = {STREAM_FPS}\n[modbus.tcp]\nenabled = false\n"
    )
    pattern = r"status page at http://127\.0\.0\.1:(\d+)/"
    with Daemon(cfg, pattern, daemon_cpu, client_cpu, "viewer bench") as d:
        time.sleep(WARMUP_S)
        # no viewer and one viewer alternate in ROUNDS slices, so a disturbance of the shared
        # machine is as likely to fall into either
        idle_parts, one_parts = [], []
        for _ in range(ROUNDS):
            idle_parts.append(_phase(d.port, 0, phase_s / ROUNDS))
            one_parts.append(_phase(d.port, 1, phase_s / ROUNDS))
        many = _phase(d.port, MAX_VIEWERS, phase_s)
        time.sleep(1.5)  # the feature log flushes every second
    recs = read_feature_log(workdir / "features")
    shutil.rmtree(workdir, ignore_errors=True)
    idle = {**idle_parts[0], "t": [p["t"] for p in idle_parts]}
    one = {
        "t": [p["t"] for p in one_parts],
        "viewers": 1,
        "jpeg_per_s": float(np.mean([p["jpeg_per_s"] for p in one_parts])),
        "jpeg_kb": float(np.nanmean([p["jpeg_kb"] for p in one_parts])),
        "errors": [e for p in one_parts for e in p["errors"]],
    }
    many["t"] = [many["t"]]
    out = {"pinned": daemon_cpu is not None, "phase_s": phase_s}
    for name, ph in (("idle", idle), ("one", one), ("many", many)):
        out[name] = {**ph, **_loop_stats(recs, ph["t"])}
    ratios = [
        _loop_stats(recs, [b["t"]])["proc_p99_ms"] / p99
        for a, b in zip(idle_parts, one_parts, strict=True)
        if (p99 := _loop_stats(recs, [a["t"]])["proc_p99_ms"]) > 0
    ]
    out["slice_ratio_median"] = float(np.median(ratios)) if ratios else float("nan")
    return out


def run() -> str:
    r = measure()
    i, o, m = r["idle"], r["one"], r["many"]

    def change(p: dict) -> float:
        return p["proc_p99_ms"] / i["proc_p99_ms"] - 1.0 if i["proc_p99_ms"] > 0 else float("nan")

    c1, cm = change(o), change(m)
    met = "met" if c1 <= TARGET_P99_INCREASE else "**missed**"
    where = ("daemon pinned to core 0, viewers to core 1" if r["pinned"]
             else "one core shared by daemon and viewers")  # fmt: skip
    rows = [
        ("loop processing p50 / p99 (ms)",
         f"{fmt(i['proc_p50_ms'])} / {fmt(i['proc_p99_ms'])}",
         f"{fmt(o['proc_p50_ms'])} / {fmt(o['proc_p99_ms'])}",
         f"{fmt(m['proc_p50_ms'])} / {fmt(m['proc_p99_ms'])}", ""),
        ("loop p99 change vs no viewer", "", f"{c1 * 100:+.0f} %", f"{cm * 100:+.0f} %",
         f"<= +{TARGET_P99_INCREASE * 100:.0f} % with one viewer: {met}"),
        (f"same, median over {ROUNDS} alternating slice pairs", "",
         f"{(r['slice_ratio_median'] - 1) * 100:+.0f} %", "", ""),
        ("loop latency p99 (ms)", fmt(i["latency_p99_ms"]), fmt(o["latency_p99_ms"]),
         fmt(m["latency_p99_ms"]), ""),
        ("deadline misses", str(i["misses"]), str(o["misses"]), str(m["misses"]), "0"),
        ("JPEG frames/s per viewer", "-", fmt(o["jpeg_per_s"], 1), fmt(m["jpeg_per_s"], 1),
         f"<= {STREAM_FPS:g} (http.stream_fps)"),
        ("JPEG size (KiB)", "-", fmt(o["jpeg_kb"], 1), fmt(m["jpeg_kb"], 1), ""),
        ("frames processed", str(i["frames"]), str(o["frames"]), str(m["frames"]), ""),
    ]  # fmt: skip
    errors = o["errors"] + m["errors"]
    lines = [
        f"## viewer: the status page's MJPEG stream watched while sonotrackd tracks the phantom "
        f"at 25 fps ({r['phase_s']:g} s per phase)",
        "",
        f"{where}; overlay drawn and JPEG-encoded in the viewers' threads, once per frame.",
        "",
        f"| measure | no viewer | 1 viewer | {MAX_VIEWERS} viewers | target |",
        "|---|---|---|---|---|",
    ]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    if errors:
        lines += ["", "viewer errors: " + "; ".join(sorted(set(errors)))]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
