"""``sonotrackd compare``: reads a replay's output and a recording's index alike, reports per
field max, median and frames that differ, and refuses bad input with one line."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from daemon import compare
from daemon.errors import SourceError, UsageError

pytestmark = pytest.mark.unit


def _replay_line(frame: int, target: int, cx: float, valid: bool = True, **kw) -> dict:
    rec = {"frame": frame, "target": target, "status": "tracking", "valid": valid,
           "cx_px": cx, "cy_px": 100.0, "iterations": 12, "stop": "converged", "quality": 0.9}
    rec.update(kw)
    return rec


def _write(path: Path, lines: list[dict]) -> Path:
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    return path


def _run(a: Path, b: Path, *tol: str) -> int:
    return compare.run(argparse.Namespace(a=str(a), b=str(b), tolerance=list(tol) or None))


def test_per_field_max_median_and_frames(tmp_path: Path, capsys) -> None:
    a = _write(tmp_path / "a.jsonl", [_replay_line(i, 0, 10.0 + i) for i in range(5)])
    b = _write(tmp_path / "b.jsonl", [_replay_line(i, 0, 10.0 + i + (0.5 if i in (1, 3) else 0),
                                                   stop="budget" if i == 4 else "converged")
                                      for i in range(5)])
    assert _run(a, b) == 1
    out = capsys.readouterr().out
    rows = {ln.split()[0]: ln.split() for ln in out.splitlines()[2:]}
    assert rows["cx_px"][1:4] == ["0.5", "0", "2"]  # max, median, frames
    assert rows["cy_px"][1:4] == ["0", "0", "0"]
    assert rows["stop"][3] == "1"
    assert _run(a, b, "0.5") == 1  # stop differs: labels are equal or not
    assert _run(a, a) == 0


def test_a_recording_index_and_a_replay_are_matched_by_seq_and_target(tmp_path: Path) -> None:
    target = {"target_id": 1, "status": "tracking", "valid": True, "cx_px": 3.25, "cy_px": 4.0,
              "iterations": 7, "stop": "budget", "quality": 0.75}
    index = [
        {"event": "command", "frame": 17, "type": "Pause", "args": {}},
        {"file": "frames_000.mkv", "index": 0, "seq": 17, "features": {"targets": [target]}},
        {"file": None, "seq": 17, "features": {"targets": [dict(target, cx_px=99.0)]}},
    ]
    rec = _write(tmp_path / "frames.jsonl", index)
    rows = compare.load(tmp_path)  # the directory names its index
    assert list(rows) == [(17, 1)] and rows[(17, 1)]["cx_px"] == 3.25  # the heartbeat skipped
    again = _write(tmp_path / "r.jsonl", [_replay_line(17, 1, 3.25, cy_px=4.0, iterations=7,
                                                       stop="budget", quality=0.75),
                                          _replay_line(17, -1, 0.0, valid=False)])
    assert _run(rec, again) == 0
    extra = _write(tmp_path / "x.jsonl", [_replay_line(17, 1, 3.25, cy_px=4.0, iterations=7,
                                                       stop="budget", quality=0.75),
                                          _replay_line(18, 1, 3.0)])
    assert _run(rec, extra) == 1  # a frame in one file only


def test_bad_input_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="cannot read"):
        compare.load(tmp_path / "missing.jsonl")
    (tmp_path / "bad.jsonl").write_text('{"frame": 1, "target": 0}\nnot json\n')
    with pytest.raises(SourceError, match=r"bad.jsonl:2: not a JSON line"):
        compare.load(tmp_path / "bad.jsonl")
    with pytest.raises(UsageError, match="no field 'cx'"):
        compare.parse_tolerances(["cx=1"])
    with pytest.raises(UsageError, match="not a number"):
        compare.parse_tolerances(["cx_px=x"])
    assert compare.parse_tolerances(["1e-6", "cx_px=0.5"]) == (1e-6, {"cx_px": 0.5})
