"""Motion prediction per target: an alpha-beta filter on the centroid and the log of the size.

The evolution starts where the target will be, not where it was: the previous contour is
translated by the estimated velocity and scaled about its centroid by the estimated size
rate. The filter takes each converged result as the position (alpha = 1: the contour is a
far better measurement than any model) and corrects the velocity by a fraction ``beta`` of
the prediction's miss, which smooths the speckle's jitter out of the velocity while
following a change of speed within a few frames. It is reset (velocity zero) on
acquisition and re-acquisition, and the velocity is bounded so that one bad frame cannot
throw the next start far away.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(slots=True)
class MotionState:
    """Position (centroid, px; log of sqrt(area)) and its rate per frame."""

    cx_px: float
    cy_px: float
    log_size: float
    vx_px: float = 0.0
    vy_px: float = 0.0
    v_log_size: float = 0.0
    frames: int = 0  # measurements since the reset

    @classmethod
    def start(cls, cx_px: float, cy_px: float, area_px: float) -> MotionState:
        return cls(cx_px, cy_px, 0.5 * math.log(max(area_px, 1e-9)))

    def predicted(self) -> tuple[float, float, float]:
        """(cx, cy, size ratio) expected in the next frame."""
        return self.cx_px + self.vx_px, self.cy_px + self.vy_px, math.exp(self.v_log_size)

    def coast(self) -> None:
        """Advance by the prediction without a measurement (a refused frame)."""
        self.cx_px += self.vx_px
        self.cy_px += self.vy_px
        self.log_size += self.v_log_size

    def update(
        self,
        cx_px: float,
        cy_px: float,
        area_px: float,
        beta: float = 0.8,
        max_speed_px: float = 24.0,
        max_size_rate: float = 0.05,
    ) -> tuple[float, float]:
        """Take a measurement; returns the miss (px, relative size) of the prediction."""
        px, py, ratio = self.predicted()
        ls = 0.5 * math.log(max(area_px, 1e-9))
        rx, ry = cx_px - px, cy_px - py
        rs = ls - (self.log_size + self.v_log_size)
        b = 1.0 if self.frames == 0 else beta  # no velocity yet: take the first difference
        self.vx_px += b * rx
        self.vy_px += b * ry
        self.v_log_size += b * rs
        speed = math.hypot(self.vx_px, self.vy_px)
        if speed > max_speed_px:
            self.vx_px *= max_speed_px / speed
            self.vy_px *= max_speed_px / speed
        self.v_log_size = min(max(self.v_log_size, -max_size_rate), max_size_rate)
        self.cx_px, self.cy_px, self.log_size = cx_px, cy_px, ls
        self.frames += 1
        return math.hypot(rx, ry), math.expm1(abs(rs))


def moved(
    q: np.ndarray, cx_px: float, cy_px: float, dx_px: float, dy_px: float, ratio: float
) -> np.ndarray:
    """The contour q scaled by ``ratio`` about (cx, cy), then translated by (dx, dy)."""
    n = q.shape[0] // 2
    out = q * ratio
    out[0] = cx_px + (q[0] - cx_px) * ratio + dx_px
    out[n] = cy_px + (q[n] - cy_px) * ratio + dy_px
    return out
