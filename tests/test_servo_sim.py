"""The closed loop: the real tracker on simulated frames, the law, a lagging noisy robot.

Targets of issue 13: e below 0.2 mm and 0.5 deg within 100 frames (4 s) with lambda = 1/s, no
overshoot beyond 10 %, and a target lost mid-run stops the probe within one period. With a
constant lambda the error decays as exp(-lambda t), so from e0 it takes ln(e0 / 0.2 mm) / lambda
seconds: within 100 frames for starts up to about 10 mm and 27 deg; the larger starts are
held to that bound instead (docs/servo.md). The adaptive gain (``gain = "adaptive"``: lambda
= 1/s far from s*, rising to 3/s at s*) meets the targets from every start, 20 mm and 30 deg
included.
"""

from __future__ import annotations

import math

import cv2
import pytest

from daemon.cli import main
from daemon.config import ServoConfig, settings_from_dict
from daemon.servosim import SimConfig, simulate, summarise

#: the limits of a bench robot, not of a patient: these tests judge the law
SIM_SERVO = {"enabled": True, "max_v_mm_s": 40.0, "max_wz_deg_s": 40.0,
             "max_acc_mm_s2": 400.0, "max_alpha_deg_s2": 400.0}


@pytest.fixture(scope="module")
def settings():
    return settings_from_dict({})


@pytest.mark.parametrize(("dx", "dy", "dth", "lag", "interaction"), [
    (8.0, -6.0, 25.0, 2, "current"),
    (-5.0, 0.0, 0.0, 1, "current"),
    (-4.0, 6.0, -20.0, 3, "mean"),
])
def test_converges_within_100_frames_without_overshoot(settings, dx, dy, dth, lag,
                                                        interaction) -> None:
    servo = ServoConfig(**SIM_SERVO, interaction=interaction)
    result = simulate(settings, servo, SimConfig(dx_mm=dx, dy_mm=dy, dtheta_deg=dth,
                                                 frames=100, lag_frames=lag, seed=3))
    s = summarise(result)
    assert s.invalid_frames == 0
    assert s.converged_frame is not None and s.converged_frame < 100, s
    assert max(s.overshoot) <= 0.10, s
    # the tracker measured what the geometry says (its own bias aside: < 0.6 mm, 2 deg)
    assert s.final_truth_error[0] < 0.6 and s.final_truth_error[1] < 0.6
    assert s.final_truth_error[2] < 2.0


def test_a_20_mm_30_deg_start_converges_as_the_exponential_allows(settings) -> None:
    servo = ServoConfig(**SIM_SERVO)
    result = simulate(settings, servo, SimConfig(dx_mm=13.0, dy_mm=-13.0, dtheta_deg=30.0,
                                                 frames=150, lag_frames=2, seed=5))
    s = summarise(result)
    e0 = max(math.hypot(s.initial_error[0], s.initial_error[1]) / 0.2,
             abs(s.initial_error[2]) / 0.5)
    bound = 25.0 * math.log(e0) + 2 + 10  # frames: ln(e0 / tol) / lambda, the lag, a margin
    assert s.converged_frame is not None and s.converged_frame <= bound, (s, bound)
    assert max(s.overshoot) <= 0.10


def test_a_lost_target_stops_the_probe_within_one_period(settings) -> None:
    servo = ServoConfig(**SIM_SERVO)
    lag = 2
    result = simulate(settings, servo, SimConfig(frames=50, lose_at=30, lag_frames=lag))
    recs = result.records
    assert all(r.command.valid for r in recs[:30])
    assert any(abs(v) > 0.5 for v in recs[29].command.velocity)  # it was moving
    for r in recs[30:]:  # the frame that shows no target commands zero
        assert not r.command.valid and r.command.velocity == (0.0, 0.0, 0.0)
    # the robot then stops after its own lag: the pose no longer changes
    poses = [r.pose for r in recs[30 + lag + 1:]]
    assert all(p == poses[0] for p in poses)


def test_a_sign_error_in_the_robot_diverges(settings) -> None:
    """The same loop with the robot's x mirrored (the law not told): e grows, the check above
    is not vacuous."""
    servo = ServoConfig(**SIM_SERVO, features=["cx_mm", "cy_mm"], axes=["vx", "vy"])
    result = simulate(settings, servo, SimConfig(dx_mm=3.0, dy_mm=0.0, dtheta_deg=0.0,
                                                 frames=40, robot_flip_x=True))
    valid = [r for r in result.records if r.valid]
    assert abs(valid[-1].error[0]) > 2 * abs(valid[0].error[0])


def test_the_command_line_prints_and_plots(tmp_path, capsys) -> None:
    cfg = tmp_path / "servo.toml"
    cfg.write_text("[servo]\nmax_v_mm_s = 40.0\nmax_wz_deg_s = 40.0\nmax_acc_mm_s2 = 400.0\n"
                   "max_alpha_deg_s2 = 400.0\n")
    png = tmp_path / "out.png"
    assert main(["servo-sim", "--config", str(cfg), "--lambda", "1", "--frames", "30",
                 "--dx-mm", "6", "--png", str(png)]) == 0
    out = capsys.readouterr().out
    assert "converged" in out and "overshoot" in out and f"plot: {png}" in out
    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] > 1000 and img.shape[0] >= 440
    assert main(["servo-sim", "--lambda", "-1"]) == 2
    assert "--lambda -1.0: must be in (0, 50]" in capsys.readouterr().err


@pytest.mark.parametrize(("dx", "dy", "dth", "lag", "interaction"), [
    (14.2, -14.2, 30.0, 3, "current"),  # 20 mm and 30 deg, the largest lag
    (-13.0, 8.8, -30.0, 1, "current"),
    (12.0, 5.0, 0.0, 2, "mean"),
])
def test_the_adaptive_gain_converges_from_20_mm_and_30_deg_within_100_frames(
        settings, dx, dy, dth, lag, interaction) -> None:
    servo = ServoConfig(**SIM_SERVO, interaction=interaction, gain="adaptive")
    assert servo.gain_vx_per_s == servo.gain_wz_per_s == 1.0  # lambda = 1/s far from s*
    result = simulate(settings, servo, SimConfig(dx_mm=dx, dy_mm=dy, dtheta_deg=dth,
                                                 frames=100, lag_frames=lag, seed=7))
    s = summarise(result)
    assert math.hypot(dx, dy) > 12.0 and s.invalid_frames == 0
    assert s.converged_frame is not None and s.converged_frame < 100, s
    assert max(s.overshoot) <= 0.10, s
    assert s.final_truth_error[0] < 0.6 and s.final_truth_error[1] < 0.6
    assert s.final_truth_error[2] < 2.0


def test_with_the_adaptive_gain_a_lost_target_stops_the_probe_within_one_period(
        settings) -> None:
    servo = ServoConfig(**SIM_SERVO, gain="adaptive")
    lag = 3
    result = simulate(settings, servo, SimConfig(frames=45, lose_at=25, lag_frames=lag))
    recs = result.records
    assert all(r.command.valid for r in recs[:25])
    assert any(abs(v) > 0.5 for v in recs[24].command.velocity)
    for r in recs[25:]:
        assert not r.command.valid and r.command.velocity == (0.0, 0.0, 0.0)
    poses = [r.pose for r in recs[25 + lag + 1:]]
    assert all(p == poses[0] for p in poses)


def test_the_command_line_takes_the_adaptive_gain(capsys) -> None:
    assert main(["servo-sim", "--gain", "adaptive", "--frames", "20", "--dx-mm", "4"]) == 0
    assert "converged" in capsys.readouterr().out
    assert main(["servo-sim", "--gain", "adaptive", "--lambda", "5"]) == 2
    assert "--lambda 5: above [servo] gain_at_zero_per_s = 3" in capsys.readouterr().err
