"""The feature log across reloads on a full disk (a real small tmpfs): every processed frame is
logged or counted as lost, over the daemon's life, and no line is cut. A reload in the same
directory hands the log over (one writer per file); one to another directory starts the new log
beside the old one, whose final flush's losses still count."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from daemon.config import load_settings
from daemon.service import Service


@pytest.fixture
def tmpfs(tmp_path: Path):
    """Mount a 64 kB tmpfs under tmp_path (root only); all unmounted afterwards."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root and mount(8) for a real small filesystem")
    mounted: list[Path] = []

    def mount(name: str) -> Path:
        where = tmp_path / name
        where.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(where)],
                           capture_output=True, text=True, timeout=30)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()[:200]}")
        mounted.append(where)
        # tmpfs counts whole 4 kB pages: leave one (some 6 lines), not a fraction of one,
        # which may round to none (then nothing is ever logged)
        (where / "filler").write_bytes(b"x" * (64 * 1024 - 4096))
        return where

    yield mount
    for where in reversed(mounted):
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=30)


def _config(path: Path, log_dir: Path, flush: str) -> None:
    path.write_text(
        '[source.phantom]\nsequence = "lateral"\n'
        f'[feature_log]\ndirectory = "{log_dir}"\nflush = "{flush}"\nmax_bytes = 4096\n'
        # enough backups that no rotation deletes a logged line the audit then misses
        "backups = 10\n[modbus.tcp]\nenabled = false\n[http]\nenabled = false\n"
        "[serial]\nenabled = false\n"
    )


def _ticks(svc: Service, n: int) -> None:
    for _ in range(n):
        svc.reloader.between_ticks()
        svc.tick()


def _reload(svc: Service, timeout_s: float = 20.0) -> None:
    """A SIGHUP's reload as ``run`` does it: prepared in a thread, swapped between ticks;
    the loop ticks throughout (frames reach the log while the old one closes)."""
    svc.reloader.begin()
    t_end = time.monotonic() + timeout_s
    while svc.reloader._reload_thread is not None and time.monotonic() < t_end:
        _ticks(svc, 1)
    assert svc.reloader._reload_thread is None, "the reload did not finish"


def _read(dirs: list[Path]) -> tuple[list[dict], int]:
    recs, corrupt = [], 0
    for d in dirs:
        for p in sorted(d.glob("features.jsonl*")):
            for line in p.read_bytes().split(b"\n"):
                if not line.strip():
                    continue
                try:
                    recs.append(json.loads(line))
                except ValueError:
                    corrupt += 1
    return recs, corrupt


@pytest.mark.integration
def test_reloads_on_a_full_disk_log_or_count_every_frame(tmp_path: Path, tmpfs) -> None:
    a, b = tmpfs("a"), tmpfs("b")
    cfg = tmp_path / "sonotrack.toml"
    _config(cfg, a / "features", "every_frame")
    svc = Service(load_settings(cfg), config_path=cfg)
    svc.start()
    try:
        _ticks(svc, 60)  # fills a
        _config(cfg, a / "features", "every_second")  # the same directory: handed over
        _reload(svc)
        _ticks(svc, 60)
        _config(cfg, b / "features", "every_frame")  # another directory: beside the old one
        _reload(svc)
        _ticks(svc, 60)
        (b / "filler").unlink()  # room for the stop record
        _ticks(svc, 5)
    finally:
        svc.close()
    frames = svc.watchdog.frames
    health = svc.fanout.log_health()
    recs, corrupt = _read([a / "features", b / "features"])
    logged = {(r["seq"], r["t_capture_s"]) for r in recs
              if "seq" in r and "event" not in r and not r.get("heartbeat_only")}
    stop = [r for r in recs if r.get("event") == "stop"]
    assert corrupt == 0
    assert health.lost_frame_lines > 0 and logged, "the disks were not really full"
    assert len(logged) + health.lost_frame_lines == frames, (len(logged), health, frames)
    assert len(stop) == 1 and stop[0]["frames"] == frames
    assert stop[0]["log_frame_lines_lost_total"] == health.lost_frame_lines
    assert stop[0]["log_lines_lost_total"] == health.lost_lines


@pytest.mark.unit
def test_the_log_directory_is_a_claim_however_spelled(tmp_path: Path) -> None:
    from daemon.drivers.featurelog import FeatureLogConfig
    from daemon.outputs import claims

    a = FeatureLogConfig(directory=str(tmp_path / "logs"))
    same = FeatureLogConfig(directory=str(tmp_path / "x" / ".." / "logs"), flush="every_frame")
    other = FeatureLogConfig(directory=str(tmp_path / "other"))
    assert claims(a) & claims(same)
    assert not claims(a) & claims(other)
    assert claims(FeatureLogConfig(directory=str(tmp_path / "logs"), enabled=False)) == set()
