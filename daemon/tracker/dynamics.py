"""Dynamics of the Fourier snake: physical parameters from force-balance ratios, and the step.

Model (thesis 3.25-3.27, with the time derivative the text omits):

    C q' = -(K1 + K2 + K3) q + Q(q),      q[n+1] = A q[n] + B Q(q[n]),
    A = I - dt C^-1 K,  B = dt C^-1.

State layout (one convention throughout: basis functions 1, cos(l u), sin(l u) with weight 1,
so a0 = mean(x)):

    q = (a0, a1..ah, b1..bh, c0, c1..ch, d1..dh),   size 4h + 2.

Design (3.33-3.35, 3.42, 3.48, 3.53), done at the base (h0, N0) the ratios were tuned for:

    gamma = F / (S pi),  k1 = alpha beta gamma / ((beta+1) h0^2),
    k2 = alpha gamma / ((beta+1) h0^4),
    |k3| = rho (k1 + k2),

then re-dimensioned to h harmonics with R = h0 / h (3.56-3.59):
k1 *= R^(3/2), k2 *= R^(7/2), k3 *= R^(7/2) (1 + beta h^2) / (1 + beta h0^2), gamma *= R^(-1/2);
dt = (1 - p) gamma / (k1 h^2 + k2 h^4 + |k3| h) puts the lowest pole at p.

Points: the thesis also rescales k1, k2 by (N/N0) and (N/N0)^3 because its internal energy is a
finite difference over the points. Here K is analytic in descriptor space and does not depend
on N; what does is the image force Q = sum over points, so the force sum is normalised by N0/N
instead (``force_scale``). That keeps every force balance exactly invariant in N.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class DesignError(ValueError):
    """A design whose discrete system would be unstable or oscillate; names the bound."""


@dataclass(frozen=True)
class SnakeDesign:
    """Derived parameters and the constant matrices of one configuration."""

    harmonics: int
    points: int
    gamma: float
    k1: float
    k2: float
    k3: float  # signed: < 0 expands, > 0 contracts
    dt: float
    force_scale: float  # N0 / N, multiplies the sum of point forces
    A: np.ndarray
    B: np.ndarray

    @property
    def poles(self) -> np.ndarray:
        """Eigenvalues of A, sorted ascending (real: A is similar to a symmetric matrix)."""
        return np.sort(np.linalg.eigvals(self.A).real)

    def ratios(self) -> dict[str, float]:
        """The force balances of the highest harmonic (alpha, beta) and of the first (rho)."""
        h = self.harmonics
        return {
            "alpha": (self.k1 * h**2 + self.k2 * h**4) / self.gamma,
            "beta": (self.k1 * h**2) / (self.k2 * h**4),
            "rho": abs(self.k3) / (self.k1 + self.k2),
        }


def state_size(h: int) -> int:
    return 4 * h + 2


def viscosity_matrix(h: int, gamma: float) -> np.ndarray:
    """C = gamma diag(2pi, pi...): the integrals of the squared basis over [0, 2pi)."""
    one = np.r_[2 * np.pi, np.full(2 * h, np.pi)]
    return gamma * np.diag(np.r_[one, one])


def stiffness_matrix(h: int, k1: float, k2: float) -> np.ndarray:
    """K1 + K2 = diag(0, pi (k1 l^2 + k2 l^4) ...) for every descriptor block."""
    ell = np.arange(1, h + 1, dtype=float)
    w = np.pi * (k1 * ell**2 + k2 * ell**4)
    one = np.r_[0.0, w, w]
    return np.diag(np.r_[one, one])


def balloon_matrix(h: int, k3: float) -> np.ndarray:
    """K3 = k3 P S: the gradient of k3 * area with area = pi sum l (a_l d_l - b_l c_l).

    The sign convention: the force is -K3 q, so k3 < 0 pushes the area up (expands) for a
    contour whose signed area is positive. The tracker keeps contours positively oriented.
    """
    n = state_size(h)
    K3 = np.zeros((n, n))
    ia = 1  # a_l at ia + l - 1
    ib = 1 + h
    ic = 2 * h + 1  # c0
    idd = 3 * h + 2  # d_l at idd + l - 1
    for l in range(1, h + 1):
        w = k3 * np.pi * l
        # d(area)/d a_l = pi l d_l ; d/d d_l = pi l a_l ; d/d b_l = -pi l c_l ; d/d c_l = -pi l b_l
        K3[ia + l - 1, idd + l - 1] = w
        K3[idd + l - 1, ia + l - 1] = w
        K3[ib + l - 1, ic + l] = -w
        K3[ic + l, ib + l - 1] = -w
    return K3


def design_snake(
    *,
    harmonics: int,
    points: int,
    alpha: float,
    beta: float,
    sensitivity: float,
    rho: float,
    balloon_sign: float,
    p: float,
    force_norm: float,
    base_harmonics: int,
    base_points: int,
    dt: float | None = None,
) -> SnakeDesign:
    """Derive gamma, k1, k2, k3, dt and A, B; reject unstable or oscillating designs.

    ``dt`` overrides the step that ``p`` would give; either way the bounds are checked.
    """
    h, h0 = harmonics, base_harmonics
    if dt is None and p <= -1:
        raise DesignError(
            f"snake.p = {p}: the lowest pole 1 - dt lambda_max must be > -1 (stability, "
            f"thesis 3.50-3.51)"
        )
    if dt is None and p <= 0:
        raise DesignError(
            f"snake.p = {p}: the lowest pole must be > 0, else the contour oscillates "
            f"(non-oscillation bound, thesis 3.52-3.53)"
        )
    gamma0 = force_norm / (sensitivity * np.pi)
    k1_0 = alpha * beta * gamma0 / ((beta + 1) * h0**2)
    k2_0 = alpha * gamma0 / ((beta + 1) * h0**4)
    derived = {"gamma": gamma0, "k1": k1_0, "k2": k2_0}
    for name, val in derived.items():
        if not (math.isfinite(val) and val > 0):
            raise DesignError(
                f"snake: the derived {name} = {val:g} is not a finite positive number "
                f"(check force_norm, sensitivity, alpha, beta)"
            )
    rho_max = (2 * k1_0 + 8 * k2_0) / (k1_0 + k2_0)
    if not 0 <= rho < rho_max:
        raise DesignError(
            f"snake.rho = {rho}: the balloon must stay below {rho_max:.4f} "
            f"= (2 k1 + 8 k2) / (k1 + k2) so that harmonics l >= 2 stay stable (thesis 3.48)"
        )
    k3_0 = balloon_sign * rho * (k1_0 + k2_0)
    R = h0 / h
    k1 = k1_0 * R**1.5
    k2 = k2_0 * R**3.5
    k3 = k3_0 * R**3.5 * (1 + beta * h**2) / (1 + beta * h0**2)
    gamma = gamma0 * R**-0.5
    lam_max = k1 * h**2 + k2 * h**4 + abs(k3) * h
    if dt is None:
        dt = (1 - p) * gamma / lam_max
    elif dt <= 0:
        raise DesignError(f"snake.dt = {dt}: the time step must be > 0")

    C = viscosity_matrix(h, gamma)
    K = stiffness_matrix(h, k1, k2) + balloon_matrix(h, k3)
    Cinv = np.diag(1.0 / np.diag(C))
    n = state_size(h)
    A = np.eye(n) - dt * Cinv @ K
    B = dt * Cinv
    design = SnakeDesign(
        harmonics=h,
        points=points,
        gamma=gamma,
        k1=k1,
        k2=k2,
        k3=k3,
        dt=dt,
        force_scale=base_points / points,
        A=A,
        B=B,
    )
    check_stability(design)
    return design


def check_stability(d: SnakeDesign) -> None:
    """The discrete bounds (3.50-3.52) checked on the actual poles of A.

    Harmonic l >= 2 poles must lie in (0, 1): stable and not oscillating. The balloon may make
    the first harmonic's pole exceed 1 on purpose (inflation); anything else is rejected.
    """
    h = d.harmonics
    lam_max = (d.k1 * h**2 + d.k2 * h**4 + abs(d.k3) * h) / d.gamma
    if d.dt * lam_max >= 2:
        raise DesignError(
            f"snake.dt = {d.dt:.6g}: breaks the stability bound dt < {2 / lam_max:.6g} "
            f"= 2 gamma / (k1 h^2 + k2 h^4 + |k3| h) (thesis 3.51)"
        )
    if d.dt * lam_max >= 1:
        raise DesignError(
            f"snake.dt = {d.dt:.6g}: breaks the non-oscillation bound dt < {1 / lam_max:.6g} "
            f"= gamma / (k1 h^2 + k2 h^4 + |k3| h) (thesis 3.52)"
        )
    for l in range(2, h + 1):
        lam = (d.k1 * l**2 + d.k2 * l**4 - abs(d.k3) * l) / d.gamma
        if lam <= 0:
            raise DesignError(
                f"snake.rho: harmonic {l} would grow without bound (pole {1 - d.dt * lam:.6f} "
                f">= 1); lower rho"
            )
    poles = d.poles
    if not np.all(np.isfinite(poles)) or poles.min() <= 0:
        raise DesignError(f"snake.p: a pole is at {poles.min():.6g} <= 0 (oscillation)")
    if poles.max() > 1 + 1e-12 and math.isclose(d.k3, 0.0):
        raise DesignError(f"snake: a pole is at {poles.max():.6g} > 1 (unstable)")
