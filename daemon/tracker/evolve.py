"""The evolution loop: q[n+1] = A q[n] + B Q(q[n]) until settled, capped or out of time.

Q(q) = (N0/N) Phi^T f, the point forces f projected on the constant Jacobian (thesis 3.19,
4.1). Convergence (4.3): the mean displacement of the contour points between now and
``window`` iterations ago is below ``tolerance_px``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from daemon.tracker.descriptors import basis, basis_derivative
from daemon.tracker.dynamics import SnakeDesign
from daemon.tracker.potentials import ForceField

STOP_CONVERGED = "converged"
STOP_MAX_ITER = "max_iter"
STOP_BUDGET = "budget"


@lru_cache(maxsize=16)
def _operators(h: int, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(4N, 4h+2): q -> (x, y, dx/du, dy/du) at the N points, stacked (read-only), in float64
    and float32."""
    phi, dphi = basis(h, n_points), basis_derivative(h, n_points)
    n = 2 * h + 1
    ops = np.zeros((4 * n_points, 2 * n))
    ops[:n_points, :n] = phi
    ops[n_points : 2 * n_points, n:] = phi
    ops[2 * n_points : 3 * n_points, :n] = dphi
    ops[3 * n_points :, n:] = dphi
    ops.setflags(write=False)
    ops32 = ops.astype(np.float32)
    ops32.setflags(write=False)
    return ops, ops32


@dataclass(frozen=True, slots=True)
class EvolveResult:
    q: np.ndarray
    iterations: int
    stop: str  # converged | max_iter | budget
    displacement_px: float  # last windowed mean displacement (inf if never measured)


def evolve(
    q0: np.ndarray,
    field: ForceField,
    design: SnakeDesign,
    *,
    max_iterations: int,
    tolerance_px: float,
    window: int,
    deadline_s: float | None = None,
    clock=time.perf_counter,
) -> EvolveResult:
    """Iterate the discrete dynamics from q0 on a fixed force field.

    ``deadline_s`` is an absolute time on ``clock``: when it passes, the loop stops with
    ``stop = "budget"`` and returns the current contour (the caller's deadline wins).
    """
    n_pts = design.points
    ops, ops32 = _operators(design.harmonics, n_pts)  # rows: x, y, tx, ty at the points
    b = np.diag(design.B) * design.force_scale
    bjt = (b[:, None] * ops[: 2 * n_pts].T).astype(np.float32)  # B (N0/N) J^T
    A = design.A
    # evolve in window coordinates (shift a0, c0: A and B leave the constant terms alone),
    # so the points computed in float32 are the sampling maps as they are
    ox, oy = field.origin_px
    n_blk = q0.shape[0] // 2
    shift = np.zeros_like(q0, dtype=float)
    shift[0], shift[n_blk] = ox, oy
    q = (np.array(q0, dtype=float) - shift).astype(np.float32)
    A32 = A.astype(np.float32)
    hist = np.empty((window + 1, 2 * n_pts), np.float32)
    disp = float("inf")
    w_region = np.float32(field.w_region)
    stack = field.stack
    tau_pts = field.tau_pts.astype(np.float32)
    inv_delta = field.inv_delta_pts.astype(np.float32)
    N = n_pts
    stop = STOP_MAX_ITER
    it = 0
    for it in range(1, max_iterations + 1):
        v = ops32 @ q
        slot = it % (window + 1)
        hist[slot] = v[: 2 * N]
        if it > window:
            d = v[: 2 * N] - hist[(it - window) % (window + 1)]
            disp = float(np.add.reduce(np.hypot(d[:N], d[N:]))) / N
            if disp < tolerance_px:
                stop = STOP_CONVERGED
                it -= 1
                break
        s = cv2.remap(
            stack, v[:N].reshape(1, N), v[N : 2 * N].reshape(1, N), cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )[0]  # fmt: skip
        if w_region > 0:
            tx = v[2 * N : 3 * N]
            ty = v[3 * N :]
            r = np.minimum(np.maximum((tau_pts - s[:, 2]) * inv_delta, -1.0), 1.0)
            w = (w_region * r) / (np.hypot(tx, ty) + np.float32(1e-6))
            F = np.concatenate([s[:, 0] + w * ty, s[:, 1] - w * tx])
        else:
            F = np.concatenate([s[:, 0], s[:, 1]])
        q = A32 @ q + bjt @ F
        if deadline_s is not None and clock() >= deadline_s:
            stop = STOP_BUDGET
            break
    q = q.astype(float) + shift
    return EvolveResult(q, it, stop, disp)
