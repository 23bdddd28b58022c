"""Closed-loop servo convergence: 20 seeded starts through ``daemon.servosim``, both gains.

Starts drawn per seed: an offset of 5-20 mm in a random direction (each axis kept within
13 mm, so the target stays inside the image area) and 0-30 deg; lambda = 1/s on every axis
(the constant gain, and the adaptive gain's value far from s*: it rises to the default
``gain_at_zero_per_s`` at s*), a robot lag of 1-3 frames, velocity noise 0.1 mm/s and
0.1 deg/s, 150 frames. Printed per start and gain, side by side in one run: convergence
time (every |e| below 0.2 mm and 0.5 deg from then on), steady-state error (mean |e| over
the last 10 frames, as the tracker measured it), overshoot; then per gain the counts and
medians, and a lost target's stop (the frames until the commanded velocity is zero).
"""

from __future__ import annotations

import math
import time

import numpy as np

from daemon.config import ServoConfig, settings_from_dict
from daemon.servosim import SimConfig, Summary, simulate, summarise

SEEDS = range(1, 21)
FRAMES = 150
GAINS = ("constant", "adaptive")
LIMITS = dict(enabled=True, max_v_mm_s=40.0, max_wz_deg_s=40.0, max_acc_mm_s2=400.0,
              max_alpha_deg_s2=400.0)
#: the constant gain's configuration (the issue's lambda = 1/s)
SERVO = ServoConfig(**LIMITS)


def servo_config(gain: str) -> ServoConfig:
    return ServoConfig(**LIMITS, gain=gain)


def start(seed: int) -> SimConfig:
    rng = np.random.default_rng([seed, 101])
    r = float(rng.uniform(5.0, 20.0))
    a = float(rng.uniform(0.0, 2.0 * math.pi))
    dx = float(np.clip(r * math.cos(a), -13.0, 13.0))
    dy = float(np.clip(r * math.sin(a), -13.0, 13.0))
    return SimConfig(dx_mm=dx, dy_mm=dy, dtheta_deg=float(rng.uniform(-30.0, 30.0)),
                     frames=FRAMES, lag_frames=int(rng.integers(1, 4)), seed=seed)


def _cell(s: Summary) -> str:
    c = "-" if s.converged_s is None else f"{s.converged_s:.2f}"
    return (f"{c} | " + ", ".join(f"{v:.3f}" for v in s.final_error)
            + f" | {100 * max(s.overshoot):.1f}")


def _totals(gain: str, sums: list[Summary], ms: list[float]) -> str:
    conv = [s.converged_s for s in sums if s.converged_s is not None]
    within = sum(1 for s in sums if s.converged_frame is not None and s.converged_frame < 100)
    med = np.median(np.array([s.final_error for s in sums]), axis=0)
    head = (f"{gain}: converged {len(conv)}/{len(sums)} within {FRAMES} frames, {within} "
            f"within 100; ")
    if conv:
        head += f"median {np.median(conv):.2f} s, max {max(conv):.2f} s; "
    return (head + "median steady |e| " + ", ".join(f"{v:.3f}" for v in med)
            + f" (mm, mm, deg); max overshoot {100 * max(max(s.overshoot) for s in sums):.1f} %"
            f"; {np.median(ms):.1f} ms/frame median")


def lost_stop(gain: str, settings: object) -> str:
    """A target lost at frame 40 of a 10 mm / 20 deg start: frames until the command is 0."""
    r = simulate(settings, servo_config(gain), SimConfig(frames=60, lose_at=40)).records
    zero_at = next((x.frame for x in r[40:] if x.command.velocity == (0.0, 0.0, 0.0)), None)
    moving = any(abs(v) > 0.1 for v in r[39].command.velocity)
    still_at = next((x.frame for x in r[40:] if all(y.pose == x.pose for y in r[x.frame:])),
                    None)
    return (f"{gain}: target lost at frame 40 (moving: {'yes' if moving else 'no'}), command "
            f"zero from frame {zero_at}, probe still from frame {still_at} (robot lag 2)")


def run() -> str:
    settings = settings_from_dict({})
    lines = ["## servo (closed loop, tracker in the loop, lambda = 1/s far from s*)", "",
             "| seed | start dx, dy mm | dtheta deg | lag | constant: converged s | steady "
             "|e| mm, mm, deg | overshoot % | adaptive: converged s | steady |e| | "
             "overshoot % |", "|---|---|---|---|---|---|---|---|---|---|"]
    sums: dict[str, list[Summary]] = {g: [] for g in GAINS}
    ms: dict[str, list[float]] = {g: [] for g in GAINS}
    for seed in SEEDS:
        sim = start(seed)
        cells = []
        for gain in GAINS:
            t0 = time.perf_counter()
            s = summarise(simulate(settings, servo_config(gain), sim))
            ms[gain].append((time.perf_counter() - t0) * 1e3 / sim.frames)
            sums[gain].append(s)
            cells.append(_cell(s))
        lines.append(f"| {seed} | {sim.dx_mm:.1f}, {sim.dy_mm:.1f} | {sim.dtheta_deg:.1f} | "
                     f"{sim.lag_frames} | " + " | ".join(cells) + " |")
    lines.append("")
    lines += [_totals(g, sums[g], ms[g]) for g in GAINS]
    lines += [lost_stop(g, settings) for g in GAINS]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
