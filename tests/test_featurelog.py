"""The JSONL feature log: content, rotation, flush policies, failures."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import wait_until

from daemon.drivers.featurelog import FILE_NAME, FeatureLog, FeatureLogConfig
from daemon.errors import OutputError
from daemon.features import FeatureVector, StatusFlags, TargetFeatures, TargetStatus


def fv(seq: int, contour: bool = True) -> FeatureVector:
    t = TargetFeatures(
        0, TargetStatus.TRACKING, True, area_px=5000.0 + seq, cx_px=300.5, cy_px=200.25,
        theta_deg=12.0, contour_px=((1.0, 2.0), (3.0, 4.0), (5.0, 1.0)) if contour else None,
    )
    return FeatureVector(
        seq=seq, heartbeat=seq + 1, t_capture_s=1.0, t_publish_s=1.004, wall_time_s=2.0,
        flags=StatusFlags.RUNNING | StatusFlags.FEATURES_VALID, proc_ms=3.5, latency_ms=4.0,
        profile="default", targets=(t,), desired={0: {"cx_mm": 20.0}},
    )


def lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def test_every_vector_is_one_json_line(tmp_path: Path) -> None:
    log = FeatureLog(FeatureLogConfig(directory=str(tmp_path / "a" / "b")))
    log.start()
    for i in range(5):
        log.append(fv(i))
    log.append_event("reload", config_checksum=123)
    log.close()
    recs = lines(tmp_path / "a" / "b" / FILE_NAME)
    assert [r["seq"] for r in recs[:5]] == [0, 1, 2, 3, 4]
    r = recs[2]
    assert r["flags"] == 9 and r["flag_names"] == ["RUNNING", "FEATURES_VALID"]
    assert r["targets"][0]["area_px"] == 5002.0 and r["targets"][0]["status"] == "tracking"
    assert "contour_px" not in r["targets"][0]  # not by default
    assert r["desired"] == {"0": {"cx_mm": 20.0}}
    assert recs[5]["event"] == "reload" and recs[5]["config_checksum"] == 123
    assert log.written_lines == 6 and log.lost_lines == 0


def test_contours_when_asked(tmp_path: Path) -> None:
    log = FeatureLog(FeatureLogConfig(directory=str(tmp_path), contours=True))
    log.start()
    log.append(fv(0))
    log.close()
    assert lines(tmp_path / FILE_NAME)[0]["targets"][0]["contour_px"][1] == [3.0, 4.0]


def test_rotation_by_size_keeps_the_newest_lines_contiguous(tmp_path: Path) -> None:
    cfg = FeatureLogConfig(directory=str(tmp_path), max_bytes=4096, backups=2)
    log = FeatureLog(cfg)
    log.start()
    n = 200
    for i in range(n):
        log.append(fv(i))
    log.close()
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == [FILE_NAME, f"{FILE_NAME}.1", f"{FILE_NAME}.2"]
    for name in files:
        assert (tmp_path / name).stat().st_size <= 4096
    seqs = [r["seq"] for name in (f"{FILE_NAME}.2", f"{FILE_NAME}.1", FILE_NAME)
            for r in lines(tmp_path / name)]
    assert seqs[-1] == n - 1 and seqs == list(range(seqs[0], n))  # oldest dropped, none between


def test_a_new_run_appends(tmp_path: Path) -> None:
    for run in range(2):
        log = FeatureLog(FeatureLogConfig(directory=str(tmp_path)))
        log.start()
        log.append(fv(run))
        log.close()
    assert [r["seq"] for r in lines(tmp_path / FILE_NAME)] == [0, 1]


@pytest.mark.parametrize("flush", ["every_frame", "every_second"])
def test_lines_reach_the_file_without_closing(tmp_path: Path, flush: str) -> None:
    log = FeatureLog(FeatureLogConfig(directory=str(tmp_path), flush=flush))
    log.start()
    try:
        log.append(fv(0))
        log.append(fv(1))
        assert wait_until(lambda: len(lines(tmp_path / FILE_NAME)) == 2, 20.0)
    finally:
        log.close()


def test_unwritable_directory_is_one_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    log = FeatureLog(FeatureLogConfig(directory=str(blocker / "sub")))
    with pytest.raises(OutputError, match=r"feature_log\.directory = '.*file/sub': cannot write"):
        log.start()
