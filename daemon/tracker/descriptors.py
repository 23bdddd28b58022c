"""Elliptic Fourier descriptors of a closed contour: contour <-> q, re-sampling, Jacobian.

One convention throughout (the thesis's listings mix two, see SEED_NOTES errata):

    x(u) = a0 + sum_l a_l cos(l u) + b_l sin(l u),   y(u) = c0 + sum_l c_l cos(l u) + d_l sin(l u)

with weight 1 on the constant term, so a0 = mean(x) over evenly spaced u. The state is
q = (a0, a1..ah, b1..bh, c0, c1..ch, d1..dh). The Jacobian dC/dq at point u_i is the row
``basis(h, Np)[i]`` for the x block and the same for the y block: constant, computed once.

Orientation: a contour is kept *positive*, i.e. its signed area pi sum l (a_l d_l - b_l c_l)
(= the integral of x dy, image axes x right, y down) is > 0; on screen that is clockwise.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


@lru_cache(maxsize=32)
def basis(h: int, n_points: int) -> np.ndarray:
    """Phi (Np, 2h+1): columns 1, cos(l u), sin(l u) at u_i = 2 pi i / Np. Read-only."""
    u = 2 * np.pi * np.arange(n_points) / n_points
    ell = np.arange(1, h + 1)
    phi = np.hstack([np.ones((n_points, 1)), np.cos(np.outer(u, ell)), np.sin(np.outer(u, ell))])
    phi.setflags(write=False)
    return phi


@lru_cache(maxsize=32)
def basis_derivative(h: int, n_points: int) -> np.ndarray:
    """dPhi/du (Np, 2h+1): the tangent of the contour is dPhi @ q_x, dPhi @ q_y."""
    u = 2 * np.pi * np.arange(n_points) / n_points
    ell = np.arange(1, h + 1)
    d = np.hstack(
        [np.zeros((n_points, 1)), -np.sin(np.outer(u, ell)) * ell, np.cos(np.outer(u, ell)) * ell]
    )
    d.setflags(write=False)
    return d


def jacobian(h: int, n_points: int) -> np.ndarray:
    """dC/dq as a (2 Np, 4h+2) matrix: rows x_0..x_{N-1}, y_0..y_{N-1}."""
    phi = basis(h, n_points)
    z = np.zeros_like(phi)
    return np.block([[phi, z], [z, phi]])


def split(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The x block (a0, a, b) and the y block (c0, c, d) of q (views)."""
    n = q.shape[0] // 2
    return q[:n], q[n:]


def harmonics_of(q: np.ndarray) -> int:
    return (q.shape[0] - 2) // 4


def to_points(q: np.ndarray, n_points: int) -> np.ndarray:
    """Evaluate the contour at Np evenly spaced u: (Np, 2) array of (x, y)."""
    h = harmonics_of(q)
    phi = basis(h, n_points)
    n = 2 * h + 1
    return phi @ q.reshape(2, n).T  # (Np, 2): x and y in one product


def from_points(points: np.ndarray, h: int) -> np.ndarray:
    """Descriptors of a closed polygon sampled at evenly spaced u (through the FFT).

    ``points`` (N, 2) with N > 2h; the closing edge is implied. Exact for a contour that is
    a trigonometric polynomial of degree <= h sampled at N > 2h points.
    """
    pts = np.asarray(points, dtype=float)
    n = pts.shape[0]
    if pts.ndim != 2 or pts.shape[1] != 2 or n <= 2 * h:
        raise ValueError(f"need (N, 2) points with N > 2h = {2 * h}, got shape {pts.shape}")
    X = np.fft.rfft(pts, axis=0) / n  # (n//2+1, 2)
    out = np.empty(4 * h + 2)
    for k in range(2):
        blk = out[k * (2 * h + 1) : (k + 1) * (2 * h + 1)]
        blk[0] = X[0, k].real
        blk[1 : h + 1] = 2 * X[1 : h + 1, k].real
        blk[h + 1 :] = -2 * X[1 : h + 1, k].imag
    return out


def signed_area(q: np.ndarray) -> float:
    """pi sum l (a_l d_l - b_l c_l): the integral of x dy around the contour (exact)."""
    h = harmonics_of(q)
    qx, qy = split(q)
    ell = np.arange(1, h + 1)
    a, b = qx[1 : h + 1], qx[h + 1 :]
    c, d = qy[1 : h + 1], qy[h + 1 :]
    return float(np.pi * np.sum(ell * (a * d - b * c)))


def make_positive(q: np.ndarray) -> np.ndarray:
    """The same contour traversed so that its signed area is positive (u -> -u)."""
    if signed_area(q) >= 0:
        return q
    h = harmonics_of(q)
    out = q.copy()
    n = 2 * h + 1
    out[h + 1 : n] *= -1  # b_l
    out[n + h + 1 :] *= -1  # d_l
    return out


def _arc_lengths(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the closed polygon (N + 1, 2), the arc length at each of its vertices from 0)."""
    pts = np.asarray(points, dtype=float)
    closed = np.vstack([pts, pts[:1]])
    return closed, np.r_[0.0, np.cumsum(np.hypot(*np.diff(closed, axis=0).T))]


def resample_polygon(points: np.ndarray, n_out: int) -> np.ndarray:
    """Re-sample a closed polygon at n_out points evenly spaced in arc length."""
    closed, s = _arc_lengths(points)
    pts = closed[:-1]
    total = s[-1]
    if total <= 0:
        return np.repeat(pts[:1], n_out, axis=0)
    t = np.arange(n_out) * (total / n_out)
    return np.column_stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])])


def carried_to_even(values: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``values`` per point of a closed polygon ``points`` (N, 2), taken to the N points
    that share its point 0 and are evenly spaced in arc length (``resample_descriptors``'s
    points when ``points`` is its contour): interpolated, cyclically, at their arc length."""
    _, s = _arc_lengths(points)
    n = s.shape[0] - 1
    if s[-1] <= 0:
        return np.array(values, dtype=float)
    return np.interp(np.arange(n) / n, s[:-1] / s[-1], values, period=1.0)


def resample_descriptors(q: np.ndarray, n_points: int, oversample: int = 2) -> np.ndarray:
    """Re-parametrise the contour by arc length (even point spacing), same harmonics.

    Evaluates the contour densely, re-samples it evenly by arc length and takes the
    descriptors again, so the points stay evenly spread for the next frame (thesis step 5).
    """
    h = harmonics_of(q)
    dense = to_points(q, n_points * oversample)
    even = resample_polygon(dense, n_points)
    return make_positive(from_points(even, h))


def ellipse_descriptors(
    cx: float, cy: float, a: float, b: float, theta_deg: float, h: int
) -> np.ndarray:
    """q of the ellipse with semi-axes a, b, a-axis at theta_deg (CCW on screen, y down)."""
    t = np.deg2rad(theta_deg)
    q = np.zeros(4 * h + 2)
    n = 2 * h + 1
    # x = cx + a cos t cos u - b sin t sin u... with y down: a-axis direction (cos t, -sin t)
    ux, uy = np.cos(t), -np.sin(t)  # a-axis unit vector in image coordinates
    vx, vy = np.sin(t), np.cos(t)  # b-axis, perpendicular
    q[0] = cx
    q[1] = a * ux  # a_1 (cos)
    q[h + 1] = b * vx  # b_1 (sin)
    q[n] = cy
    q[n + 1] = a * uy  # c_1
    q[n + h + 1] = b * vy  # d_1
    return make_positive(q)


@lru_cache(maxsize=8)
def _non_adjacent(n: int) -> np.ndarray:
    """(n, n) mask of segment pairs of a closed n-gon that share no vertex."""
    idx = np.arange(n)
    gap = np.abs(idx[:, None] - idx[None, :])
    return np.minimum(gap, n - gap) > 1


def self_intersects(points: np.ndarray) -> bool:
    """True when the closed polygon crosses itself (vectorised segment test, O(N^2))."""
    p = np.asarray(points, dtype=float)
    q = np.concatenate([p[1:], p[:1]])
    dx, dy = (q - p).T  # segment directions
    px, py, qx, qy = p[:, 0], p[:, 1], q[:, 0], q[:, 1]
    # side of each endpoint of segment j relative to the line of segment i: cross(d_i, r - p_i)
    o1 = dx[:, None] * (py[None, :] - py[:, None]) - dy[:, None] * (px[None, :] - px[:, None])
    o2 = dx[:, None] * (qy[None, :] - py[:, None]) - dy[:, None] * (qx[None, :] - px[:, None])
    s = o1 * o2 < 0  # segment j straddles the line of segment i
    return bool((s & s.T & _non_adjacent(p.shape[0])).any())
