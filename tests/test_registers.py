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
    assert rm.INT_BLOCK_END - rm.INT_STATUS_BASE <= rm.MAX_READ_COUNT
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



# --------------------------------------------------------------------------- the integer block
INT_FEATURES = (*FEATURE_FIELDS, *(f"e_{s}" for s in SERVO_FIELDS))


def _floats_and_ints(d: dict, n: int) -> list[tuple[str, float, int, rm.Field]]:
    out = []
    for name in INT_FEATURES:
        f = rm.BY_NAME[f"int_t{n}_{name}"]
        out.append((name, d[f"t{n}_{name}"], d[f"int_t{n}_{name}"], f))
    return out


def test_every_feature_and_error_has_an_integer_register_scaled_by_its_unit() -> None:
    from daemon.features import BY_NAME as FEAT

    for n in range(rm.MAX_TARGETS):
        for name in INT_FEATURES:
            f = rm.BY_NAME[f"int_t{n}_{name}"]
            unit = FEAT[name.removeprefix("e_")].unit
            assert (f.type, f.scale, f.unit) == (rm.INT_SCALES[unit].type,
                                                  rm.INT_SCALES[unit].scale,
                                                  rm.INT_SCALES[unit].unit), f.name
            assert f.type in (rm.RegType.INT16, rm.RegType.INT32)
            assert rm.INT_TARGET_BASE + n * rm.INT_TARGET_STRIDE <= f.address
            assert f.end <= rm.INT_TARGET_BASE + (n + 1) * rm.INT_TARGET_STRIDE
    # the documented scales
    assert rm.INT_SCALES["mm"].scale == 0.01 and rm.INT_SCALES["deg"].scale == 0.01
    assert rm.INT_SCALES["mm2"].type == rm.RegType.INT32


@pytest.mark.parametrize("word_order,pymodbus_order", [("ABCD", "big"), ("CDAB", "little")])
def test_integer_block_is_the_floats_rounded_to_their_scale(word_order: str,
                                                             pymodbus_order: str) -> None:
    from test_modbus_peers import truth_target

    t1 = truth_target(4242, 1)
    fv = truth_fv(4242, desired={1: {"cx_mm": t1.cx_mm + 5.0, "theta_mm_deg": t1.theta_mm_deg
                                     - 60.0, "area_mm2": 5.0}})
    regs = rm.encode_read_block(_ctx(fv, word_order))
    d = rm.decode_block(regs, 0, word_order=word_order)
    for n in range(4):
        assert d[f"int_t{n}_flags"] & rm.TARGET_FLAG_VALID
        assert d[f"int_t{n}_frame_seq"] == 4242
        assert d[f"int_t{n}_state"] == d[f"t{n}_state"]
        assert d[f"int_t{n}_quality"] == d[f"t{n}_quality"]
        for name, x, raw, f in _floats_and_ints(d, n):
            assert abs(raw * f.scale - x) <= f.scale / 2 + 1e-9 * abs(x), (n, name, raw, x)
            # pymodbus's own codec reads the same signed integer
            dt = DT.INT16 if f.type == rm.RegType.INT16 else DT.INT32
            assert ModbusTcpClient.convert_from_registers(
                regs[f.address:f.end], dt, word_order=pymodbus_order) == raw
    assert d["int_t1_e_cx_mm"] < 0 < d["int_t1_e_theta_mm_deg"]  # signed values
    assert d["int_t1_flags"] & rm.TARGET_FLAG_DESIRED_SET
    for name in ("status_flags", "error_code", "heartbeat", "targets_valid", "profile_index"):
        assert d[f"int_{name}"] == d[name]
    assert d["int_frame_seq"] == 4242
    assert d["int_proc_ms"] == round(fv.proc_ms * 10) and d["int_latency_ms"] == round(
        fv.latency_ms * 10)


@pytest.mark.parametrize("how", ["not valid", "expired", "one target lost"])
def test_integer_block_follows_the_float_blocks_valid_rule(how: str) -> None:
    fv = truth_fv(20)
    if how == "not valid":
        fv = truth_fv(20, valid=False)
    elif how == "expired":
        fv = fv.as_expired()
    else:
        fv = truth_fv(20, invalid_slots=(2,))
    d = rm.decode_block(rm.encode_read_block(_ctx(fv)), 0)
    for n in range(4):
        valid = bool(d[f"t{n}_flags"] & rm.TARGET_FLAG_VALID)
        assert bool(d[f"int_t{n}_flags"] & rm.TARGET_FLAG_VALID) == valid
        assert valid == (how == "one target lost" and n != 2)
        if not valid:
            assert all(d[f"int_t{n}_{name}"] == 0 for name in INT_FEATURES)
            assert d[f"int_t{n}_quality"] == 0
            assert d[f"int_t{n}_flags"] & ~rm.TARGET_FLAG_DESIRED_SET == 0


def test_a_value_out_of_integer_range_clears_that_targets_integer_valid_only() -> None:
    fv = truth_fv(30, n_targets=2)
    big = dataclasses.replace(fv.targets[1], cy_mm=400.0)  # beyond 327.67 mm
    fv = dataclasses.replace(fv, targets=(fv.targets[0], big))
    d = rm.decode_block(rm.encode_read_block(_ctx(fv)), 0)
    assert d["t1_flags"] & rm.TARGET_FLAG_VALID and d["t1_cy_mm"] == pytest.approx(400.0)
    assert d["int_t1_flags"] & rm.TARGET_FLAG_VALID == 0
    assert d["int_t1_flags"] & rm.TARGET_FLAG_OVERRANGE
    assert all(d[f"int_t1_{name}"] == 0 for name in INT_FEATURES)
    assert d["int_t0_flags"] & rm.TARGET_FLAG_VALID
    assert not d["int_t0_flags"] & rm.TARGET_FLAG_OVERRANGE
    assert not d["t1_flags"] & rm.TARGET_FLAG_OVERRANGE  # a bit of the integer block only
    assert rm.scale_to_int(327.67, rm.INT_SCALES["mm"]) == 32767
    assert rm.scale_to_int(327.68, rm.INT_SCALES["mm"]) is None
    assert rm.scale_to_int(-327.68, rm.INT_SCALES["mm"]) == -32768
    assert rm.scale_to_int(math.nan, rm.INT_SCALES["mm"]) is None


@pytest.mark.parametrize(("axes_px", "axes_mm", "undefined"), [
    ((10.0, 9.5), (1.0, 0.95), True),  # ratio 1.05: round
    ((11.0, 10.0), (1.1, 1.0), False),  # exactly 1.1: defined
    ((20.0, 10.0), (2.0, 1.9), True),  # round in mm (anisotropic pixels)
    ((20.0, 10.0), (2.0, 1.0), False),
])
def test_angle_undefined_below_an_axis_ratio_of_1_1(axes_px, axes_mm, undefined) -> None:
    from daemon.features import angle_defined

    fv = truth_fv(40, n_targets=1)
    t = dataclasses.replace(fv.targets[0], semi_major_px=axes_px[0], semi_minor_px=axes_px[1],
                            semi_major_mm=axes_mm[0], semi_minor_mm=axes_mm[1])
    assert angle_defined(t) is not undefined
    for valid in (True, False):
        fv2 = dataclasses.replace(fv, targets=(dataclasses.replace(t, valid=valid),))
        d = rm.decode_block(rm.encode_read_block(_ctx(fv2)), 0)
        want = undefined and valid  # flags are cleared when not valid
        assert bool(d["t0_flags"] & rm.TARGET_FLAG_ANGLE_UNDEFINED) == want
        assert bool(d["int_t0_flags"] & rm.TARGET_FLAG_ANGLE_UNDEFINED) == want


def test_times_in_the_integer_status_saturate() -> None:
    fv = dataclasses.replace(truth_fv(1), proc_ms=7000.0, latency_ms=math.inf)
    d = rm.decode_block(rm.encode_read_block(_ctx(fv)), 0)
    assert d["int_proc_ms"] == 65535 and d["int_latency_ms"] == 0


# --------------------------------------------------------------------------- profile numbers
def test_profile_index_is_the_profiles_id() -> None:
    ident = dict(IDENTITY, profile_ids={"default": 7, "deep": 3})
    d = rm.decode_block(rm.encode_read_block(rm.Context(truth_fv(1), ident, "ABCD")), 0)
    assert d["profile_index"] == 7 == d["int_profile_index"]
    ident = dict(IDENTITY, profile_ids={"deep": 3})  # the active one has no id
    d = rm.decode_block(rm.encode_read_block(rm.Context(truth_fv(1), ident, "ABCD")), 0)
    assert d["profile_index"] == rm.NO_PROFILE
    assert rm.profile_table(ident) == {3: "deep"}
    # an identity without ids (an older daemon side): the index in the sorted names
    assert rm.profile_table(IDENTITY) == dict(enumerate(IDENTITY["profiles"]))


def _settings(toml: str):
    import tomllib

    from daemon.config import settings_from_dict

    return settings_from_dict(tomllib.loads(toml), "x.toml")


def test_profile_ids_come_from_the_config_and_stay_when_a_profile_is_added() -> None:
    two = ("[calibration]\nactive = 'depth_75mm'\n"
           "[calibration.profiles.depth_75mm]\nid = 3\n"
           "[calibration.profiles.depth_130mm]\nid = 1\n")
    s = _settings(two)
    assert rm.identity_from_settings(s)["profile_ids"] == {"depth_75mm": 3, "depth_130mm": 1}
    s = _settings(two + "[calibration.profiles.depth_100mm]\nid = 2\n")
    ids = rm.identity_from_settings(s)["profile_ids"]
    assert ids == {"depth_75mm": 3, "depth_130mm": 1, "depth_100mm": 2}
    # no ids anywhere: the sorted names, as before (map version 1)
    s = _settings("[calibration.profiles.b]\n[calibration.profiles.a]\n[calibration]\n"
                  "active = 'a'\n")
    assert rm.identity_from_settings(s)["profile_ids"] == {"a": 0, "b": 1}
    assert Settings().calibration.profile_numbers() == {"default": 0}


def test_a_duplicate_profile_id_is_refused_with_one_line() -> None:
    from daemon.errors import ConfigError

    with pytest.raises(ConfigError) as err:
        _settings("[calibration.profiles.default]\nid = 3\n[calibration.profiles.deep]\nid = 3\n")
    msg = str(err.value)
    assert "\n" not in msg
    assert msg == ("x.toml: calibration.profiles.default.id = 3: already the id of profile "
                   "'deep' (profile ids must be unique)")


def test_max_targets_beyond_the_maps_target_blocks_is_refused(tmp_path: Path) -> None:
    from daemon.errors import ConfigError

    with pytest.raises(ConfigError, match=r"tracking\.max_targets = 8: the register map has 4"):
        _settings("[tracking]\nmax_targets = 8\n")
    assert _settings(f"[tracking]\nmax_targets = {rm.MAX_TARGETS}\n")
    cfg = tmp_path / "c.toml"
    cfg.write_text("[tracking]\nmax_targets = 8\n")
    r = subprocess.run([sys.executable, "-m", "daemon", "check-config", str(cfg)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "tracking.max_targets = 8" in lines[0], r.stderr


def test_the_published_checksum_leaves_the_page_token_out():
    """The checksum is readable by anyone on the network: it changes with every setting but
    is not a hash of the secret (two tokens give the same checksum; having one counts)."""
    from daemon.config import settings_from_dict

    a = settings_from_dict({"http": {"token": "0123456789abcdef-one"}})
    b = settings_from_dict({"http": {"token": "fedcba9876543210-two"}})
    none = settings_from_dict({})
    assert settings_checksum(a) == settings_checksum(b) != settings_checksum(none)
    moved = settings_from_dict({"http": {"token": "0123456789abcdef-one", "port": 8081}})
    assert settings_checksum(moved) != settings_checksum(a)
