"""The register map as data: layout rules, the codec (against pymodbus's own), fail-safe
encoding, and the generated outputs (CLI table, --json, docs/registers.md)."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from pymodbus.client import ModbusTcpClient
from test_modbus_peers import IDENTITY, expected_values, truth_fv

from daemon import registermap
from daemon import registers as rm
from daemon.config import Settings, settings_checksum
from daemon.features import FEATURE_FIELDS, SERVO_FIELDS, StatusFlags

ROOT = Path(__file__).resolve().parent.parent
DT = ModbusTcpClient.DATATYPE


def _ctx(fv, word_order="ABCD"):
    return rm.Context(fv, IDENTITY, word_order)


def test_no_field_overlaps_another_and_blocks_fit_reads() -> None:
    for table in rm.Table:
        used: dict[int, str] = {}
        for f in (f for f in rm.FIELDS if f.table == table):
            for a in range(f.address, f.end):
                assert a not in used, f"{f.name} overlaps {used[a]} at {table} {a}"
                used[a] = f.name
    for f in rm.READ_FIELDS:
        assert f.end <= rm.READ_BLOCK_COUNT, f.name
    # the documented reads: status + targets 0..1 in one request, targets 2..3 in another,
    # the whole integer block (status, handshake, every target) in a third
    assert rm.TARGET_BASE + 2 * rm.TARGET_STRIDE - rm.STATUS_BASE <= rm.MAX_READ_COUNT
    assert rm.INT_STATUS_BASE - (rm.TARGET_BASE + 2 * rm.TARGET_STRIDE) <= rm.MAX_READ_COUNT
    assert rm.READ_BLOCK_COUNT - rm.INT_STATUS_BASE <= rm.MAX_READ_COUNT
    # the writable runs never touch the mirror
    assert all(lo >= rm.READ_BLOCK_COUNT for lo, _ in rm.holding_ranges())


def test_map_has_what_the_issue_lists() -> None:
    names = set(rm.BY_NAME)
    for n in ("product", "version_major", "map_version", "config_checksum", "status_flags",
              "error_code", "heartbeat", "frame_seq", "capture_time_ms", "proc_ms",
              "latency_ms", "dropped_frames", "deadline_misses", "cmd_code", "cmd_x_px",
              "cmd_y_px", "cmd_profile"):
        assert n in names, n
    for t in range(rm.MAX_TARGETS):
        for f in (*FEATURE_FIELDS, "iterations", "quality"):
            assert f"t{t}_{f}" in names
        for f in SERVO_FIELDS:
            assert f"t{t}_e_{f}" in names and f"t{t}_desired_{f}" in names
    bits = rm.BY_NAME["status_flags"].bits
    assert {bits[f.bit_length() - 1].split(":")[0] for f in StatusFlags} == {
        f.name for f in StatusFlags}


@pytest.mark.parametrize("word_order,pymodbus_order", [("ABCD", "big"), ("CDAB", "little")])
def test_encoding_agrees_with_pymodbus_codec(word_order: str, pymodbus_order: str) -> None:
    fv = truth_fv(1234567, heartbeat=70000)
    regs = rm.encode_read_block(_ctx(fv, word_order))

    def conv(name, dt):
        f = rm.BY_NAME[name]
        return ModbusTcpClient.convert_from_registers(regs[f.address:f.end], dt,
                                                      word_order=pymodbus_order)

    assert conv("float_check", DT.FLOAT32) == rm.FLOAT_CHECK_VALUE
    assert conv("frame_seq", DT.UINT32) == 1234567
    assert conv("config_checksum", DT.UINT32) == IDENTITY["config_checksum"]
    assert conv("t2_cx_px", DT.FLOAT32) == pytest.approx(expected_values(1234567, 2)[1])
    assert ModbusTcpClient.convert_from_registers(regs[0:6], DT.STRING) .rstrip("\0") == (
        "sonotrack")
    assert regs[rm.BY_NAME["heartbeat"].address] == 70000 - 65536  # 16-bit wrap
    assert regs[rm.BY_NAME["word_order"].address] == (1 if word_order == "CDAB" else 0)
    if word_order == "ABCD":
        assert regs[14:16] == [0x449A, 0x5000]
    else:
        assert regs[14:16] == [0x5000, 0x449A]


def test_decode_is_the_inverse_and_seq_wraps_at_32_bits() -> None:
    fv = truth_fv(2**32 + 5)
    for wo in ("ABCD", "CDAB"):
        d = rm.decode_block(rm.encode_read_block(_ctx(fv, wo)), 0, word_order=wo)
        assert d["frame_seq"] == 5 and d["t3_frame_seq"] == 5
        for n in range(4):
            got = tuple(d[f"t{n}_{f}"] for f in FEATURE_FIELDS)
            assert got == expected_values(2**32 + 5, n)
            assert d[f"t{n}_flags"] & rm.TARGET_FLAG_VALID
        assert d["targets_valid"] == 4
        assert d["profile_index"] == IDENTITY["profiles"].index("default")
        assert d["version_minor"] == 1


def test_invalid_frame_clears_valid_bits_and_zeroes_values_in_the_same_block() -> None:
    fv = truth_fv(10, valid=False)
    d = rm.decode_block(rm.encode_read_block(_ctx(fv)), 0)
    assert not d["status_flags"] & StatusFlags.FEATURES_VALID
    assert d["frame_seq"] == 10 and d["heartbeat"] == 10  # counters still move
    for n in range(4):
        assert d[f"t{n}_flags"] & rm.TARGET_FLAG_VALID == 0
        assert all(d[f"t{n}_{f}"] == 0.0 for f in FEATURE_FIELDS)
        assert all(d[f"t{n}_e_{f}"] == 0.0 for f in SERVO_FIELDS)
        assert d[f"t{n}_iterations"] == 0
        assert d[f"t{n}_quality"] == 0
    assert d["targets_valid"] == 0


def test_one_invalid_target_is_zeroed_while_the_others_stay() -> None:
    fv = truth_fv(11, invalid_slots=(1,))
    d = rm.decode_block(rm.encode_read_block(_ctx(fv)), 0)
    assert d["t1_flags"] & rm.TARGET_FLAG_VALID == 0
    assert all(d[f"t1_{f}"] == 0.0 for f in FEATURE_FIELDS)
    assert d["t1_state"] == rm.TARGET_STATE_CODES["lost"]
    assert d["t0_flags"] & rm.TARGET_FLAG_VALID and d["t0_cx_px"] != 0.0
    assert d["targets_valid"] == 3


def test_non_finite_feature_makes_the_target_invalid() -> None:
    import dataclasses

    fv = truth_fv(12, n_targets=1)
    bad = dataclasses.replace(fv.targets[0], cx_mm=math.nan)
    fv = dataclasses.replace(fv, targets=(bad,))
    d = rm.decode_block(rm.encode_read_block(_ctx(fv)), 0)
    assert d["t0_flags"] & rm.TARGET_FLAG_VALID == 0 and d["t0_cx_px"] == 0.0


def test_errors_are_s_minus_desired_and_flag_desired_set() -> None:
    fv = truth_fv(13, n_targets=1, desired={0: {"cx_mm": 30.0, "theta_mm_deg": 85.0}})
    d = rm.decode_block(rm.encode_read_block(_ctx(fv)), 0)
    t = fv.targets[0]
    assert d["t0_e_cx_mm"] == pytest.approx(t.cx_mm - 30.0, abs=1e-4)
    assert d["t0_e_area_mm2"] == 0.0  # no s* for area
    e_theta = (t.theta_mm_deg - 85.0 + 90.0) % 180.0 - 90.0
    assert d["t0_e_theta_mm_deg"] == pytest.approx(e_theta, abs=1e-4)
    assert d["t0_flags"] & rm.TARGET_FLAG_DESIRED_SET


def test_targets_land_in_their_slot_and_unknown_ids_are_left_out() -> None:
    import dataclasses

    fv = truth_fv(14, n_targets=1)
    moved = dataclasses.replace(fv.targets[0], target_id=2)
    far = dataclasses.replace(fv.targets[0], target_id=7)
    d = rm.decode_block(rm.encode_read_block(_ctx(dataclasses.replace(
        fv, targets=(moved, far)))), 0)
    assert d["t0_flags"] == 0 and d["t0_state"] == 0
    assert d["t2_cx_px"] == pytest.approx(fv.targets[0].cx_px, rel=1e-6)
    assert d["targets_valid"] == 1


def test_identity_from_settings() -> None:
    s = Settings()
    ident = rm.identity_from_settings(s)
    assert ident["config_checksum"] == settings_checksum(s)
    assert ident["map_version"] == rm.MAP_VERSION and ident["profiles"] == ["default"]


def test_value_ranges_refuse_nan_and_out_of_range() -> None:
    f = rm.BY_NAME["cmd_theta_deg"]
    assert rm.value_in_range(f, 45.0) and not rm.value_in_range(f, 181.0)
    assert not rm.value_in_range(f, math.nan)
    assert not rm.value_in_range(rm.BY_NAME["cmd_code"], 99)


def test_docs_registers_md_is_generated_from_the_table() -> None:
    doc = ROOT / "docs" / "registers.md"
    assert doc.exists(), "docs/registers.md missing: python -m daemon.registermap --markdown"
    assert doc.read_text() == registermap.as_markdown(), (
        "docs/registers.md is out of date: run "
        "`python -m daemon.registermap --markdown > docs/registers.md`")
    for f in rm.FIELDS:
        if f.target in (None, 0):
            assert f"`{f.name}`" in doc.read_text(), f.name


def test_cli_json_lists_every_field_with_its_keys() -> None:
    r = subprocess.run([sys.executable, "-m", "daemon", "registers", "--json"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert data["map_version"] == rm.MAP_VERSION
    by_name = {f["name"]: f for f in data["fields"]}
    assert set(by_name) == set(rm.BY_NAME)
    for f in data["fields"]:
        assert {"name", "table", "address", "count", "type", "unit", "description"} <= set(f)
        assert f["table"] in ("input", "holding")
    assert by_name["t1_cx_mm"]["address"] == rm.TARGET_BASE + rm.TARGET_STRIDE + 6 + 2 * 8
    assert by_name["cmd_code"]["table"] == "holding" and by_name["cmd_code"]["access"] == (
        "read-write")


def test_cli_table_shows_addresses_and_names() -> None:
    r = subprocess.run([sys.executable, "-m", "daemon", "registers"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    row = next(line for line in lines if " heartbeat " in line)
    assert row.split()[1] == str(rm.BY_NAME["heartbeat"].address)
    assert sum(1 for line in lines if line.startswith(("input", "holding"))) == len(rm.FIELDS)


def test_quality_is_published_in_thousandths_and_zero_when_not_valid() -> None:
    fv = truth_fv(12, invalid_slots=(1,))
    fv = dataclasses.replace(fv, targets=tuple(
        dataclasses.replace(t, quality=q)
        for t, q in zip(fv.targets, (0.7346, 0.9, 1.7, float("nan")), strict=False)))
    d = rm.decode_block(rm.encode_read_block(_ctx(fv)), 0)
    assert rm.BY_NAME["t0_quality"].address == rm.BY_NAME["t0_iterations"].address + 1
    assert d["t0_quality"] == 735  # rounded to the nearest thousandth
    assert d["t1_quality"] == 0  # not valid: 0 like every other value of the target
    assert d["t2_quality"] == 1000  # clipped to 0..1
    assert d["t3_quality"] == 0  # not finite: 0

