"""A live run recorded with acquisitions (initial targets, automatic ones up to
``tracking.auto_targets``, seeds, an ellipse), releases, a pause and
budget cut-offs replays to the same features, bit for bit (``sonotrackd replay DIR`` then
``sonotrackd compare``), and ``compare`` says where two runs differ."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from daemon import commands as cmd
from daemon.config import settings_from_dict
from daemon.service import Service

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
FRAMES = 90
#: frame count -> the command the operator gives then
PLAN = {
    20: cmd.Release(0),
    30: cmd.AcquireSeed(235.0, 235.0),
    45: cmd.AcquireSeed(380.0, 235.0),
    60: cmd.Release(1),
    62: cmd.Pause(),
    66: cmd.Resume(),
    70: cmd.AcquireEllipse(380.0, 235.0, 30.0, 26.0, 0.0),
}


def sonotrackd(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "daemon", *args], capture_output=True,
                          text=True, timeout=300, cwd=REPO)


def record_live_run(directory: Path, fmt: str, start_at: int = 0) -> list[dict]:
    """The real service on the phantom at 25 fps with a 2 ms tracker budget (fresh contours
    are cut by it), recording from the start (or from frame ``start_at``, by the command the
    page's button sends); the commands of PLAN at their frames."""
    s = settings_from_dict({
        "feature_log": {"enabled": False}, "http": {"enabled": False},
        "modbus": {"tcp": {"enabled": False}}, "record": {"format": fmt},
        "source": {"phantom": {"sequence": "distractor"}}, "loop": {"budget_ms": 2.0},
        "tracking": {"auto_targets": 2, "initial_targets": [
            {"name": "seeded", "seed": [235.0, 235.0]},
            {"name": "drawn", "polygon": [[362, 210], [422, 210], [422, 260], [362, 260]]}]},
    }, "test")
    svc = Service(s, record_dir=None if start_at else str(directory))
    plan = dict(PLAN)
    if start_at:
        plan[start_at] = cmd.StartRecording(str(directory))
    svc.start()
    rec = svc.control.recorder
    try:
        t_end = time.monotonic() + 120.0
        while time.monotonic() < t_end and svc.watchdog.frames < FRAMES:
            svc.tick()
            rec = rec or svc.control.recorder
            if svc.watchdog.frames in plan:
                assert svc.commands.submit(plan.pop(svc.watchdog.frames))
    finally:
        svc.close()
    assert rec is not None and rec.join(30.0)
    assert rec.frames_dropped == 0
    return [json.loads(s) for s in (directory / "frames.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("fmt", ["ffv1", "png"])
def test_a_recorded_run_replays_to_the_same_numbers_bit_for_bit(tmp_path: Path, fmt) -> None:
    rec = tmp_path / "rec"
    lines = record_live_run(rec, fmt)
    events = [ln for ln in lines if "event" in ln]
    framed = [ln for ln in lines if "features" in ln and ln.get("file")]
    assert len(framed) >= FRAMES - 5
    kinds = {(e["event"], e.get("what") or e.get("type")) for e in events}
    assert {("acquire_submit", "initial"), ("initial_polygon", None),
            ("acquire_submit", "auto"), ("acquire_taken", "auto"), ("acquire_submit", "seed"),
            ("command", "Release"), ("command", "Pause"), ("command", "AcquireEllipse")} <= kinds
    # results are taken between ticks, after the frame they were asked on
    submitted = {e["job"]: e["frame"] for e in events if e["event"] == "acquire_submit"}
    taken = {e["job"]: e["frame"] for e in events if e["event"] == "acquire_taken"}
    assert taken and all(taken[j] > submitted[j] for j in taken)
    stops = [(t["stop"], t["iterations"]) for ln in framed for t in ln["features"]["targets"]]
    cut = [n for stop, n in stops if stop == "budget"]
    assert cut, "no frame was cut by the budget: the limits are not exercised"
    paused = [ln for ln in framed if ln["tick"] is None]  # the tracker did not run
    assert paused and len(paused) < len(framed) // 4
    assert all(ln["gap"] >= 0 for ln in framed)

    out = tmp_path / "replay.jsonl"
    r = sonotrackd("replay", str(rec), "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "not replayed" not in r.stderr and "dropped" not in r.stderr, r.stderr
    c = sonotrackd("compare", str(rec), str(out))
    assert c.returncode == 0, c.stdout + c.stderr
    compared = int(c.stdout.split()[0])
    assert compared >= len(framed)  # every frame's targets (both targets on some)

    # the same replay with one number changed in its 7th decimal: found, exit 1
    replayed = [json.loads(s) for s in out.read_text().splitlines()]
    k = next(i for i, x in enumerate(replayed) if x["valid"])
    replayed[k]["cx_px"] += 1e-7
    bent = tmp_path / "bent.jsonl"
    bent.write_text("".join(json.dumps(x) + "\n" for x in replayed))
    c = sonotrackd("compare", str(rec), str(bent))
    assert c.returncode == 1
    row = next(ln.split() for ln in c.stdout.splitlines() if ln.startswith("cx_px"))
    assert float(row[1]) == pytest.approx(1e-7, rel=1e-3) and row[3] == "1"
    assert sonotrackd("compare", str(rec), str(bent), "--tolerance", "cx_px=1e-6").returncode == 0


def test_a_recording_started_while_tracking_replays_bit_for_bit(tmp_path: Path) -> None:
    """Started by the StartRecording command (the page's button) at frame 25, with targets
    tracked: the tracker's state comes first, and the replay starts from it."""
    rec = tmp_path / "rec"
    lines = record_live_run(rec, "ffv1", start_at=25)
    first = next(ln for ln in lines if "features" in ln and ln.get("file"))
    assert first["features"]["targets"], "no target was tracked when the recording began"
    state = next(ln for ln in lines if ln.get("event") == "state")
    assert (rec / state["file"]).is_file()
    out = tmp_path / "replay.jsonl"
    r = sonotrackd("replay", str(rec), "--out", str(out))
    assert r.returncode == 0 and "not replayed" not in r.stderr, r.stderr[-2000:]
    c = sonotrackd("compare", str(rec), str(out))
    assert c.returncode == 0, c.stdout + c.stderr
    framed = [ln for ln in lines if "features" in ln and ln.get("file")]
    assert int(c.stdout.split()[0]) >= len(framed)
