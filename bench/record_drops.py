"""Recording drops: ``sonotrackd run --record`` at 25 fps, 640x480, with the tracker running.

The daemon runs as a user starts it (phantom source in real time, the tracker following a
target, the feature log writing), once with FFV1 (the default) and once with PNG frames, for
``RECORD_BENCH_S`` seconds each (60 by default). From each recording: frames the loop
published, frames recorded, frames dropped from the recording (queue full or write error),
frames the capture dropped before the tracker (source gaps), the writer's time per frame
(median, p99) and the bytes per frame. Then the FFV1 recording is replayed (``sonotrackd
replay DIR``) and compared with the live features (``sonotrackd compare``): a replay that
follows the recording gives the same numbers. Exit status 1 when the FFV1 run dropped a frame
or its replay differs.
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

REPO = Path(__file__).resolve().parents[1]
DURATION_S = float(os.environ.get("RECORD_BENCH_S", "60"))
CONFIG = (
    '[source]\nkind = "phantom"\n[source.phantom]\nsequence = "lateral"\nrealtime = true\n'
    '[loop]\nfps = 25.0\n[http]\nenabled = false\n[modbus.tcp]\nenabled = false\n'
)


def _env() -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for k in ("JOURNAL_STREAM", "NOTIFY_SOCKET"):
        env.pop(k, None)
    return env


def record(work: Path, fmt: str) -> dict:
    """Run the daemon recording in ``fmt`` for DURATION_S after its first recorded frame."""
    cfg = work / f"{fmt}.toml"
    cfg.write_text(CONFIG + f'[feature_log]\ndirectory = "{work / (fmt + "-log")}"\n'
                   f'[record]\nformat = "{fmt}"\n')
    rec = work / f"rec-{fmt}"
    with open(work / f"{fmt}.stderr", "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "daemon", "run", "--config", str(cfg),
                                 "--record", str(rec)], cwd=work, env=_env(),
                                stdout=subprocess.DEVNULL, stderr=err)
    index = rec / "frames.jsonl"
    t_end = time.monotonic() + 60.0
    while time.monotonic() < t_end and not (index.exists() and index.stat().st_size):
        time.sleep(0.1)
    time.sleep(DURATION_S)
    proc.send_signal(signal.SIGTERM)
    proc.wait(60)
    meta = json.loads((rec / "recording.json").read_text())
    lines = [json.loads(s) for s in index.read_text().splitlines() if s.strip()]
    framed = [ln for ln in lines if "features" in ln and ln.get("file")]
    published = sum(1 for ln in lines if "features" in ln and ln["features"]["proc_ms"] > 0)
    size = sum(p.stat().st_size for p in rec.iterdir() if p.name.startswith("frame"))
    return {
        "fmt": fmt, "dir": rec, "published": published, "recorded": len(framed),
        "dropped": meta.get("frames_dropped", -1), "gaps": sum(ln["gap"] for ln in framed),
        "write_ms": meta.get("write_ms") or {}, "kb": size / max(len(framed), 1) / 1024,
        "seconds": (framed[-1]["t_capture_s"] - framed[0]["t_capture_s"]) if framed else 0.0,
    }


def replay_matches(rec: Path, work: Path) -> tuple[bool, str]:
    out = work / "replay.jsonl"
    r = subprocess.run([sys.executable, "-m", "daemon", "replay", str(rec), "--out", str(out)],
                       cwd=REPO, env=_env(), capture_output=True, text=True, timeout=1800)
    if r.returncode:
        return False, r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "failed"
    c = subprocess.run([sys.executable, "-m", "daemon", "compare", str(rec), str(out)],
                       cwd=REPO, env=_env(), capture_output=True, text=True, timeout=600)
    return c.returncode == 0, c.stdout.splitlines()[0] if c.stdout else c.stderr.strip()


def run() -> str:
    with tempfile.TemporaryDirectory(prefix="sonotrack-record-") as tmp:
        work = Path(tmp)
        rows = [record(work, fmt) for fmt in ("ffv1", "png")]
        same, how = replay_matches(rows[0]["dir"], work)
    load = os.getloadavg()
    lines = [
        "## recording drops (`run --record`, 25 fps, 640x480, tracker running)",
        "",
        f"{DURATION_S:g} s per format; load average at the end {load[0]:.1f}; "
        f"{os.cpu_count()} cores",
        "",
        "| format | seconds | published | recorded | dropped | source gaps | write ms "
        "median | p99 | kB/frame |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        w = r["write_ms"]
        lines.append(
            f"| {r['fmt']} | {r['seconds']:.1f} | {r['published']} | {r['recorded']} | "
            f"{r['dropped']} | {r['gaps']} | {w.get('median', float('nan')):.2f} | "
            f"{w.get('p99', float('nan')):.2f} | {r['kb']:.0f} |"
        )
    lines += ["", f"FFV1 replay against the live features: {'identical' if same else 'DIFFERS'}"
              f" ({how})"]
    if rows[0]["dropped"] or not same:
        lines.append("\nFAILED: the FFV1 recording dropped frames or does not replay")
    return "\n".join(lines)


def main() -> int:
    text = run()
    print(text)
    return 1 if "FAILED" in text else 0


if __name__ == "__main__":
    raise SystemExit(main())
