"""A running daemon picks a new calibration up on SIGHUP: ``sonotrackd run`` on the phantom,
``sonotrackd calibrate`` writes the active profile, SIGHUP, and the published mm change."""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import tomlkit
from conftest import START_TIMEOUT_S, DaemonProcess

from daemon.config import REPO_DEFAULT_PATH
from tools.nwire_phantom import PhantomSpec, render

ROOT = Path(__file__).resolve().parent.parent


def _records(log: Path) -> list[dict]:
    if not log.exists():
        return []
    out = []
    for line in log.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):  # a line being written
            out.append(json.loads(line))
    return out


def _mm2_per_px2(rec: dict) -> float | None:
    for t in rec.get("targets", []):
        if t.get("valid") and t.get("area_px", 0) > 0:
            return t["area_mm2"] / t["area_px"]
    return None


def _wait(predicate, log: Path, d: DaemonProcess, timeout_s: float, what: str):
    return d.wait_until(lambda: predicate(_records(log)), timeout_s, what, 0.1)


@pytest.mark.timeout(120)
def test_sighup_applies_the_written_calibration(tmp_path) -> None:
    doc = tomlkit.parse(REPO_DEFAULT_PATH.read_text())
    doc["modbus"]["tcp"]["enabled"] = False
    doc["http"]["enabled"] = False
    doc["feature_log"]["directory"] = str(tmp_path / "features")
    doc["feature_log"]["flush"] = "every_frame"
    config = tmp_path / "sonotrack.toml"
    config.write_text(tomlkit.dumps(doc))
    log = tmp_path / "features" / "features.jsonl"
    image = tmp_path / "h.png"
    cv2.imwrite(str(image), render(PhantomSpec(pattern="horizontal", sx_mm_per_px=0.24)).image)

    d = DaemonProcess(config, cwd=tmp_path)
    proc = d.proc
    try:
        before = _wait(lambda recs: next((r for r in (_mm2_per_px2(x) for x in recs)
                                          if r is not None), None),
                       log, d, START_TIMEOUT_S, "valid target with the old calibration")
        assert before == pytest.approx(0.1 * 0.1, rel=1e-6)

        r = subprocess.run([sys.executable, "-m", "daemon", "calibrate", str(image), "--pattern",
                            "horizontal", "--profile", "default", "--config", str(config),
                            "--json"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        sx = json.loads(r.stdout)["sx_mm_per_px"]
        assert sx == pytest.approx(0.24, rel=0.01)

        n_before = len(_records(log))
        proc.send_signal(signal.SIGHUP)

        def after_reload(recs):
            later = recs[n_before:]
            k = next((i for i, x in enumerate(later) if x.get("event") == "reload"), None)
            if k is None:
                return None
            # frames processed after it (a heartbeat record repeats the frame before the reload)
            frames = [x for x in later[k + 1:] if x.get("proc_ms", 0) > 0]
            return next((v for v in (_mm2_per_px2(x) for x in frames) if v is not None), None)

        after = _wait(after_reload, log, d, 30.0, "valid target after the reload")
        written = float(f"{sx:.6g}")
        assert after == pytest.approx(written * 0.1, rel=1e-6)
    finally:
        try:
            d.stop(timeout_s=15)
        finally:
            d.close()
        err = d.stderr
    assert "Traceback" not in err, err
    assert "reload refused" not in err
