"""Closed-loop servo convergence: 20 seeded starts through ``daemon.servosim``.

Starts drawn per seed: an offset of 5-20 mm in a random direction (each axis kept within
13 mm, so the target stays inside the image area) and 0-30 deg; lambda = 1/s on every axis,
a robot lag of 1-3 frames, velocity noise 0.1 mm/s and 0.1 deg/s, 150 frames. Printed per
start: convergence time (every |e| below 0.2 mm and 0.5 deg from then on), steady-state error
(mean |e| over the last 10 frames, as the tracker measured it), overshoot; then the medians.
"""

from __future__ import annotations

import math
import time

import numpy as np

from daemon.config import ServoConfig, settings_from_dict
from daemon.servosim import SimConfig, simulate, summarise

SEEDS = range(1, 21)
FRAMES = 150
SERVO = ServoConfig(enabled=True, max_v_mm_s=40.0, max_wz_deg_s=40.0, max_acc_mm_s2=400.0,
                    max_alpha_deg_s2=400.0)


def start(seed: int) -> SimConfig:
    rng = np.random.default_rng([seed, 101])
    r = float(rng.uniform(5.0, 20.0))
    a = float(rng.uniform(0.0, 2.0 * math.pi))
    dx = float(np.clip(r * math.cos(a), -13.0, 13.0))
    dy = float(np.clip(r * math.sin(a), -13.0, 13.0))
    return SimConfig(dx_mm=dx, dy_mm=dy, dtheta_deg=float(rng.uniform(-30.0, 30.0)),
                     frames=FRAMES, lag_frames=int(rng.integers(1, 4)), seed=seed)


def run() -> str:
    settings = settings_from_dict({})
    lines = ["## servo (closed loop, tracker in the loop, lambda = 1/s)", "",
             "| seed | start dx, dy mm | dtheta deg | lag | converged s | steady |e| mm, mm, deg "
             "| overshoot % | ms/frame |", "|---|---|---|---|---|---|---|---|"]
    conv, ss, within_100 = [], [], 0
    for seed in SEEDS:
        sim = start(seed)
        t0 = time.perf_counter()
        s = summarise(simulate(settings, SERVO, sim))
        ms = (time.perf_counter() - t0) * 1e3 / sim.frames
        c = "-" if s.converged_s is None else f"{s.converged_s:.2f}"
        if s.converged_s is not None:
            conv.append(s.converged_s)
            within_100 += s.converged_frame is not None and s.converged_frame < 100
        ss.append(s.final_error)
        lines.append(
            f"| {seed} | {sim.dx_mm:.1f}, {sim.dy_mm:.1f} | {sim.dtheta_deg:.1f} | "
            f"{sim.lag_frames} | {c} | " + ", ".join(f"{v:.3f}" for v in s.final_error)
            + f" | {100 * max(s.overshoot):.1f} | {ms:.1f} |")
    med = np.median(np.array(ss), axis=0)
    lines += ["", f"converged: {len(conv)}/{len(SEEDS)} within {FRAMES} frames, "
              f"{within_100} within 100; median time {np.median(conv):.2f} s, "
              f"max {max(conv):.2f} s" if conv else "converged: none",
              "median steady-state |e|: " + ", ".join(f"{v:.3f}" for v in med)
              + " (mm, mm, deg)"]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
