"""The servo command on the outputs, without a daemon: the register blocks (floats, scaled
integers, the VALID bit, expiry), the bit map, the commands that switch it (Modbus, page,
control), the metrics at the scrape and the overlay's gauge."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
from conftest import wait_until

from daemon import commands as cmds
from daemon import registers as rm
from daemon.config import ServoConfig, settings_from_dict
from daemon.control import Control
from daemon.drivers.http import overlay
from daemon.drivers.http.metrics import Metrics
from daemon.features import FeatureVector, StatusFlags, TargetFeatures, TargetStatus
from daemon.outputs import Fanout
from daemon.registers import bits
from daemon.servo import ServoCommand, ServoLaw

pytestmark = pytest.mark.unit

A = rm.BY_NAME
VALID = StatusFlags.RUNNING | StatusFlags.SOURCE_OK | StatusFlags.FEATURES_VALID


def servo_fv(v=(1.25, -2.5, 3.75), *, fv_expiry_s: float = 10.0, servo_expiry_s: float = 5.0,
             valid: bool = True, limited: bool = False, t_s: float = 1.0) -> FeatureVector:
    """A vector captured at ``t_s`` with a command; expiries relative to the capture."""
    cmd = ServoCommand(valid=valid, vx_mm_s=v[0], vy_mm_s=v[1], wz_deg_s=v[2], t_s=t_s,
                       t_expiry_s=t_s + servo_expiry_s, active=True, limited=limited,
                       reason="" if valid else "target 0 not valid")
    t = TargetFeatures(0, TargetStatus.TRACKING, True, cx_px=250.0, cy_px=180.0,
                       semi_major_px=10.0, semi_minor_px=6.0, cx_mm=20.0, cy_mm=25.0)
    return FeatureVector(seq=7, heartbeat=7, t_capture_s=t_s, t_publish_s=t_s, wall_time_s=0.0,
                         flags=VALID | StatusFlags.SERVO_ACTIVE, t_expiry_s=t_s + fv_expiry_s,
                         targets=(t,), servo=cmd)


def block(fv: FeatureVector | None, now_s: float = 0.0) -> dict:
    regs = rm.encode_read_block(rm.Context(fv, {}, "ABCD", now_s=now_s))
    return rm.decode_block(regs, 0)


def test_a_valid_command_is_in_both_blocks_with_its_bits() -> None:
    d = block(servo_fv(limited=True))
    assert d["servo_flags"] == rm.SERVO_FLAG_VALID | rm.SERVO_FLAG_ACTIVE | rm.SERVO_FLAG_LIMITED
    assert d["int_servo_flags"] == d["servo_flags"]
    assert (d["servo_vx_mm_s"], d["servo_vy_mm_s"], d["servo_wz_deg_s"]) == (1.25, -2.5, 3.75)
    assert (d["int_servo_vx_mm_s"], d["int_servo_vy_mm_s"], d["int_servo_wz_deg_s"]) == (
        125, -250, 375)
    assert d["servo_frame_seq"] == 7
    # the integer scale comes from the unit, as the features' do
    assert A["int_servo_vx_mm_s"].scale == rm.INT_SCALES["mm/s"].scale == 0.01
    assert A["servo_wz_deg_s"].unit == "deg/s" and A["int_servo_wz_deg_s"].unit == "0.01 deg/s"
    # the integer servo block lies inside the one-read integer block
    for name in ("int_servo_flags", "int_servo_wz_deg_s"):
        assert rm.INT_STATUS_BASE <= A[name].address < rm.INT_BLOCK_END


@pytest.mark.parametrize("why", ["command not valid", "frame not valid", "disabled",
                                 "command expired", "frame expired", "not finite"])
def test_zero_and_not_valid_whenever_the_command_may_not_be_used(why: str) -> None:
    fv, now = servo_fv(), 0.0
    if why == "command not valid":
        fv = servo_fv(valid=False)
    elif why == "frame not valid":
        fv = dataclasses.replace(fv, flags=VALID & ~StatusFlags.FEATURES_VALID)
    elif why == "disabled":
        fv = dataclasses.replace(fv, servo=None, flags=VALID)
    elif why == "command expired":
        now = 1.0 + 5.0  # the command's own expiry, before the frame's
    elif why == "frame expired":
        fv = fv.live(1.0 + 10.0)
    else:
        fv = servo_fv((math.nan, 1.0, 1.0))
    d = block(fv, now)
    assert not d["servo_flags"] & rm.SERVO_FLAG_VALID and not d["int_servo_flags"] & 1
    assert d["servo_vx_mm_s"] == d["servo_vy_mm_s"] == d["servo_wz_deg_s"] == 0.0
    assert d["int_servo_vx_mm_s"] == d["int_servo_vy_mm_s"] == d["int_servo_wz_deg_s"] == 0
    # ACTIVE says the law is enabled, valid or not
    assert bool(d["servo_flags"] & rm.SERVO_FLAG_ACTIVE) == (why != "disabled")


def test_just_before_the_expiry_it_is_still_valid() -> None:
    d = block(servo_fv(), 1.0 + 5.0 - 1e-6)
    assert d["servo_flags"] & rm.SERVO_FLAG_VALID and d["servo_vx_mm_s"] == 1.25


def test_a_velocity_too_large_for_int16_is_overrange_there_only() -> None:
    d = block(servo_fv((400.0, 0.0, 0.0)))
    assert d["servo_flags"] & rm.SERVO_FLAG_VALID and d["servo_vx_mm_s"] == 400.0
    assert d["int_servo_flags"] & rm.SERVO_FLAG_OVERRANGE
    assert not d["int_servo_flags"] & rm.SERVO_FLAG_VALID and d["int_servo_vx_mm_s"] == 0


def test_the_vector_takes_its_command_back_at_the_commands_own_expiry() -> None:
    fv = servo_fv()
    assert fv.takeback_s() == 6.0  # the command's expiry comes first
    early = fv.live(5.9)
    assert early is fv
    late = fv.live(6.0)
    assert late.valid and not late.servo.valid and late.servo.velocity == (0.0, 0.0, 0.0)
    assert late.takeback_s() == 11.0  # then the frame's
    gone = fv.live(11.0)
    assert not gone.valid and not gone.servo.valid
    assert gone.flags & StatusFlags.SERVO_ACTIVE  # the mode stays as the loop said it
    assert fv.as_expired().servo.velocity == (0.0, 0.0, 0.0)
    assert fv.live(6.0).to_json_dict()["servo"]["valid"] is False


def test_discrete_inputs_mirror_servo_active_and_valid() -> None:
    names = {d.name: d.address for d in bits.DISCRETE_INPUTS}
    assert names["SERVO_VALID"] == bits.DI_SERVO_VALID
    active = StatusFlags.SERVO_ACTIVE.bit_length() - 1
    assert names["SERVO_ACTIVE"] == bits.DI_STATUS_BASE + active
    for fv, now, want in ((servo_fv(), 0.0, True), (servo_fv(), 6.0, False)):
        di = bits.discrete_inputs(rm.encode_read_block(rm.Context(fv, {}, "ABCD", now_s=now)))
        assert di[bits.DI_SERVO_VALID] is want and di[names["SERVO_ACTIVE"]] is True


def test_modbus_commands_and_coils_switch_the_servo() -> None:
    stored = {f.address + i: r for f in rm.WRITE_FIELDS
              for i, r in enumerate(rm.encode_value(f, f.initial))}
    for code, on in ((rm.Command.SERVO_ENABLE, True), (rm.Command.SERVO_DISABLE, False)):
        d = rm.decide_write(16, 1000, [int(code)] + [0] * 12 + [41], stored.__getitem__)
        assert d.refusal is None and d.command == cmds.SetServo(on) and d.command_code == code
        assert d.command_id == 41
    coils = {c.name: c for c in bits.COILS}
    for name, on in (("SERVO_ENABLE", True), ("SERVO_DISABLE", False)):
        d = bits.decide_coil_write(coils[name].address, [1])
        assert d.command == cmds.SetServo(on) and d.command_code == coils[name].code


class _Pipeline:
    targets: list[int] = []
    profile = "default"


def test_control_switches_the_law_and_reports_the_outcome() -> None:
    s = settings_from_dict({}, "test")
    control = Control(s, _Pipeline(), Fanout([]))
    got: list[cmds.Outcome] = []
    control.commands.submit(cmds.SetServo(True), got.append)
    control.handle(None)
    assert got == [cmds.Outcome(False, cmds.Failure.UNAVAILABLE, "no servo law in this daemon")]
    law = ServoLaw(ServoConfig())
    control.servo = law
    for on in (True, True, False):
        control.commands.submit(cmds.SetServo(on), got.append)
        control.handle(None)
        assert law.enabled is on and got[-1] == cmds.DONE


def _sample(text: str, name: str, labels: str = "") -> float:
    want = f"{name}{{{labels}}} " if labels else f"{name} "
    return float(next(ln for ln in text.splitlines() if ln.startswith(want)).split()[-1])


def test_metrics_carry_the_command_and_apply_its_expiry_at_the_scrape() -> None:
    m = Metrics()
    now = time.monotonic()
    fv = servo_fv(t_s=now, servo_expiry_s=1.0, fv_expiry_s=60.0)
    m.observe(fv)
    text = m.render().decode()
    assert _sample(text, "sonotrack_servo_valid") == 1.0
    assert _sample(text, "sonotrack_servo_velocity_mm_per_second", 'axis="vy"') == -2.5
    assert _sample(text, "sonotrack_servo_turn_rate_deg_per_second") == 3.75
    # nothing observed since: the command's own expiry (the frame's is later) is applied
    # by a later scrape alone, waited for with a bound instead of paced on the clock
    wait_until(lambda: _sample(m.render().decode(), "sonotrack_servo_valid") == 0.0, 10.0,
               0.01, "the command's expiry at the scrape")
    assert time.monotonic() >= now + 1.0
    text = m.render().decode()
    assert _sample(text, "sonotrack_servo_valid") == 0.0
    assert _sample(text, "sonotrack_servo_velocity_mm_per_second", 'axis="vy"') == 0.0
    assert _sample(text, "sonotrack_status_flag", 'flag="FEATURES_VALID"') == 1.0
    assert _sample(text, "sonotrack_status_flag", 'flag="SERVO_ACTIVE"') == 1.0


def _cyan(img: np.ndarray) -> int:
    b, g, r = img[..., 0].astype(int), img[..., 1].astype(int), img[..., 2].astype(int)
    return int(np.count_nonzero((b > 200) & (g > 200) & (r < 80)))


def test_the_overlay_draws_the_commanded_velocity_as_arrows() -> None:
    image = np.full((240, 320), 60, np.uint8)
    box = overlay.SERVO_BOX_PX
    right = overlay.draw_overlay(image, servo_fv((10.0, 0.0, 0.0)), 25.0)
    down = overlay.draw_overlay(image, servo_fv((0.0, 10.0, 0.0)), 25.0)
    c = box // 2
    # the arrow points along the probe's x (right) or y (down) from the gauge's centre
    assert _cyan(right[c - 3:c + 4, c + 10:box - 10]) > 20
    assert _cyan(right[c + 10:box - 10, c - 3:c + 4]) == 0
    assert _cyan(down[c + 10:box - 10, c - 3:c + 4]) > 20
    turning = overlay.draw_overlay(image, servo_fv((0.0, 0.0, 10.0)), 25.0)
    assert _cyan(turning[:box, :box]) > _cyan(overlay.draw_overlay(
        image, servo_fv((0.0, 0.0, 0.0)), 25.0)[:box, :box])
    # expired or not valid: no arrow; disabled: no gauge at all
    stale = overlay.draw_overlay(image, servo_fv((10.0, 0.0, 0.0)).live(1.0 + 5.0), 25.0)
    assert _cyan(stale[:box, :box]) == 0
    off = dataclasses.replace(servo_fv(), servo=None, flags=VALID)
    assert (overlay.draw_overlay(image, off, 25.0)[:box, :box] == 60).all()


def test_the_feature_log_line_carries_the_command() -> None:
    import json

    from daemon.drivers.featurelog import vector_line

    line = json.loads(vector_line(servo_fv()))
    assert line["servo"]["valid"] is True and line["servo"]["active"] is True
    assert (line["servo"]["vx_mm_s"], line["servo"]["wz_deg_s"]) == (1.25, 3.75)
    assert "SERVO_ACTIVE" in line["flag_names"]
    assert json.loads(vector_line(servo_fv().live(6.0)))["servo"]["vx_mm_s"] == 0.0


def test_the_page_api_builds_the_servo_command() -> None:
    from daemon.drivers.http import HttpConfig, StatusServer
    from daemon.drivers.http.guard import RequestError

    srv = StatusServer(HttpConfig(port=0))
    assert srv.command_for("/api/servo", {"action": "enable"}) == cmds.SetServo(True)
    assert srv.command_for("/api/servo", {"action": "disable"}) == cmds.SetServo(False)
    for body in ({"action": "on"}, {}, {"action": "enable", "gain": 2}):
        with pytest.raises(RequestError):
            srv.command_for("/api/servo", body)
