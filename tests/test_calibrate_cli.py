"""``sonotrackd calibrate`` end to end: real CLI (subprocess and daemon.cli.main), real files,
real video through OpenCV, the configured source; errors leave the configuration untouched."""

from __future__ import annotations

import difflib
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from sample_data import PYMUST

from daemon.cli import main
from daemon.config import REPO_DEFAULT_PATH, load_settings
from tools.nwire_phantom import PhantomSpec, render

ROOT = Path(__file__).resolve().parent.parent
PYMUST_FRAME = PYMUST / "sample02_two_targets" / "frame_0000.png"
JSON_KEYS = {
    "sx_mm_per_px", "sy_mm_per_px", "sx_sigma", "sy_sigma", "dots_used", "dots_rejected",
    "distances_used", "distances_rejected", "written",
}
CAL_KEYS = ("sx_mm_per_px", "sy_mm_per_px", "sx_sigma", "sy_sigma", "depth_mm")


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "daemon", "calibrate", *args],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )


@pytest.fixture
def config(tmp_path) -> Path:
    p = tmp_path / "sonotrack.toml"
    shutil.copyfile(REPO_DEFAULT_PATH, p)
    return p


def phantom_png(tmp_path: Path, name: str, **kw) -> Path:
    ph = render(PhantomSpec(**kw))
    p = tmp_path / name
    assert cv2.imwrite(str(p), ph.image)
    return p


def phantom_video(path: Path, fourcc: str, n: int, **kw) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 25.0, (640, 480),
                        isColor=False)
    assert w.isOpened(), f"no {fourcc} writer"
    for i in range(n):
        w.write(render(PhantomSpec(seed=40 + i, **kw)).image)
    w.release()
    return path


def only_backups(folder: Path) -> list[str]:
    return sorted(n for n in os.listdir(folder) if n.endswith(".bak"))


# --------------------------------------------------------------------------- writing
def test_horizontal_then_vertical_into_one_profile_via_the_real_cli(tmp_path, config) -> None:
    h = phantom_png(tmp_path, "h.png", pattern="horizontal", sx_mm_per_px=0.24,
                    extra_reflections=3, missing=(3,), seed=1)
    before = config.read_text()
    r = cli(str(h), "--pattern", "horizontal", "--profile", "depth_75mm", "--config",
            str(config), "--depth-mm", "75", "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert set(rep) >= JSON_KEYS
    assert rep["written"] is True and rep["sy_mm_per_px"] is None and rep["sy_sigma"] is None
    assert rep["sx_mm_per_px"] == pytest.approx(0.24, rel=0.01)
    assert abs(rep["sx_mm_per_px"] - 0.24) <= rep["sx_sigma"]
    assert rep["dots_used"] == 6 and rep["distances_used"] == 4
    assert rep["distances_rejected"] == 1  # the gap over the missing wire
    assert rep["dots_rejected"] >= 2  # the extra reflections off the row
    assert Path(rep["backup"]).read_text() == before

    v = phantom_png(tmp_path, "v.png", pattern="vertical", sx_mm_per_px=0.24,
                    sy_mm_per_px=0.23, seed=2)
    r = cli(str(v), "--pattern", "vertical", "--profile", "depth_75mm", "--config", str(config))
    assert r.returncode == 0, r.stderr
    assert "sy = 0.2" in r.stdout and "written:" in r.stdout and "SIGHUP" in r.stdout

    after = config.read_text()
    added = [ln for ln in difflib.ndiff(before.splitlines(), after.splitlines())
             if ln.startswith(("+ ", "- "))]
    assert all(ln.startswith("+ ") for ln in added), added  # nothing of the old file changed
    bodies = [ln[2:] for ln in added if ln[2:]]
    assert bodies[0] == "[calibration.profiles.depth_75mm]"
    assert sorted(b.split(" = ")[0] for b in bodies[1:]) == sorted(("id", *CAL_KEYS))
    prof = load_settings(config).calibration.profiles["depth_75mm"]
    assert prof.id is not None  # selectable by number beside the default's id
    assert prof.sx_mm_per_px == pytest.approx(0.24, rel=0.01)
    assert prof.sy_mm_per_px == pytest.approx(0.23, rel=0.01)
    assert prof.depth_mm == 75.0 and prof.sx_sigma > 0 and prof.sy_sigma > 0
    assert len(only_backups(config.parent)) == 2


def test_diagonal_updates_an_existing_profile_in_place(tmp_path, config) -> None:
    d = phantom_png(tmp_path, "d.png", pattern="diagonal", sx_mm_per_px=0.31, seed=3)
    before = config.read_text()
    assert main([
        "calibrate", str(d), "--pattern", "diagonal", "--profile", "default",
        "--config", str(config),
    ]) == 0
    diff = [ln for ln in difflib.ndiff(before.splitlines(), config.read_text().splitlines())
            if ln.startswith(("+ ", "- "))]
    assert sorted(ln[:2] + ln[2:].split(" = ")[0] for ln in diff) == sorted(
        ["- sx_mm_per_px", "- sy_mm_per_px", "+ sx_mm_per_px", "+ sy_mm_per_px",
         "+ sx_sigma", "+ sy_sigma"]
    )
    prof = load_settings(config).calibration.profiles["default"]
    assert prof.sx_mm_per_px == pytest.approx(0.31, rel=0.02)
    assert prof.sy_mm_per_px == pytest.approx(0.31, rel=0.02)


def test_dry_run_writes_nothing_and_says_so(tmp_path, config, capsys) -> None:
    h = phantom_png(tmp_path, "h.png", pattern="horizontal", sx_mm_per_px=0.39, seed=4)
    before = digest(config)
    assert main(["calibrate", str(h), "--pattern", "horizontal", "--profile", "default",
                 "--config", str(config), "--dry-run", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["written"] is False and rep["dry_run"] is True and rep["backup"] is None
    assert rep["sx_mm_per_px"] == pytest.approx(0.39, rel=0.01)
    assert digest(config) == before and only_backups(config.parent) == []
    # without any configuration file a dry run still measures
    assert main(["calibrate", str(h), "--pattern", "horizontal", "--profile", "x",
                 "--dry-run"]) == 0
    assert "dry run: nothing written" in capsys.readouterr().out


def test_custom_spacing(tmp_path, config, capsys) -> None:
    h = phantom_png(tmp_path, "h20.png", pattern="horizontal", sx_mm_per_px=0.31,
                    step_mm=(20.0, 0.0), seed=6)
    assert main(["calibrate", str(h), "--pattern", "horizontal", "--profile", "default",
                 "--spacing-mm", "20", "--dry-run", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["sx_mm_per_px"] == pytest.approx(0.31, rel=0.01)
    assert rep["spacing_mm"] == {"x": 20.0, "y": None}


# --------------------------------------------------------------------------- inputs
def test_video_file_as_image_argument_uses_every_frame(tmp_path, capsys) -> None:
    avi = phantom_video(tmp_path / "clip.avi", "MJPG", 5, pattern="vertical", sx_mm_per_px=0.31)
    assert main(["calibrate", str(avi), "--pattern", "vertical", "--profile", "d100",
                 "--dry-run", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["frames"] == 5 and [f["label"] for f in rep["per_frame"]][-1] == "clip.avi#4"
    assert rep["sy_mm_per_px"] == pytest.approx(0.31, rel=0.01)
    assert main(["calibrate", str(avi), "--pattern", "vertical", "--profile", "d100",
                 "--frames", "2", "--dry-run", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 2


def test_grab_from_the_configured_video_source(tmp_path, config) -> None:
    pytest.importorskip("daemon.drivers.video")
    avi = phantom_video(tmp_path / "nwire.avi", "FFV1", 6, pattern="horizontal",
                        sx_mm_per_px=0.31)
    text = config.read_text().replace('kind = "phantom"', 'kind = "video"').replace(
        'path = ""', f'path = "{avi}"'
    )
    config.write_text(text)
    r = cli("--pattern", "horizontal", "--profile", "default", "--config", str(config),
            "--frames", "4", "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["frames"] == 4 and rep["written"] is True
    assert rep["per_frame"][0]["label"].startswith("video:nwire.avi")
    assert load_settings(config).calibration.profiles["default"].sx_mm_per_px == pytest.approx(
        0.31, rel=0.01
    )


def test_grab_from_the_builtin_phantom_finds_no_wires(config) -> None:
    """The default source is the tracking phantom (balloons, no wires): a clear refusal."""
    pytest.importorskip("daemon.drivers.phantom")
    before = digest(config)
    r = cli("--pattern", "horizontal", "--profile", "default", "--config", str(config),
            "--frames", "2")
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert "phantom:" in r.stderr and "no recognisable horizontal N-wire pattern" in r.stderr
    assert digest(config) == before and only_backups(config.parent) == []


# --------------------------------------------------------------------------- refusals
def _black(tmp_path):
    p = tmp_path / "black.png"
    cv2.imwrite(str(p), np.zeros((480, 640), np.uint8))
    return [str(p)], "black.png: picture is black"


def _blank(tmp_path):
    p = tmp_path / "blank.png"
    cv2.imwrite(str(p), np.full((480, 640), 200, np.uint8))
    return [str(p)], "blank.png: picture is blank"


def _garbage(tmp_path):
    p = tmp_path / "broken.png"
    p.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    return [str(p)], "broken.png: cannot read as an image"


def _missing(tmp_path):
    return [str(tmp_path / "nope.png")], "nope.png: no such file"


def _no_pattern(tmp_path):
    return [str(PYMUST_FRAME)], "frame_0000.png: no recognisable horizontal N-wire pattern"


def _inconsistent(tmp_path):
    a = phantom_png(tmp_path, "a.png", pattern="horizontal", sx_mm_per_px=0.24, seed=1)
    b = phantom_png(tmp_path, "b.png", pattern="horizontal", sx_mm_per_px=0.31, seed=2)
    return [str(a), str(b)], "inconsistent frames"


def _too_few(tmp_path):
    p = phantom_png(tmp_path, "few.png", pattern="horizontal", sx_mm_per_px=0.24, n_wires=4)
    return [str(p)], "too few wires: 4 usable in few.png, need 5"


def _too_uncertain(tmp_path):
    p = phantom_png(tmp_path, "ok.png", pattern="horizontal", sx_mm_per_px=0.24)
    return [str(p), "--max-rel-sigma", "0.002"], "uncertainty of sx is 0.7 %"


@pytest.mark.parametrize("case", [_black, _blank, _garbage, _missing, _no_pattern,
                                  _inconsistent, _too_few, _too_uncertain])
def test_bad_input_is_one_line_exit_2_and_the_config_untouched(tmp_path, config, capsys, case):
    args, message = case(tmp_path)
    before = digest(config)
    rc = main(["calibrate", *args, "--pattern", "horizontal", "--profile", "default",
               "--config", str(config)])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("sonotrackd calibrate: error: ") and err.count("\n") == 1, err
    assert message in err
    assert digest(config) == before
    assert [n for n in os.listdir(tmp_path) if n.endswith((".bak", ".tmp"))] == []


@pytest.mark.parametrize("case", [_too_few, _too_uncertain])
def test_force_writes_a_refused_result(tmp_path, config, capsys, case) -> None:
    args, _ = case(tmp_path)
    rc = main(["calibrate", *args, "--pattern", "horizontal", "--profile", "default",
               "--config", str(config), "--force", "--json"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["written"] is True and rep["forced"] is True
    assert any(n.startswith("forced despite:") for n in rep["notes"])
    assert load_settings(config).calibration.profiles["default"].sx_mm_per_px == pytest.approx(
        0.24, rel=0.01
    )


def test_refusal_still_reports_the_numbers(tmp_path, config, capsys) -> None:
    args, _ = _too_few(tmp_path)
    assert main(["calibrate", *args, "--pattern", "horizontal", "--profile", "default",
                 "--config", str(config), "--json"]) == 2
    rep = json.loads(capsys.readouterr().out)
    assert rep["written"] is False and rep["refused"].startswith("too few wires")
    assert rep["dots_used"] == 4


def test_writing_needs_a_config_file(tmp_path, capsys) -> None:
    p = phantom_png(tmp_path, "h.png", pattern="horizontal")
    assert main(["calibrate", str(p), "--pattern", "horizontal", "--profile", "d"]) == 2
    assert "give --config FILE" in capsys.readouterr().err


# --------------------------------------------------------------------------- PNG, self-test
def test_png_report_shows_used_and_rejected(tmp_path) -> None:
    h = phantom_png(tmp_path, "h.png", pattern="horizontal", sx_mm_per_px=0.24,
                    extra_reflections=4, missing=(2,), seed=9)
    out = tmp_path / "report.png"
    r = cli(str(h), "--pattern", "horizontal", "--profile", "p", "--dry-run", "--png", str(out))
    assert r.returncode == 0, r.stderr
    img = cv2.imread(str(out), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[1] == 1280 and img.shape[0] > 960
    b, g, rd = (img[:, :, k].astype(int) for k in range(3))
    green = (g > 150) & (rd < 120) & (b < 120)
    red = (rd > 180) & (g < 90) & (b < 90)
    assert green.sum() > 500  # used distances and circles
    assert red.sum() > 100  # the gap and the rejected reflections
    assert f"annotated picture: {out}" in r.stdout


def test_png_of_a_failed_frame_is_written_too(tmp_path) -> None:
    out = tmp_path / "why.png"
    r = cli(str(PYMUST_FRAME), "--pattern", "vertical", "--profile", "p", "--dry-run",
            "--png", str(out))
    assert r.returncode == 2 and f"(annotated picture: {out})" in r.stderr
    assert cv2.imread(str(out)) is not None


def test_self_test_passes(capsys) -> None:
    assert main(["calibrate", "--self-test", "--pattern", "diagonal", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["passed"] is True and len(rep["results"]) == 6
    assert all(abs(r["error_rel"]) <= 0.02 for r in rep["results"])


def test_activate_makes_the_measured_profile_the_one_the_daemon_uses(tmp_path, config) -> None:
    h = phantom_png(tmp_path, "h.png", pattern="horizontal", sx_mm_per_px=0.31, seed=3)
    r = cli(str(h), "--pattern", "horizontal", "--profile", "depth_100mm", "--config",
            str(config))
    assert r.returncode == 0, r.stderr
    assert "not active: the daemon keeps profile 'default'" in r.stdout
    assert f"configuration: {config} (--config)" in r.stdout
    assert load_settings(config).calibration.active == "default"
    r = cli(str(h), "--pattern", "horizontal", "--profile", "depth_100mm", "--config",
            str(config), "--activate", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["active"] is True
    s = load_settings(config)
    assert s.calibration.active == "depth_100mm"
    assert s.calibration.active_profile().sx_mm_per_px == pytest.approx(0.31, rel=0.01)
