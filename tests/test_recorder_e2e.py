"""`sonotrackd run --record DIR` records what the loop saw, bit for bit, and `sonotrackd replay
DIR` plays the recording back through the tracker with the same result."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
from conftest import DaemonProcess
from http_support import REPO

from daemon.drivers.phantom import render, sequence_length
from daemon.drivers.recorder import INDEX_NAME, META_NAME
from daemon.playback import FrameReader

SEQUENCE = "distractor"


def _framed_lines(index) -> int:
    """Index lines that name a frame file so far (a line being written is not counted)."""
    if not index.exists():
        return 0
    n = 0
    for s in index.read_text().splitlines():
        try:
            n += bool(json.loads(s).get("file"))
        except (json.JSONDecodeError, KeyError):
            continue
    return n


def _run_daemon(cfg, record_dir, frames: int) -> str:
    """Run until the recording holds ``frames`` frames (not for a fixed time: a loaded
    machine records fewer per second), then SIGTERM; its stderr."""
    d = DaemonProcess(cfg, "--record", str(record_dir), cwd=REPO)
    try:
        d.wait_until(lambda: _framed_lines(record_dir / INDEX_NAME) >= frames, 120.0,
                     f"{frames} recorded frames", 0.05)
        code = d.stop(timeout_s=30)
        err = d.stderr
    finally:
        d.close()
    assert code == 0, err[-3000:]
    assert "Traceback" not in err
    return err


def test_run_records_losslessly_and_replay_reproduces_the_tracking(tmp_path):
    cfg = tmp_path / "sonotrack.toml"
    cfg.write_text(
        f'[source.phantom]\nsequence = "{SEQUENCE}"\n'
        "[http]\nenabled = false\n[modbus.tcp]\nenabled = false\n"
        f'[feature_log]\ndirectory = "{tmp_path / "features"}"\n'
    )
    rec = tmp_path / "rec"
    err = _run_daemon(cfg, rec, 60)
    assert re.search(r"recording .*closed: \d+ frames written, 0 dropped", err), err[-2000:]

    lines = [json.loads(s) for s in (rec / INDEX_NAME).read_text().splitlines()]
    framed = [ln for ln in lines if "features" in ln and ln.get("file")]
    assert len(framed) >= 40  # the run above lasted until 60 were recorded
    meta = json.loads((rec / META_NAME).read_text())
    assert meta["frames_written"] == len(framed) and meta["frames_dropped"] == 0
    n = sequence_length(SEQUENCE)
    assert meta["frame_format"] == "ffv1" and {ln["file"] for ln in framed} == {"frames_000.mkv"}
    reader = FrameReader(rec)
    for ln in framed[:: max(len(framed) // 8, 1)]:  # the phantom's frame, bit for bit
        img = reader.image(ln["file"], ln["index"])
        assert img.dtype == np.uint8 and img.ndim == 2
        assert np.array_equal(img, render(SEQUENCE, ln["seq"] % n, 1)[0]), ln["file"]

    # replay the folder: seeded where the daemon tracked, the same target comes out
    first = next(ln for ln in framed if any(t["valid"] for t in ln["features"]["targets"]))
    k0 = framed.index(first)
    t0 = next(t for t in first["features"]["targets"] if t["valid"])
    out = tmp_path / "replay.jsonl"
    res = subprocess.run(
        [sys.executable, "-m", "daemon", "replay", str(rec), "--out", str(out),
         "--seed", f"{t0['cx_px']:.1f},{t0['cy_px']:.1f}"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    replayed = [json.loads(s) for s in out.read_text().splitlines() if s.strip()]
    by_frame: dict[int, dict] = {}
    for r in replayed:
        by_frame.setdefault(r["frame"], r)
    assert len(by_frame) == len(framed)  # every recorded frame replayed, in order
    compared = 0
    for k, ln in enumerate(framed[k0 + 5 :], start=k0 + 5):  # after both settled
        live = next((t for t in ln["features"]["targets"] if t["valid"]), None)
        again = by_frame.get(k)
        if live is None or again is None or not again["valid"]:
            continue
        assert (
            abs(again["cx_px"] - live["cx_px"]) < 1.5 and abs(again["cy_px"] - live["cy_px"]) < 1.5
        )
        compared += 1
    assert compared >= 20

    # replay the recording as the daemon ran it: the same numbers, bit for bit
    same = tmp_path / "same.jsonl"
    res = subprocess.run([sys.executable, "-m", "daemon", "replay", str(rec), "--out", str(same)],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    res = subprocess.run([sys.executable, "-m", "daemon", "compare", str(rec), str(same)],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
