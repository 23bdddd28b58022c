"""``sonotrackd replay`` as a user runs it: real process, real files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from sample_data import PYMUST

from daemon.drivers.phantom import render

REPO = Path(__file__).resolve().parents[1]
SAMPLES = PYMUST
KEYS = {
    "frame",
    "target",
    "status",
    "valid",
    "area_px",
    "cx_px",
    "cy_px",
    "theta_deg",
    "semi_major_px",
    "semi_minor_px",
    "eccentricity",
    "area_mm2",
    "cx_mm",
    "cy_mm",
    "semi_major_mm",
    "semi_minor_mm",
    "iterations",
    "stop",
    "proc_ms",
}


def sonotrackd(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "daemon", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )


def records(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def test_phantom_replay_prints_features_that_follow_the_truth() -> None:
    r = sonotrackd("replay", "phantom:lateral", "--max-frames", "20", "--contour")
    assert r.returncode == 0, r.stderr
    recs = records(r.stdout)
    assert [x["frame"] for x in recs] == list(range(20))
    for rec in recs:
        assert rec.keys() >= KEYS and rec["valid"] and rec["status"] == "tracking"
        assert rec["stop"] in {"converged", "max_iter", "budget"}
        assert len(rec["contour"]) == 256
    for i in (0, 10, 19):
        _, truth = render("lateral", i, seed=1)
        assert abs(recs[i]["cx_px"] - truth[0].cx_px) < 1.5
        assert abs(recs[i]["cy_px"] - truth[0].cy_px) < 1.5


def test_video_file_with_two_seeds_and_out_file(tmp_path: Path) -> None:
    if not SAMPLES.is_dir():
        pytest.skip(f"sample data not found at {SAMPLES}")
    truth = json.loads((SAMPLES / "sample02_two_targets" / "truth.json").read_text())
    t0 = truth["frames"][0]["targets"]
    out = tmp_path / "f.jsonl"
    seeds = [f"{t['cx']},{t['cy']}" for t in t0]
    r = sonotrackd(
        "replay",
        str(SAMPLES / "sample02_two_targets.avi"),
        "--seed",
        seeds[0],
        "--seed",
        seeds[1],
        "--out",
        str(out),
        "--max-frames",
        "5",
    )
    assert r.returncode == 0, r.stderr
    recs = records(out.read_text())
    assert len(recs) == 10 and {x["target"] for x in recs} == {0, 1}
    last = [x for x in recs if x["frame"] == 4]
    for rec, tg in zip(
        sorted(last, key=lambda x: x["target"]), truth["frames"][4]["targets"], strict=True
    ):
        assert np.hypot(rec["cx_px"] - tg["cx"], rec["cy_px"] - tg["cy"]) < 2.0
        assert rec["area_mm2"] == pytest.approx(tg["area_mm2"], rel=0.08)


def test_image_folder_with_a_corrupt_frame_in_the_middle(tmp_path: Path) -> None:
    for i in range(6):
        img, _ = render("axial", i, seed=1)
        cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), img)
    (tmp_path / "f003.png").write_bytes(b"not a png")
    _, truth = render("axial", 0, seed=1)
    r = sonotrackd(
        "replay",
        str(tmp_path),
        "--init-ellipse",
        f"{truth[0].cx_px},{truth[0].cy_px},{truth[0].a_px * 0.8},{truth[0].b_px * 0.8},0",
    )
    assert r.returncode == 0, r.stderr
    recs = records(r.stdout)
    assert [x["frame"] for x in recs] == list(range(6))
    assert not recs[3]["valid"] and "bad frame" in recs[3]["reason"]
    assert all(recs[i]["valid"] for i in (0, 1, 2, 4, 5))


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["replay", "/nonexistent/video.avi"], "no such file"),
        (["replay", "phantom:nosuch"], "nosuch"),
        (["replay", "phantom:lateral", "--seed", "1,2,3"], "--seed needs 2 numbers"),
        (["check-config", "/nonexistent.toml"], "cannot read"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args: list[str], needle: str) -> None:
    r = sonotrackd(*args)
    assert r.returncode == (78 if args[0] == "check-config" else 2)  # 78: EX_CONFIG
    assert needle in r.stderr
    assert "Traceback" not in r.stderr


def test_corrupt_video_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"RIFF\x00\x00\x00\x00AVI garbage" * 10)
    r = sonotrackd("replay", str(bad))
    assert r.returncode == 2 and "Traceback" not in r.stderr and str(bad) in r.stderr


def test_check_config_prints_derived_parameters_and_poles() -> None:
    r = sonotrackd("check-config", str(REPO / "config" / "default.toml"))
    assert r.returncode == 0, r.stderr
    for word in ("gamma", "k1", "k2", "k3", "dt", "poles", "alpha = 0.0027"):
        assert word in r.stdout


def test_a_seed_outside_the_image_area_is_an_input_error() -> None:
    r = sonotrackd("replay", "phantom:lateral", "--max-frames", "3", "--seed", "10,10")
    assert r.returncode == 2 and r.stdout == ""
    (line,) = r.stderr.strip().splitlines()
    assert "--seed 10,10" in line and "outside the image area" in line
    r = sonotrackd("replay", "phantom:lateral", "--max-frames", "3", "--seed", "320,240")
    assert r.returncode == 0, r.stderr
