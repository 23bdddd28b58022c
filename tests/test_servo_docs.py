"""docs/servo.md and docs/igtl.md against the code: keys and defaults, the rows of L, the
worked example, the device names."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from daemon.config import ServoConfig
from daemon.drivers.igtl import DEVICE_PREFIX, IgtlConfig
from daemon.features import FeatureVector, StatusFlags, TargetFeatures, TargetStatus
from daemon.servo import K_RAD_PER_DEG, ServoLaw, interaction_rows

pytestmark = pytest.mark.unit

DOCS = Path(__file__).resolve().parents[1] / "docs"
SERVO = (DOCS / "servo.md").read_text()
IGTL = (DOCS / "igtl.md").read_text()


def section(text: str, title: str) -> str:
    start = text.index(f"## {title}")
    end = text.find("\n## ", start + 3)
    return text[start:end if end > 0 else None]


def key_table(text: str) -> dict[str, object]:
    """`key` | `default` rows, the default read as a TOML value."""
    out = {}
    for key, default in re.findall(r"^\| `(\w+)` \| `([^`]*)` \|", text, re.M):
        out[key] = tomllib.loads(f"v = {default}")["v"]
    return out


@pytest.mark.parametrize(("text", "model"), [
    (section(SERVO, "Configuration"), ServoConfig),
    (section(IGTL, "Configuration"), IgtlConfig),
])
def test_every_key_and_default_is_on_the_page(text: str, model) -> None:
    table = key_table(text)
    assert set(table) == set(model.model_fields)
    defaults = model().model_dump(mode="json")
    assert {k: defaults[k] for k in table} == table


def test_the_rows_of_l_are_the_codes() -> None:
    x, y = 3.0, 7.0
    terms = {"0": 0.0, "-1": -1.0, "+1": 1.0, "k y": K_RAD_PER_DEG * y,
             "-k x": -K_RAD_PER_DEG * x}
    rows = re.findall(r"^\| `(\w+)` \| (\S+) \| (\S+) \| ([^|]+) \|$",
                      section(SERVO, "Frames and signs"), re.M)
    assert [r[0] for r in rows] == ["cx_mm", "cy_mm", "theta_mm_deg", "area_mm2"]
    for name, *cells in rows:
        got = tuple(terms[c.strip()] for c in cells)
        want = (0.0, 0.0, 0.0) if name == "area_mm2" else interaction_rows(name, x, y)
        assert got == pytest.approx(want), name


def test_the_worked_example_is_what_the_law_computes() -> None:
    block = section(SERVO, "A worked example")
    shown = {label: tuple(float(v) for v in vals.split(","))
             for label, vals in re.findall(r"^V \(([^)]+)\)\s+= \(([^)]+)\)$", block, re.M)}
    free = {"max_v_mm_s": 1e3, "max_wz_deg_s": 1e3, "max_acc_mm_s2": 1e6,
            "max_alpha_deg_s2": 1e6}
    configs = {"no limits": free, "mean interaction": {**free, "interaction": "mean"},
               "saturated": {"max_acc_mm_s2": 1e6, "max_alpha_deg_s2": 1e6},
               "first, from rest": {}}
    assert set(shown) == set(configs)
    t = TargetFeatures(0, TargetStatus.TRACKING, True, cx_mm=25.0, cy_mm=30.0,
                       theta_mm_deg=35.0)
    fv = FeatureVector(seq=1, heartbeat=1, t_capture_s=5.0, t_publish_s=5.0, wall_time_s=0.0,
                       flags=StatusFlags.FEATURES_VALID, t_expiry_s=5.12, targets=(t,),
                       desired={0: {"cx_mm": 19.2, "cy_mm": 22.0, "theta_mm_deg": 15.0}})
    for label, kw in configs.items():
        cmd = ServoLaw(ServoConfig(enabled=True, **kw), 0.04).step(fv)
        assert cmd.velocity == pytest.approx(shown[label], abs=6e-4), label


def test_the_igtl_page_names_the_devices() -> None:
    for dev in ("", "/target0", "/contour0", "/servo", "/image"):
        assert f"`{DEVICE_PREFIX}{dev}`" in IGTL


def test_the_switches_and_registers_on_the_page_are_the_codes() -> None:
    from daemon import registers as rm
    from daemon.registers import bits

    block = section(SERVO, "Switching it on and off")
    rows = dict(re.findall(r"^\| Modbus (`cmd_code`|coil)[^|]*\| (\d+ \| \d+) \|$", block, re.M))
    coils = {c.name: c.address for c in bits.COILS}
    assert rows == {"`cmd_code`": f"{int(rm.Command.SERVO_ENABLE)} | "
                                  f"{int(rm.Command.SERVO_DISABLE)}",
                    "coil": f"{coils['SERVO_ENABLE']} | {coils['SERVO_DISABLE']}"}
    assert f"bit {StatusFlags.SERVO_ACTIVE.bit_length() - 1} of `status_flags`" in block
    out = section(SERVO, "Where the command goes")
    table = re.findall(r"^\| `(\w+)` \| (\d+) \| (\w+) \| ([^|]*)\|$", out, re.M)
    assert {name for name, *_ in table} == {f.name for f in rm.FIELDS if "servo" in f.group}
    for name, address, type_, unit in table:
        f = rm.BY_NAME[name]
        assert (int(address), type_, unit.strip()) == (f.address, str(f.type), f.unit), name
    assert f"Discrete input {bits.DI_SERVO_VALID} is VALID" in out
    assert f"at {rm.SERVO_BASE}..{rm.READ_BLOCK_COUNT - 1}" in out
