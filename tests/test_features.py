"""One field list: the feature fields of ``TargetFeatures`` are written once, and every consumer
(feature log, /api/features, /api/status and the page table, the register map, the telegrams,
their documentation, the tracking pipeline) derives from ``features.FEATURES``."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

from daemon import registers as rm
from daemon.drivers import serial as ser
from daemon.drivers.featurelog import vector_line
from daemon.drivers.http.page import PAGE_HTML, TABLE_FEATURES
from daemon.drivers.http.server import STATUS_EXTRA_FEATURES
from daemon.features import (
    FEATURE_FIELDS,
    FEATURES,
    SERVO_FIELDS,
    FeatureVector,
    StatusFlags,
    TargetFeatures,
    TargetStatus,
    target_publishable,
)
from daemon.tracker.moments import ShapeFeatures

ROOT = Path(__file__).resolve().parent.parent
#: TargetFeatures' fields that are not features (identity, state and diagnostics)
NOT_FEATURES = ("target_id", "status", "valid", "iterations", "quality", "stop", "reason",
                "contour_px")


def _target(valid: bool = True) -> TargetFeatures:
    # a distinct value per feature, so a consumer that mixes two up is caught
    values = {f.name: 10.0 + i for i, f in enumerate(FEATURES)}
    return TargetFeatures(0, TargetStatus.TRACKING, valid, iterations=3, **values)


def _fv(*targets: TargetFeatures) -> FeatureVector:
    return FeatureVector(seq=5, heartbeat=6, t_capture_s=1.0, t_publish_s=1.01, wall_time_s=2.0,
                         flags=StatusFlags.RUNNING | StatusFlags.FEATURES_VALID, targets=targets)


def test_the_list_is_the_dataclass_fields() -> None:
    names = [f.name for f in dataclasses.fields(TargetFeatures) if f.name not in NOT_FEATURES]
    assert list(FEATURE_FIELDS) == names
    assert set(SERVO_FIELDS) <= set(FEATURE_FIELDS)
    assert all(f.unit is not None and f.description and f.label for f in FEATURES)


def test_feature_log_and_api_features_keys_are_the_list() -> None:
    rec = json.loads(vector_line(_fv(_target())))
    t = rec["targets"][0]
    assert list(t) == ["target_id", "status", "valid", *FEATURE_FIELDS, "iterations", "quality",
                       "stop", "reason"]
    assert [t[n] for n in FEATURE_FIELDS] == [10.0 + i for i in range(len(FEATURES))]


def test_register_map_lays_out_the_list() -> None:
    for n in range(rm.MAX_TARGETS):
        per_target = [f for f in rm.FIELDS if f.target == n and f.table == rm.Table.INPUT
                      and f.type == rm.RegType.FLOAT32 and not f.name.startswith(f"t{n}_e_")]
        assert [f.name for f in per_target] == [f"t{n}_{x.name}" for x in FEATURES]
        assert [(f.unit, f.description) for f in per_target] == [
            (x.unit, x.description) for x in FEATURES]
        errors = [f.name for f in rm.FIELDS if f.name.startswith(f"t{n}_e_")]
        assert errors == [f"t{n}_e_{s}" for s in SERVO_FIELDS]
    regs = rm.encode_read_block(rm.Context(_fv(_target()), {}, "ABCD"))
    got = rm.decode_block(regs, 0)
    assert [got[f"t0_{x.name}"] for x in FEATURES] == [10.0 + i for i in range(len(FEATURES))]


def test_telegram_records_carry_the_list_in_order() -> None:
    tg = ser.decode_binary(ser.encode_binary(ser.telegram_from(_fv(_target()))))
    assert tg.targets[0].values == tuple(10.0 + i for i in range(len(FEATURES)))
    assert len(tg.targets[0].errors) == len(SERVO_FIELDS)
    doc = (ROOT / "docs" / "serial.md").read_text()
    assert f"| {len(FEATURES)} x float32 | {', '.join(FEATURE_FIELDS)} |" in doc
    assert f"errors e = s - s*: {', '.join(SERVO_FIELDS)} (" in doc


def test_status_page_table_and_api_status_derive_from_the_list() -> None:
    mm = [f for f in FEATURES if f.frame == "mm"]
    assert [f for _key, f in TABLE_FEATURES] == mm
    rows = json.loads(re.search(r"const ROWS = (\[.*?\]);\n", PAGE_HTML, re.S).group(1))
    keys = [r[1] for r in rows]
    assert keys == ["status", *(k for k, _f in TABLE_FEATURES), "centre_px", "iterations",
                    "quality"]
    assert [r[0] for r in rows[1 : 1 + len(mm)]] == [f.label for f in mm]
    assert set(STATUS_EXTRA_FEATURES) <= set(FEATURE_FIELDS)


def test_tracking_takes_every_feature_from_the_tracker_shape() -> None:
    shape_attrs = {f.name for f in dataclasses.fields(ShapeFeatures)}
    assert all(f.shape in shape_attrs for f in FEATURES)
    assert {f.frame for f in FEATURES} == {"px", "mm"}


def test_publishable_needs_a_valid_frame_a_valid_target_and_finite_values() -> None:
    good = _target()
    assert target_publishable(_fv(good), good)
    assert not target_publishable(_fv(good), _target(valid=False))
    assert not target_publishable(None, good)
    stale = dataclasses.replace(_fv(good), flags=StatusFlags.RUNNING)
    assert not target_publishable(stale, good)
    for name in FEATURE_FIELDS:
        for bad in (float("nan"), float("inf"), 1e39):
            t = dataclasses.replace(good, **{name: bad})
            assert not target_publishable(_fv(t), t), (name, bad)


def test_the_serial_output_does_not_need_the_modbus_map() -> None:
    """The fail-safe rule is the feature contract's, not the register map's."""
    code = ("import sys, daemon.drivers.serial; "
            "sys.exit(sorted(m for m in sys.modules if m.startswith('daemon.registers')) or None)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr


def test_theta_is_documented_and_undefined_for_a_round_target() -> None:
    from daemon.features import ANGLE_MIN_AXIS_RATIO, BY_NAME, angle_defined

    for name in ("theta_deg", "theta_mm_deg"):
        desc = BY_NAME[name].description
        assert "(-90, 90]" in desc and "ANGLE_UNDEFINED" in desc and "1.1" in desc
    assert ANGLE_MIN_AXIS_RATIO == 1.1
    t = _target()
    ellipse = dataclasses.replace(t, semi_major_px=30.0, semi_minor_px=20.0,
                                  semi_major_mm=3.0, semi_minor_mm=2.0)
    assert angle_defined(ellipse)
    circle = dataclasses.replace(ellipse, semi_minor_px=29.0, semi_minor_mm=2.9)
    assert not angle_defined(circle)
    assert not angle_defined(dataclasses.replace(t, **{f: 0.0 for f in FEATURE_FIELDS}))
