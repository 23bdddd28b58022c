"""The servo law (daemon.servo), pure: V = -lambda L+ e, its fail-safe zeros and its limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from daemon.config import ServoConfig, settings_from_dict
from daemon.errors import ConfigError
from daemon.features import FeatureVector, StatusFlags, TargetFeatures, TargetStatus
from daemon.servo import K_RAD_PER_DEG, ServoLaw, interaction_rows

DESIRED = {"cx_mm": 19.2, "cy_mm": 22.0, "theta_mm_deg": 15.0}
#: limits far away: the law itself, unlimited
FREE = {"max_v_mm_s": 1e3, "max_wz_deg_s": 1e3, "max_acc_mm_s2": 1e6,
        "max_alpha_deg_s2": 1e6, "deadband_mm": 0.0, "deadband_deg": 0.0}


def target(cx: float = 20.0, cy: float = 21.0, theta: float = 18.0, valid: bool = True,
           tid: int = 0) -> TargetFeatures:
    return TargetFeatures(tid, TargetStatus.TRACKING, valid, cx_mm=cx, cy_mm=cy,
                          theta_mm_deg=theta, area_mm2=40.0)


def vector(*targets: TargetFeatures, t: float = 10.0, valid: bool = True,
           desired: dict | None = None, expiry: float | None = None) -> FeatureVector:
    flags = StatusFlags.RUNNING | StatusFlags.SOURCE_OK
    if valid:
        flags |= StatusFlags.FEATURES_VALID
    return FeatureVector(seq=1, heartbeat=1, t_capture_s=t, t_publish_s=t + 0.005,
                         wall_time_s=0.0, flags=flags,
                         t_expiry_s=t + 0.12 if expiry is None else expiry,
                         targets=targets or (target(),),
                         desired={0: dict(DESIRED)} if desired is None else desired)


def law(**kw: object) -> ServoLaw:
    cfg = ServoConfig(**{"enabled": True, **FREE, **kw})
    return ServoLaw(cfg, 0.04)


def test_disabled_by_default_zero_and_not_valid() -> None:
    cmd = ServoLaw(ServoConfig()).step(vector())
    assert not cmd.valid and cmd.velocity == (0.0, 0.0, 0.0)
    assert cmd.reason == "servo disabled" and not cmd.active


@pytest.mark.parametrize(("fv", "why"), [
    (vector(valid=False), "features not valid"),
    (vector(target(valid=False)), "target 0 not valid"),
    (vector(target(tid=1)), "target 0 not valid"),
    (vector(desired={}), "no desired value"),
    (vector(expiry=10.001), "features expired"),
    (vector(target(cx=math.nan)), "not finite"),
])
def test_zero_whenever_something_is_not_valid(fv: FeatureVector, why: str) -> None:
    cmd = law().step(fv)
    assert not cmd.valid and cmd.velocity == (0.0, 0.0, 0.0)
    assert why in cmd.reason


def test_the_command_expires_on_its_own_timeout() -> None:
    cmd = law(timeout_s=0.05).step(vector(expiry=11.0))
    assert cmd.valid and cmd.t_expiry_s == pytest.approx(10.05)
    assert cmd.live(10.049).valid
    late = cmd.live(10.05)
    assert not late.valid and late.velocity == (0.0, 0.0, 0.0)


def test_one_feature_one_axis_signs() -> None:
    """Target right of s*: the probe moves right (+vx), so the target moves left."""
    cmd = law(features=["cx_mm"], axes=["vx"]).step(vector(target(cx=21.2)))
    assert cmd.vx_mm_s == pytest.approx(2.0) and cmd.vy_mm_s == 0 and cmd.wz_deg_s == 0
    cmd = law(features=["cy_mm"], axes=["vy"], gain_vy_per_s=2.0).step(vector(target(cy=20.0)))
    assert cmd.vy_mm_s == pytest.approx(-4.0)  # target shallower than wanted: probe goes up
    cmd = law(features=["theta_mm_deg"], axes=["wz"]).step(vector(target(theta=20.0)))
    assert cmd.wz_deg_s == pytest.approx(-5.0)  # turned CCW: the probe turns CCW (wz < 0)


@pytest.mark.parametrize("interaction", ["current", "mean"])
def test_three_features_solve_l_v_equals_minus_lambda_e(interaction: str) -> None:
    lw = law(interaction=interaction, gain_vx_per_s=0.7, gain_vy_per_s=0.7, gain_wz_per_s=0.7)
    t = target(cx=25.0, cy=30.0, theta=35.0)
    cmd = lw.step(vector(t))
    s = lw.to_probe({"cx_mm": 25.0, "cy_mm": 30.0, "theta_mm_deg": 35.0})
    s_star = lw.to_probe(DESIRED)
    L = np.array([interaction_rows(f, s["cx_mm"], s["cy_mm"]) for f in s])
    if interaction == "mean":
        L = 0.5 * (L + np.array([interaction_rows(f, s_star["cx_mm"], s_star["cy_mm"])
                                 for f in s]))
    e = np.array([25.0 - 19.2, 30.0 - 22.0, 20.0])
    assert L @ np.array(cmd.velocity) == pytest.approx(-0.7 * e)
    assert cmd.error == pytest.approx(tuple(e))


def test_mean_and_current_differ_off_target() -> None:
    fv = vector(target(cx=30.0, cy=35.0, theta=40.0))
    assert law().step(fv).velocity != pytest.approx(law(interaction="mean").step(fv).velocity)


def test_origin_sets_the_lever_arm_of_wz() -> None:
    """x' = -vx + k y wz: with the rotation axis at the target's depth, wz moves no x."""
    deep = law(origin_y_mm=21.0).step(vector(target(cx=19.2, cy=21.0, theta=20.0)))
    assert deep.vx_mm_s == pytest.approx(0.0, abs=1e-9)
    top = law().step(vector(target(cx=19.2, cy=21.0, theta=20.0)))
    assert top.vx_mm_s == pytest.approx(K_RAD_PER_DEG * 21.0 * top.wz_deg_s)


def test_flip_x_mirrors_vx_and_wz() -> None:
    fv = vector(target(cx=21.0, cy=24.0, theta=18.0))
    a, b = law().step(fv), law(flip_x=True, origin_x_mm=19.2).step(fv)
    assert b.vx_mm_s == pytest.approx(-a.vx_mm_s)
    assert b.vy_mm_s == pytest.approx(a.vy_mm_s)
    assert b.wz_deg_s == pytest.approx(-a.wz_deg_s)


def test_angle_error_wraps() -> None:
    cmd = law(features=["theta_mm_deg"]).step(vector(target(theta=-88.0),
                                                     desired={0: {"theta_mm_deg": 89.0}}))
    assert cmd.error == pytest.approx((3.0,))


def test_deadband() -> None:
    lw = law(deadband_mm=0.1, deadband_deg=0.3)
    cmd = lw.step(vector(target(cx=19.25, cy=22.05, theta=15.2)))
    assert cmd.valid and cmd.velocity == (0.0, 0.0, 0.0)
    cmd = lw.step(vector(target(cx=19.35, cy=22.05, theta=15.2), t=10.04))
    assert cmd.vx_mm_s != 0.0 and cmd.error[1:] == (0.0, 0.0)


def test_saturation_keeps_the_direction() -> None:
    free = law(features=["cx_mm", "cy_mm"], axes=["vx", "vy"]).step(
        vector(target(cx=49.2, cy=2.0)))
    sat = law(features=["cx_mm", "cy_mm"], axes=["vx", "vy"], max_v_mm_s=10.0).step(
        vector(target(cx=49.2, cy=2.0)))
    assert max(abs(sat.vx_mm_s), abs(sat.vy_mm_s)) == pytest.approx(10.0) and sat.limited
    assert sat.vx_mm_s / sat.vy_mm_s == pytest.approx(free.vx_mm_s / free.vy_mm_s)


def test_acceleration_limit_ramps_from_rest_and_rests_at_once() -> None:
    lw = law(features=["cx_mm"], axes=["vx"], max_acc_mm_s2=50.0)
    v = [lw.step(vector(target(cx=29.2), t=10.0 + 0.04 * k)).vx_mm_s for k in range(4)]
    assert v == pytest.approx([2.0, 4.0, 6.0, 8.0])  # 50 mm/s2 x 40 ms a frame
    lost = lw.step(vector(target(cx=29.2, valid=False), t=10.16))
    assert lost.velocity == (0.0, 0.0, 0.0)  # a stop is never ramped
    again = lw.step(vector(target(cx=29.2), t=10.20))
    assert again.vx_mm_s == pytest.approx(2.0)  # and the next start ramps from rest


def test_a_heartbeat_repeats_the_command_of_its_capture() -> None:
    lw = law()
    a = lw.step(vector(t=10.0))
    assert lw.step(vector(t=10.0)) is a


def test_two_targets_are_stacked() -> None:
    fv = vector(target(cx=20.0), target(cx=30.0, tid=1),
                desired={0: {"cx_mm": 19.0}, 1: {"cx_mm": 29.0}})
    cmd = law(targets=[0, 1], axes=["vx"]).step(fv)
    assert cmd.vx_mm_s == pytest.approx(1.0) and cmd.used == ("0:cx_mm", "1:cx_mm")
    assert not law(targets=[0, 2]).step(fv).valid


def test_config_refuses_repeats_and_unknown_features() -> None:
    with pytest.raises(ConfigError, match="servo.axes"):
        settings_from_dict({"servo": {"axes": ["vx", "vx"]}})
    with pytest.raises(ConfigError, match="servo.features"):
        settings_from_dict({"servo": {"features": ["area_mm2"]}})


def test_a_heartbeat_that_is_no_longer_valid_or_has_a_new_s_star_is_recomputed() -> None:
    lw = law()
    a = lw.step(vector(t=10.0))
    assert a.valid
    assert not lw.step(vector(t=10.0, valid=False)).valid
    moved = lw.step(vector(t=10.0, desired={0: {**DESIRED, "cx_mm": 10.0}}))
    assert moved.valid and moved.velocity != a.velocity


# --------------------------------------------------------------------------- the adaptive gain
def test_the_adaptive_gain_is_l0_at_zero_linf_far_and_has_the_slope_l0p() -> None:
    from daemon.servo import adaptive_gain

    assert adaptive_gain(0.0, 3.0, 1.0, 1.0) == pytest.approx(3.0)
    assert adaptive_gain(40.0, 3.0, 1.0, 1.0) == pytest.approx(1.0, abs=1e-6)
    h = 1e-6
    slope = (adaptive_gain(h, 3.0, 1.0, 0.7) - adaptive_gain(0.0, 3.0, 1.0, 0.7)) / h
    assert slope == pytest.approx(-0.7, rel=1e-4)
    values = [adaptive_gain(x, 3.0, 1.0, 1.0) for x in (0.0, 0.2, 2.0, 10.0, 20.0)]
    assert values == sorted(values, reverse=True)  # it falls with |e|
    assert adaptive_gain(5.0, 1.0, 1.0, 1.0) == 1.0  # l0 = linf: constant


def test_the_adaptive_law_scales_the_constant_one_by_lambda_of_the_largest_error() -> None:
    from daemon.servo import adaptive_gain

    fv = vector(target(cx=21.0, cy=20.5, theta=19.0))  # e = (1.8 mm, -1.5 mm, 4 deg)
    const = law().step(fv)
    adapt = law(gain="adaptive", gain_at_zero_per_s=4.0, gain_slope_per_s_mm=0.5).step(fv)
    lam = adaptive_gain(4.0, 4.0, 1.0, 0.5)  # |e|: the largest, theta's 4 deg
    assert 1.0 < lam < 4.0
    assert adapt.velocity == pytest.approx(tuple(lam * v for v in const.velocity))
    # per-axis gains: each axis from its own gain far from s* to the same l0
    lw = law(gain="adaptive", gain_vx_per_s=2.0, gain_at_zero_per_s=4.0,
             gain_slope_per_s_mm=0.5)
    assert lw.gains(np.array([1.8, -1.5, 4.0])) == pytest.approx(
        [adaptive_gain(4.0, 4.0, 2.0, 0.5), lam, lam])
    # the limits still apply after it
    lim = law(gain="adaptive", max_wz_deg_s=1.0).step(fv)
    assert lim.limited and abs(lim.wz_deg_s) == pytest.approx(1.0)


def test_config_refuses_an_adaptive_gain_that_would_fall() -> None:
    with pytest.raises(ConfigError, match="servo.gain_at_zero_per_s = 1.5: below"):
        settings_from_dict({"servo": {"gain": "adaptive", "gain_wz_per_s": 2.0,
                                      "gain_at_zero_per_s": 1.5}})
    settings_from_dict({"servo": {"gain_wz_per_s": 5.0}})  # constant: l0 is not used
