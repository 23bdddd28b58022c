"""The evolution loop: q[n+1] = A q[n] + B Q(q[n]) until settled, capped or out of time.

Q(q) = (N0/N) Phi^T f, the point forces f projected on the constant Jacobian (thesis 3.19,
4.1). Convergence (4.3): the mean displacement of the contour points between now and
``window`` iterations ago is below ``tolerance_px``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from daemon.tracker.descriptors import basis, basis_derivative
from daemon.tracker.dynamics import SnakeDesign
from daemon.tracker.potentials import ForceField

STOP_CONVERGED = "converged"
STOP_MAX_ITER = "max_iter"
STOP_BUDGET = "budget"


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
    h = design.harmonics
    phi = basis(h, n_pts)
    dphi = basis_derivative(h, n_pts)
    phiT = np.ascontiguousarray(phi.T)
    n = 2 * h + 1
    A = design.A
    b = np.diag(design.B) * design.force_scale
    q = np.array(q0, dtype=float)
    hist = np.empty((window + 1, 2, n_pts))
    disp = float("inf")
    w_region = field.w_region
    stop = STOP_MAX_ITER
    it = 0
    for it in range(1, max_iterations + 1):
        qx, qy = q[:n], q[n:]
        x = phi @ qx
        y = phi @ qy
        slot = it % (window + 1)
        hist[slot, 0] = x
        hist[slot, 1] = y
        if it > window:
            old = hist[(it - window) % (window + 1)]
            disp = float(np.mean(np.hypot(x - old[0], y - old[1])))
            if disp < tolerance_px:
                stop = STOP_CONVERGED
                it -= 1
                break
        s = field.sample(x, y)
        fx = s[:, 0]
        fy = s[:, 1]
        if w_region > 0:
            tx = dphi @ qx
            ty = dphi @ qy
            w = (w_region * s[:, 2]) / (np.hypot(tx, ty) + 1e-9)
            fx = fx + w * ty
            fy = fy - w * tx
        Q = np.concatenate([phiT @ fx, phiT @ fy])
        q = A @ q + b * Q
        if deadline_s is not None and clock() >= deadline_s:
            stop = STOP_BUDGET
            break
    return EvolveResult(q, it, stop, disp)
