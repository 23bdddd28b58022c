"""The servo's frame and sign conventions, checked on the simulator's geometry.

The rows of L (daemon.servo.interaction_rows) are derived by hand in docs/servo.md; here the
simulated probe (daemon.servosim: rigid world, probe pose, velocity in the probe frame) is
moved a little along each axis and the target's image features are differentiated.
"""

from __future__ import annotations

import numpy as np
import pytest

from daemon.config import ServoConfig
from daemon.servo import ServoLaw, interaction_rows
from daemon.servosim import Pose, image_features, pose_for, step_pose

DT_S = 1e-4


@pytest.mark.parametrize("flip_x", [False, True])
@pytest.mark.parametrize("start", [(19.2, 22.0, 15.0), (8.0, 30.0, -40.0), (33.0, 5.0, 70.0)])
def test_interaction_rows_match_the_geometry(flip_x: bool, start: tuple) -> None:
    cfg = ServoConfig(origin_x_mm=12.0, origin_y_mm=3.0, flip_x=flip_x)
    law = ServoLaw(cfg)
    pose = pose_for(*start, cfg)
    assert image_features(pose, cfg) == pytest.approx(start)
    s0 = np.array(image_features(pose, cfg))
    p = law.to_probe(dict(zip(("cx_mm", "cy_mm", "theta_mm_deg"), s0, strict=True)))
    L = np.array([interaction_rows(f, p["cx_mm"], p["cy_mm"]) for f in p])
    for axis in range(3):
        v = [0.0, 0.0, 0.0]
        v[axis] = 1.0
        s1 = np.array(image_features(step_pose(pose, tuple(v), DT_S, flip_x), cfg))
        ds = (s1 - s0) / DT_S  # image-frame rates
        if flip_x:  # the probe frame sees x and the angle mirrored
            ds = ds * np.array([-1.0, 1.0, -1.0])
        assert ds == pytest.approx(L[:, axis], abs=1e-3), f"axis {axis}"


def test_a_turned_probe_shows_the_tissue_turned_the_other_way() -> None:
    """wz > 0 turns x_P towards y_P: clockwise on screen; the target turns counter-clockwise
    in the image, so theta (counter-clockwise on screen) grows."""
    cfg = ServoConfig()
    pose = Pose(19.2, 0.0, 0.0)
    after = step_pose(pose, (0.0, 0.0, 10.0), 0.1, False)
    assert after.phi_deg == pytest.approx(1.0)
    assert image_features(after, cfg)[2] - image_features(pose, cfg)[2] == pytest.approx(1.0)
