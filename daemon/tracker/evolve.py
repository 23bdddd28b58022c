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
# the part of the contour beside an anchored arc, each way, that is no evidence of the
# target's motion (16 of 256 points)
AWAY_FRACTION = 1.0 / 16.0
ANCHOR_GAIN_PER_PX = 0.5  # an anchored point's restoring force, of the region force's bound
# beyond the window: no image force and an intensity far brighter than any level, so the
# region force points inward there: a contour that reaches the window's edge (a bad start, a
# faint small target whose levels say dark all round) stops at it instead of running off on
# the replicated border pixels
WALL = (0.0, 0.0, 1.0e6, 0.0)
# a contour whose points have moved relevel_px on average this many times over in one frame
# has run away (a prediction's miss is a few px): it stops there, not settled, instead of
# iterating to the cap
MAX_RELEVELS = 8


@dataclass(frozen=True, slots=True)
class Operators:
    """The constant matrices of one design, built once per configuration (not per frame).

    ``geometry`` (4N, 4h+2) maps q to the points interleaved (x0, y0, x1, y1, ...) followed by
    the rotated tangents (dy/du, -dx/du) interleaved: the first half is a CV_32FC2 sampling
    map as it is, the second points along the outward normal. It is float64 for the results
    and column-major float32 (``loop_geometry``) for the evolution. ``step`` is A and
    ``force`` is B (N0/N) J^T with J's rows in that interleaved order.
    """

    points: int
    geometry: np.ndarray
    loop_geometry: np.ndarray
    step: np.ndarray
    force: np.ndarray


@lru_cache(maxsize=16)
def _geometry_operator(h: int, n_points: int) -> np.ndarray:
    """(4N, 4h+2): q -> (x, y, dx/du, dy/du) at the N points, stacked (read-only)."""
    phi, dphi = basis(h, n_points), basis_derivative(h, n_points)
    n = 2 * h + 1
    ops = np.zeros((4 * n_points, 2 * n))
    ops[:n_points, :n] = phi
    ops[n_points : 2 * n_points, n:] = phi
    ops[2 * n_points : 3 * n_points, :n] = dphi
    ops[3 * n_points :, n:] = dphi
    ops.setflags(write=False)
    return ops


def operators(design: SnakeDesign) -> Operators:
    """The evolution's operators for a design."""
    n = design.points
    geo = _geometry_operator(design.harmonics, n)
    x, y, tx, ty = geo[:n], geo[n : 2 * n], geo[2 * n : 3 * n], geo[3 * n :]
    loop = np.empty_like(geo)
    loop[0 : 2 * n : 2], loop[1 : 2 * n : 2] = x, y
    loop[2 * n :: 2], loop[2 * n + 1 :: 2] = ty, -tx
    jac = loop[: 2 * n]  # dC/dq, rows interleaved
    b = np.diag(design.B) * design.force_scale
    force = (b[:, None] * jac.T).astype(np.float32)
    # column-major: q -> points is a faster matrix-vector product that way round
    loop32 = np.asfortranarray(loop, dtype=np.float32)
    loop.setflags(write=False)
    return Operators(n, loop, loop32, np.asfortranarray(design.A, np.float32), force)


@dataclass(frozen=True, slots=True)
class Geometry:
    """A contour at the design's N points: positions (N, 2), outward unit normals (N, 2),
    speed |dC/du| and dy/du (N,)."""

    points: np.ndarray
    normals: np.ndarray
    speed: np.ndarray
    dy_du: np.ndarray


def geometry(q: np.ndarray, ops: Operators) -> Geometry:
    """The contour of q (positively oriented) at the N points, from one product."""
    n = ops.points
    v = ops.geometry @ q
    rot = v[2 * n :].reshape(n, 2)  # (dy/du, -dx/du): along the outward normal
    speed = np.hypot(rot[:, 0], rot[:, 1])
    return Geometry(v[: 2 * n].reshape(n, 2), rot / (speed[:, None] + 1e-12), speed, rot[:, 0])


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
    ops: Operators | None = None,
    relevel_px: float | None = None,
) -> EvolveResult:
    """Iterate the discrete dynamics from q0 on a fixed force field.

    ``deadline_s`` is an absolute time on ``clock``: when it passes, the loop stops with
    ``stop = "budget"`` and returns the current contour (the caller's deadline wins).
    ``ops`` are the design's operators (built here when not given). With ``relevel_px``,
    the region gains are re-taken (``ForceField.relevel``) whenever the contour's points
    have moved that far on average from where they were last taken, so the inside/outside
    levels follow a contour that moves far within one frame (a miss of the prediction).
    """
    if ops is None:
        ops = operators(design)
    N = ops.points
    geo, A32, bjt = ops.loop_geometry, ops.step, ops.force
    # evolve in window coordinates (shift a0, c0: A and B leave the constant terms alone),
    # so the points computed in float32 are the sampling map as it is
    ox, oy = field.origin_px
    n_blk = q0.shape[0] // 2
    shift = np.zeros(q0.shape[0])
    shift[0], shift[n_blk] = ox, oy
    q = (q0 - shift).astype(np.float32)
    wn = window + 1
    ring: list[np.ndarray] = [q] * wn  # the point vectors of the last window + 1 iterations
    disp = float("inf")
    stack = field.stack
    # region force, along the unit normal: w_region clip(o - u g, -1, 1), with o and u the
    # field's offset and gain over its bound (1 / |dC/du| where the levels were taken cancels)
    # and the normal taken at each iteration: a force scaled by the frame start's |dC/du|
    # grows with the contour, and a contour wholly on the dark side (a bad start, a faint
    # small target) then inflates without end
    region = field.w_region > 0
    w_region = np.float32(field.w_region)
    unit_gain, unit_offset = _unit_terms(field) if region else (None, None)
    n2 = 2 * N
    ref: np.ndarray | None = None
    if relevel_px is not None and region and field.smoothed is not None:
        ref = geo[:n2] @ q
    # anchored points (no contrast across them) are held at their start along the normal,
    # less the translation the rest of the contour has made since (``_translation_fit``)
    anchor = field.anchor if region else None
    v0 = geo @ q
    p0 = v0[:n2].reshape(N, 2)
    rot0 = v0[n2:].reshape(N, 2)
    n0 = rot0 / (np.hypot(rot0[:, 0], rot0[:, 1])[:, None] + np.float32(1e-12))
    relevels = 0
    free_of: np.ndarray | None = None  # the anchors ``fit`` was made for
    fit: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    eps = np.float32(1e-12)
    F = np.empty(n2, np.float32)  # the point forces along the rotated tangents, interleaved
    stop = STOP_MAX_ITER
    it = 0
    # a diverging contour (a bad start) overflows float32 quietly: the caller judges it
    with np.errstate(over="ignore", invalid="ignore"):
        for it in range(1, max_iterations + 1):
            v = geo @ q  # points (x, y interleaved), then rotated tangents
            if it > window:
                d = v[:n2] - ring[(it - window) % wn][:n2]
                disp = float(np.add.reduce(np.hypot(d[0::2], d[1::2]))) / N
                if disp < tolerance_px:
                    stop = STOP_CONVERGED
                    it -= 1
                    break
                if not disp < 1e6:  # diverged (or not finite): no use going on
                    break
            ring[it % wn] = v
            if ref is not None and it % 2:  # every other iteration: cheap
                d = v[:n2] - ref
                if float(np.add.reduce(np.hypot(d[0::2], d[1::2]))) > relevel_px * N:
                    if relevels >= MAX_RELEVELS:
                        break  # ran away (a loop turned inside out, a faint target): not settled
                    field.relevel(v[:n2].reshape(N, 2), v[n2:].reshape(N, 2))
                    unit_gain, unit_offset = _unit_terms(field)
                    anchor = field.anchor
                    ref = v[:n2]
                    relevels += 1
            s = cv2.remap(
                stack, v[:n2].reshape(1, N, 2), None, cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT, borderValue=WALL,
            )[0]  # fmt: skip  (N, 3): fx, fy, g
            # only the image force's normal component: a tangential one slides the points
            # along the contour (bunching them until a small contour folds), never moves it
            # (1-D strided views of the interleaved vectors: cheaper than (N, 2) reductions)
            rx, ry = v[n2::2], v[n2 + 1 :: 2]
            inv_sp2 = rx * rx
            inv_sp2 += ry * ry
            inv_sp2 += eps
            np.reciprocal(inv_sp2, out=inv_sp2)
            tot = s[:, 0] * rx
            tot += s[:, 1] * ry
            tot *= inv_sp2
            if region:
                w = np.minimum(np.maximum(unit_offset - unit_gain * s[:, 2], -1.0), 1.0)
                if anchor is not None:
                    # held where they began, moved by the translation the points away
                    # from the arc have made since: the arc a neighbour hides goes along
                    # with the target (a prediction's miss moves all of it)
                    d = np.add.reduce((v[:n2].reshape(N, 2) - p0) * n0, axis=1)
                    if free_of is not anchor:
                        free_of, fit = anchor, _translation_fit(n0, anchor)
                    if fit is not None:
                        free, n_free, solve = fit
                        d = d - n0 @ (solve @ (n_free.T @ d[free]))
                    hold = np.minimum(np.maximum(-ANCHOR_GAIN_PER_PX * d, -1.0), 1.0)
                    w = np.where(anchor, hold, w)
                w *= w_region
                w *= np.sqrt(inv_sp2)  # along the unit normal: rot / |rot|
                tot += w
            np.multiply(rx, tot, out=F[0::2])
            np.multiply(ry, tot, out=F[1::2])
            q = A32 @ q + bjt @ F
            if deadline_s is not None and clock() >= deadline_s:
                stop = STOP_BUDGET
                break
    return EvolveResult(q.astype(float) + shift, it, stop, disp)


def _away_from(anchor: np.ndarray) -> np.ndarray:
    """The points more than AWAY_FRACTION of the contour (cyclically) from every anchored
    one: the points beside a hidden arc are the ones a neighbour draws in, so they do not
    say how the target moved."""
    n = anchor.shape[0]
    reach = max(1, round(n * AWAY_FRACTION))
    a = anchor.astype(np.int32)
    cs = np.concatenate([a[-reach - 1 :], a, a[:reach]]).cumsum()
    return (cs[2 * reach + 1 :] - cs[:n]) == 0


def _translation_fit(
    normals: np.ndarray, anchor: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(free points, their normals, the 2x2 inverse of sum n n^T): the least-squares
    translation t of the points away from the anchored arc, from their moves d along the
    normal, is solve @ (normals[free].T @ d[free]). None when those normals leave an axis
    undetermined."""
    free = _away_from(anchor)
    n_free = int(np.count_nonzero(free))
    nf = normals[free]
    gram = nf.T @ nf
    if n_free < 8 or np.linalg.det(gram) < 0.05 * n_free * n_free:
        return None
    return free, nf, np.linalg.inv(gram).astype(np.float32)


def _unit_terms(field: ForceField) -> tuple[np.ndarray, np.ndarray]:
    """The region term's gain and offset per point over its bound: r = clip(o - u g, -1, 1)
    is the region force in units of w_region along the unit normal (float32)."""
    inv = np.float32(1.0) / field.region_bound
    return field.region_gain * inv, field.region_offset * inv
