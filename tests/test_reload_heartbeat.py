"""A heartbeat after a reload never repeats targets measured under the old configuration.

A heartbeat (a tick without a new frame) republishes the last frame's targets until they go
stale. After a reload that changed the calibration, those targets' mm values belong to the old
profile: publishing them valid would hand the robot a wrong vector (and the feature log would
show old millimetres after the reload event).
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from daemon.config import load_settings
from daemon.features import FeatureVector
from daemon.outputs import OutputBase
from daemon.service import Service

pytestmark = pytest.mark.integration


class Keep(OutputBase):
    name = "keep"

    def __init__(self) -> None:
        self.fvs: list[FeatureVector] = []

    def publish(self, fv: FeatureVector) -> None:
        self.fvs.append(fv)


def test_a_heartbeat_after_a_calibration_reload_is_not_valid(tmp_path: Path) -> None:
    cfg = tmp_path / "sonotrack.toml"
    base = '[source.phantom]\nsequence = "lateral"\n[feature_log]\nenabled = false\n'
    cfg.write_text(base + _profile(0.1))
    out = Keep()
    svc = Service(load_settings(cfg), config_path=cfg, outputs=[out])
    svc.start()
    try:
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and not (out.fvs and out.fvs[-1].valid):
            svc.tick()
        assert out.fvs and out.fvs[-1].valid, "no valid frame within 20 s"
        old = out.fvs[-1].targets[0]
        assert old.area_mm2 == pytest.approx(0.01 * old.area_px, rel=1e-6)

        cfg.write_text(base + _profile(0.3))
        assert svc.reload() is True
        hb = svc.loop.heartbeat_tick()  # no new frame yet: the last frame's targets
        assert not hb.valid
        assert all(not t.valid and t.reason == "configuration reloaded" for t in hb.targets)
        assert all(v == 0.0 for t in hb.targets for v in t.values())

        t_end = time.monotonic() + 20
        n = len(out.fvs)
        while time.monotonic() < t_end and not (len(out.fvs) > n and out.fvs[-1].valid):
            svc.tick()
        new = out.fvs[-1].targets[0]
        assert out.fvs[-1].valid
        assert new.area_mm2 == pytest.approx(0.09 * new.area_px, rel=1e-6)
    finally:
        svc.close()


def _profile(mm_per_px: float) -> str:
    return (f"[calibration.profiles.default]\nsx_mm_per_px = {mm_per_px}\n"
            f"sy_mm_per_px = {mm_per_px}\n")
