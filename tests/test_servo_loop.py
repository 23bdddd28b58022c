"""The servo command rides on the loop's vectors: computed from the vector it is attached to,
None while ``[servo]`` is disabled, valid only with an s* and a valid target."""

from __future__ import annotations

import time

import numpy as np
import pytest

from daemon import commands as cmd
from daemon.config import settings_from_dict
from daemon.features import FeatureVector
from daemon.outputs import OutputBase
from daemon.service import Service
from daemon.servo import ServoLaw, interaction_rows

pytestmark = pytest.mark.integration  # the real-time loop's threads for a few seconds


class Collector(OutputBase):
    name = "collector"

    def __init__(self) -> None:
        self.fvs: list[FeatureVector] = []
        self.commands: cmd.CommandQueue | None = None

    def start(self, commands: cmd.CommandQueue) -> None:
        self.commands = commands

    def publish(self, fv: FeatureVector) -> None:
        self.fvs.append(fv)


def run(servo: dict, until, desired_after: int | None = None, timeout_s: float = 60.0):
    s = settings_from_dict({"feature_log": {"enabled": False}, "modbus": {"tcp": {"enabled":
                            False}}, "http": {"enabled": False}, "servo": servo,
                            "source": {"phantom": {"sequence": "axial"}}}, "test")
    col = Collector()
    svc = Service(s, outputs=[col])
    svc.start()
    sent = False
    try:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not until(col.fvs):
            svc.tick()
            valid = [fv for fv in col.fvs if fv.valid]
            if desired_after is not None and not sent and len(valid) >= desired_after:
                t = valid[-1].targets[0]
                assert col.commands is not None
                col.commands.submit(cmd.SetDesired(0, (("cx_mm", t.cx_mm + 2.0),
                                                       ("cy_mm", t.cy_mm - 1.0),
                                                       ("theta_mm_deg", t.theta_mm_deg))))
                sent = True
    finally:
        svc.close()
    return col.fvs, s


def test_disabled_servo_attaches_nothing() -> None:
    fvs, _ = run({}, lambda fvs: sum(fv.valid for fv in fvs) >= 3)
    assert all(fv.servo is None for fv in fvs)


def test_the_command_follows_its_vector() -> None:
    servo = {"enabled": True, "max_acc_mm_s2": 1e5, "max_alpha_deg_s2": 1e5,
             "max_v_mm_s": 100.0, "max_wz_deg_s": 100.0}
    fvs, s = run(servo, lambda fvs: sum(1 for fv in fvs if fv.servo is not None
                                        and fv.servo.valid) >= 10, desired_after=5)
    with_cmd = [fv for fv in fvs if fv.servo is not None]
    assert with_cmd and all(fv.servo.t_expiry_s <= fv.t_expiry_s for fv in with_cmd)
    before = [fv for fv in with_cmd if fv.valid and not fv.desired]
    assert before and all(not fv.servo.valid and "no desired value" in fv.servo.reason
                          for fv in before)
    law = ServoLaw(s.servo)
    for fv in [fv for fv in with_cmd if fv.servo.valid][-5:]:
        t = fv.targets[0]
        p = law.to_probe({"cx_mm": t.cx_mm, "cy_mm": t.cy_mm, "theta_mm_deg": t.theta_mm_deg})
        L = np.array([interaction_rows(f, p["cx_mm"], p["cy_mm"]) for f in p])
        assert L @ np.array(fv.servo.velocity) == pytest.approx(-np.array(fv.servo.error),
                                                                abs=1e-6)
        assert fv.servo.error[0] == pytest.approx(t.cx_mm - fv.desired[0]["cx_mm"], abs=1e-9)
    for fv in with_cmd:
        if not fv.valid:
            assert not fv.servo.valid and fv.servo.velocity == (0.0, 0.0, 0.0)
