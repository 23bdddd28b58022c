"""Frame-to-frame tracking of one or several targets.

Each target carries its descriptors from frame to frame (warm start). Per frame, only a
window around the contour is filtered and turned into a force field; the contour evolves on
it, is re-sampled by arc length, and its features are taken exactly from the descriptors.
Loss is detected (area jump, leaving the image area, self-intersection, repeated failure to
converge) and reported as status "lost" with invalid features; optionally the target is
re-acquired around its last centre.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from daemon.tracker.acquire import (
    AcquireParams,
    Acquisition,
    ReacquireGuard,
    acquire,
    image_area,
)
from daemon.tracker.descriptors import (
    carried_to_even,
    ellipse_descriptors,
    from_points,
    harmonics_of,
    make_positive,
    resample_descriptors,
    resample_polygon,
    self_intersects,
    signed_area,
    to_points,
)
from daemon.tracker.dynamics import SnakeDesign
from daemon.tracker.edgebias import corrected_contour, edge_sigma_px
from daemon.tracker.evolve import (
    STOP_BUDGET,
    STOP_CONVERGED,
    EvolveResult,
    Geometry,
    evolve,
    geometry,
    operators,
)
from daemon.tracker.follow import displacement_px
from daemon.tracker.moments import (
    ShapeFeatures,
    features,
    features_from_moments,
    sampled_moments,
)
from daemon.tracker.potentials import (
    RISE_FLOOR,
    ForceField,
    PotentialParams,
    force_field,
    ring_noise,
    upper_median,
)
from daemon.tracker.predict import MotionState, moved
from daemon.tracker.quality import (
    AREA_RATE_FULL,
    FACTOR_MEANINGS,
    PULL_DECAY_PX,
    Evidence,
    PullLatch,
    crossings,
    edge_profiles,
    edge_support,
    gap_direction,
    hidden_arc,
    opposed_gap,
    quality,
    reach_from_far_side,
    roughness,
    speckle_grain_px,
    touch_drift_px,
    weakest,
)

SIZE_REFUSED = "re-acquired region"
RETRY_REASONS = (SIZE_REFUSED, "target contrast faded")  # first-frame losses worth retrying
SEEDED_GROWTH = 1.15  # most a first frame may grow a region found in the image
TOUCH_POINTS = 4  # anchored points that mean a dark neighbour touches the target
TOUCH_RELEASE_FRAMES = 10  # frames without them before the neighbour counts as gone
PULL_LATCH_PX = 1.0  # a centroid miss toward the unsupported arc that keeps the trusted trail
PULL_RELEASE_PX = 1.0  # back this near the trusted trail: the latch is let go
PULL_MAX_MISS = 0.1  # a miss beyond this part of sqrt(area) is motion, not a pull
GRAIN_EVERY_FRAMES = 25  # the speckle grain is measured again after this many frames
# how far (px, each way) an adopted region is looked for on the frame it is adopted on: up
# to 12 px a frame since its job's frame, and 60 px at most (15 frames at 4 px a frame)
FOLLOW_PX_PER_FRAME = 12.0
FOLLOW_SEARCH_PX = 60.0
PULL_LATCH_FRAMES = 15  # latched this long: the contour took the neighbour, start again
# an area this far (|log|) from the predicted one in one frame is a jump: the contour most
# likely took in (or left) a touching neighbour as dark as the target. The frames after are
# judged against the last valid frame's area, not the last frame's, until the area is back
# within the quality's AREA_RATE_FULL of it (a jump seen and then forgiven on the next frame
# left a contour merged with a disc valid, 6.6 px off and +18 %); still off after
# PULL_LATCH_FRAMES frames, the target starts again from the image
AREA_JUMP = 0.12
# a prediction that moved the contour this far (px) may have missed a turn by twice as much:
# a doubtful result is then evolved again from where the target was (``_from_unmoved``)
SECOND_START_PX = 4.0
# a result is doubtful when it did not settle, or its area left the prediction by the
# quality's AREA_RATE_FULL (|log|: where its area factor begins to fall), or:
TURN_MIN_PX = 3.0  # ... or its centroid this far (and half the prediction's move) from it
AREA_WEIGHT = 2.0  # a start's score: edge support less this times |log(area / predicted)|
SECOND_MARGIN = 0.05  # a start evolved again wins by this much of the score, or not at all
# an arc of this much more of the contour without an edge at the median level than at the
# per-point ones lies inside the target (``_levels_inside``)
LEVELS_GAP = 0.1
STATUS_TRACKING = "tracking"
STATUS_LOST = "lost"
STATUS_ACQUIRING = "acquiring"
MAX_ADOPT_OVERLAP = 0.05  # most of a new region that may lie on another target when adopted


@dataclass(frozen=True, slots=True)
class TrackParams:
    """Everything the tracker needs, already validated. The configured values come first,
    without defaults (those live in ``daemon/config.py``); the tracker's own constants last."""

    design: SnakeDesign
    potential: PotentialParams
    acquire: AcquireParams
    max_iterations: int
    first_frame_iterations: int
    tolerance_px: float
    window: int
    window_margin_px: int
    loss_area_factor: float
    max_unconverged_frames: int
    min_area_px: float
    reacquire: bool
    roi_polygon: tuple[tuple[float, float], ...] | None
    roi_margin_px: int
    min_quality: float  # a converged contour is valid only at this quality or above
    acquire_rounds: int = 3
    max_spacing_ratio: float = 1.5  # re-sample by arc length beyond this point-spacing ratio
    max_outside_fraction: float = 0.2
    min_contrast_fraction: float = 0.35  # of the contrast at acquisition
    reacquire_size_factor: float = 1.2  # a re-acquired region within this of the last size
    relevel_px: float = 1.0  # re-take the region levels once the contour moved this far


@dataclass(frozen=True, slots=True)
class TargetResult:
    """One target in one frame, in pixels."""

    target_id: int
    status: str
    valid: bool
    shape: ShapeFeatures | None
    q: np.ndarray | None
    contour: np.ndarray | None
    iterations: int = 0
    stop: str = ""
    reason: str = ""
    quality: float = 0.0  # 0..1, how far to trust the contour (see quality.py)
    support: float = 0.0  # fraction of normals with an edge crossing near the contour


@dataclass(slots=True)
class _Target:
    target_id: int
    q: np.ndarray
    area: float
    geom: Geometry  # q's contour at the design's points
    status: str = STATUS_TRACKING
    unconverged: int = 0
    fresh: bool = True  # first frame after acquisition: more iterations allowed
    last_centre: tuple[float, float] = (0.0, 0.0)
    contrast_ref: float = 0.0  # inside/outside level difference when acquired
    motion: MotionState | None = None  # None until the first frame after acquisition
    seeded: bool = False  # acquired from the image (its contour lies on the edges already)
    rise_ref: np.ndarray | None = None  # per-point contrast in the last valid frame
    touch_area: float = 0.0  # area when a neighbour began to touch (anchored points); 0: none
    # centre (px) and contour points when it began (the last valid frame's); None: none
    touch_ref: tuple[float, float, np.ndarray] | None = None
    untouched: int = 0  # frames since anchored points were last seen
    grain_px: float = math.nan  # speckle grain around the target (quality.speckle_grain_px)
    grain_age: int = 0  # frames since it was measured
    low_quality: int = 0  # frames in a row below the minimum quality
    guard: ReacquireGuard = field(default_factory=ReacquireGuard)  # no re-acquisition loop
    size_ref: float = 0.0  # area (px) of the last valid frame; 0 before the first
    held: int = 0  # frames in a row whose result was refused (area jump), the state coasting
    # centre (px) and contour points of the last valid frame; None before the first
    trusted: tuple[float, float, np.ndarray] | None = None
    latch: PullLatch | None = None  # pulled toward the unsupported arc (see quality.py)
    jump_area: float = 0.0  # the last valid frame's area when the area jumped; 0: no jump
    jump_frames: int = 0  # frames since that jump
    # the frame an adopted acquisition was found on, until the target's first frame (its
    # contour is followed from there to that frame: ``follow``)
    found_on: np.ndarray | None = None
    found_steps: int = 0  # the tracker's steps when that job was made


@dataclass(slots=True)
class Timings:
    preprocess_ms: float = 0.0
    evolve_ms: float = 0.0
    features_ms: float = 0.0


class FrameShapeError(ValueError):
    """A frame that is not a 2-D uint8 array."""


def inside_fraction(
    contour: np.ndarray, roi: np.ndarray, roi_depth: np.ndarray | None = None
) -> float:
    """The fraction of contour points on the image area (points off the frame count out).

    ``roi_depth`` (the distance of each pixel to the nearest pixel off the image area or off
    the frame, see ``area_depth``) gives the answer 1.0 at once for a contour whose bounding
    box lies well inside the image area.
    """
    if roi_depth is not None:
        (lo_x, lo_y), (hi_x, hi_y) = np.minimum.reduce(contour), np.maximum.reduce(contour)
        cx, cy = (lo_x + hi_x) / 2, (lo_y + hi_y) / 2
        h, w = roi_depth.shape
        if 0 <= cx < w and 0 <= cy < h:
            reach = math.hypot(hi_x - lo_x, hi_y - lo_y) / 2 + 2.0  # + rounding and sampling
            if roi_depth[int(cy), int(cx)] > reach:
                return 1.0
    h, w = roi.shape
    ixy = np.rint(contour).astype(np.intp)
    on_frame = (ixy[:, 0] >= 0) & (ixy[:, 0] < w) & (ixy[:, 1] >= 0) & (ixy[:, 1] < h)
    ix = np.minimum(np.maximum(ixy[:, 0], 0), w - 1)
    iy = np.minimum(np.maximum(ixy[:, 1], 0), h - 1)
    return np.count_nonzero((roi[iy, ix] > 0) & on_frame) / contour.shape[0]


def simple_star(geom: Geometry, cx: float, cy: float) -> bool:
    """True when the contour is star-shaped around (cx, cy) and winds once around it, so it
    cannot cross itself: the outward normal has a positive component along the ray from the
    centre at every point (the polar angle rises monotonically), and the angle turns once
    (the trapezoid rule on dtheta/du, exact enough at the design's N points). A cheap,
    sufficient test; the full segment test runs only when it fails."""
    d = geom.points - (cx, cy)
    radial = np.add.reduce(d * geom.normals, axis=1)  # (p - c) . n
    if not np.minimum.reduce(radial) > 0.0:
        return False
    r2 = np.add.reduce(d * d, axis=1)
    turns = float(np.add.reduce(radial * geom.speed / r2)) / radial.shape[0]
    return 0.5 < turns < 1.5


def area_depth(roi: np.ndarray) -> np.ndarray:
    """A lower bound (px) on the distance of every pixel to the nearest pixel off the image
    area, with everything beyond the frame counted as off it. The 5x5 chamfer distance is
    within 2 % of the Euclidean one at about 0.4 of its cost; scaled by 0.98 it never
    exceeds it, so a contour judged well inside the area is."""
    padded = cv2.copyMakeBorder(roi, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_5)
    return cv2.multiply(dist[1:-1, 1:-1], 0.98)


def check_frame(frame: np.ndarray) -> None:
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 2:
        desc = (
            f"{frame.dtype} array of shape {frame.shape}"
            if isinstance(frame, np.ndarray)
            else type(frame).__name__
        )
        raise FrameShapeError(f"frame must be a 2-D uint8 gray image, got {desc}")
    if frame.shape[0] < 16 or frame.shape[1] < 16:
        raise FrameShapeError(f"frame {frame.shape[1]}x{frame.shape[0]} is too small")


@dataclass(frozen=True, slots=True)
class AcquireJob:
    """What one acquisition needs, taken from the tracker when it was asked for: plain data,
    so the pure step (``compute_acquisition``) can run in a worker thread or process while the
    tracker goes on with the other targets. ``window`` set: a re-acquisition of
    ``target_id`` around its last centre, on the known image area ``roi``."""

    params: TrackParams
    frame: np.ndarray
    seed_xy: tuple[float, float] | None
    target_id: int | None
    others: tuple[np.ndarray, ...]  # the other targets' descriptors when the job was made
    window: tuple[int, int, int, int] | None = None
    roi: np.ndarray | None = None
    steps: int = 0  # frames the tracker had stepped through when the job was made


@dataclass(frozen=True, slots=True)
class AcquireOutcome:
    """The pure step's answer: the acquisition (frame px) and, for a whole-frame one, the image
    area it found (the tracker takes it over)."""

    acq: Acquisition
    roi: np.ndarray | None = None
    roi_depth: np.ndarray | None = None


def exclusion_mask(
    frame_shape: tuple[int, int], others: tuple[np.ndarray, ...]
) -> np.ndarray | None:
    """The regions of ``others`` (descriptors), dilated: where a new target may not lie."""
    if not others:
        return None
    m = np.zeros(frame_shape, np.uint8)
    for q in others:
        cv2.fillPoly(m, [np.round(to_points(q, 128)).astype(np.int32)], 1)
    return cv2.dilate(m, np.ones((7, 7), np.uint8))


def compute_acquisition(job: AcquireJob) -> AcquireOutcome:
    """The expensive, pure part of an acquisition (no tracker state is read or written)."""
    p = job.params
    exclude = exclusion_mask(job.frame.shape, job.others)
    if job.window is None:
        roi = _area_of(job.frame, p)
        # a seed (not a lost target's window) is put at the target's centre
        acq = acquire(job.frame, roi, job.seed_xy, p.potential, p.acquire, exclude=exclude,
                      centred_seed=True)
        return AcquireOutcome(acq, roi, area_depth(roi))
    assert job.roi is not None and job.seed_xy is not None
    x0, y0, x1, y1 = job.window
    cx, cy = job.seed_xy
    acq = acquire(
        job.frame[y0:y1, x0:x1],
        job.roi[y0:y1, x0:x1],
        (cx - x0, cy - y0),
        p.potential,
        p.acquire,
        exclude=None if exclude is None else exclude[y0:y1, x0:x1],
    )
    if acq.ok and acq.q is not None:
        q = acq.q.copy()
        n = q.shape[0] // 2
        q[0] += x0
        q[n] += y0
        acq = Acquisition(True, q, acq.reason, acq.area_px, acq.harmonics, acq.contrast)
    return AcquireOutcome(acq)


def _area_of(frame: np.ndarray, p: TrackParams) -> np.ndarray:
    """The image area of a frame: from the configured polygon, or found in the frame."""
    if p.roi_polygon is not None:
        m = np.zeros(frame.shape, np.uint8)
        cv2.fillPoly(m, [np.round(np.asarray(p.roi_polygon)).astype(np.int32)], 1)
        return m
    return image_area(frame, p.roi_margin_px)


def overlap_fraction(q: np.ndarray, others: list[np.ndarray]) -> float:
    """The fraction of the region of ``q`` that lies inside any of ``others`` (descriptors),
    counted on the bounding box of ``q`` only (cheap: the adopt step runs on the loop)."""
    if not others:
        return 0.0
    pts = to_points(q, 128)
    lo = np.floor(pts.min(axis=0)).astype(int) - 1
    hi = np.ceil(pts.max(axis=0)).astype(int) + 2
    size = (int(hi[1] - lo[1]), int(hi[0] - lo[0]))
    mine = np.zeros(size, np.uint8)
    cv2.fillPoly(mine, [np.round(pts - lo).astype(np.int32)], 1)
    theirs = np.zeros(size, np.uint8)
    for o in others:
        cv2.fillPoly(theirs, [np.round(to_points(o, 128) - lo).astype(np.int32)], 1)
    n = np.count_nonzero(mine)
    return float(np.count_nonzero(mine & theirs)) / n if n else 1.0


class MultiTracker:
    """Several targets, one state each; ``step`` returns one TargetResult per target."""

    def __init__(self, params: TrackParams) -> None:
        self.params = params
        self._targets: dict[int, _Target] = {}
        self._roi: np.ndarray | None = None
        self._roi_depth: np.ndarray | None = None
        self._roi_shape: tuple[int, int] | None = None
        self._ops = operators(params.design)
        self.timings = Timings()
        # True: a lost target is not re-acquired inside ``step``; its id goes into
        # ``reacquire_wanted`` and the caller runs ``reacquire_job`` elsewhere, then ``adopt``
        self.defer_reacquire = False
        self._steps = 0  # frames stepped through (an adopted job's age is counted in them)
        self._last_frame: np.ndarray | None = None  # the last one
        self.reacquire_wanted: set[int] = set()

    # ------------------------------------------------------------------ state
    @property
    def target_ids(self) -> list[int]:
        return sorted(self._targets)

    def adopt_targets(self, other: MultiTracker) -> None:
        """Carry another tracker's targets over (a reconfiguration keeps what is tracked).

        A contour of another number of harmonics is re-expressed in this one's (and starts
        again as fresh); points and normals are re-taken at this design's points.
        """
        d = self.params.design
        for t in other._targets.values():
            if harmonics_of(t.q) != d.harmonics:
                t.q = make_positive(from_points(to_points(t.q, d.points), d.harmonics))
                t.fresh = True
            t.geom = geometry(t.q, self._ops)
        self._targets = other._targets

    def release(self, target_id: int | None = None) -> None:
        if target_id is None:
            self._targets.clear()
        else:
            self._targets.pop(target_id, None)

    def roi(self, frame: np.ndarray, refresh: bool = False) -> np.ndarray:
        """The image area for frames of this shape: from the polygon, or found in the frame
        when first needed, when the frame size changes, and with ``refresh`` (each
        acquisition), so a blank first frame does not fix it for good."""
        if refresh or self._roi is None or self._roi_shape != frame.shape:
            p = self.params
            if p.roi_polygon is not None:
                m = np.zeros(frame.shape, np.uint8)
                cv2.fillPoly(m, [np.round(np.asarray(p.roi_polygon)).astype(np.int32)], 1)
                roi = m
            else:
                roi = image_area(frame, p.roi_margin_px)
            # the depth map depends only on the area: kept while a refresh finds the same one
            if self._roi_depth is None or self._roi is None or not np.array_equal(roi, self._roi):
                self._roi_depth = area_depth(roi)
            self._roi = roi
            self._roi_shape = frame.shape
        return self._roi

    def _free_id(self) -> int:
        i = 0
        while i in self._targets:
            i += 1
        return i

    def _others(self, skip: int | None) -> tuple[np.ndarray, ...]:
        return tuple(t.q for tid, t in sorted(self._targets.items()) if tid != skip)

    # ------------------------------------------------------------------ acquisition
    def acquire_seed(
        self, frame: np.ndarray, seed_xy: tuple[float, float] | None, target_id: int | None = None
    ) -> tuple[int | None, Acquisition]:
        """Find a target at a seed (None: nearest the image centre) and start tracking it."""
        job = self.seed_job(frame, seed_xy, target_id)
        return self.adopt(job, compute_acquisition(job))

    def seed_job(
        self, frame: np.ndarray, seed_xy: tuple[float, float] | None, target_id: int | None = None
    ) -> AcquireJob:
        """The acquisition at a seed as a job for ``compute_acquisition`` (then ``adopt``)."""
        check_frame(frame)
        tid = self._free_id() if target_id is None else target_id
        return AcquireJob(self.params, frame, seed_xy, target_id, self._others(tid),
                          steps=self._steps)

    def reacquire_job(self, target_id: int, frame: np.ndarray) -> AcquireJob | None:
        """The re-acquisition of a lost target as a job: the search radius plus the target's
        size around its last centre, so a lost target costs a window, not a whole frame."""
        t = self._targets.get(target_id)
        if t is None or t.status != STATUS_LOST:
            return None
        check_frame(frame)
        half = int(self.params.acquire.search_radius_px + 2.0 * math.sqrt(max(t.area, 1.0)))
        cx, cy = t.last_centre
        h, w = frame.shape
        x0, y0 = max(int(cx) - half, 0), max(int(cy) - half, 0)
        x1, y1 = min(int(cx) + half + 1, w), min(int(cy) + half + 1, h)
        return AcquireJob(self.params, frame, (cx, cy), target_id, self._others(target_id),
                          (x0, y0, x1, y1), self.roi(frame), steps=self._steps)

    def adopt(self, job: AcquireJob, out: AcquireOutcome) -> tuple[int | None, Acquisition]:
        """Apply a computed acquisition (cheap). The other targets may have moved or been
        added since the job was made: a region overlapping one of them is refused."""
        acq = out.acq
        if job.window is not None:
            return self._adopt_reacquired(job, acq)
        if out.roi is not None and out.roi.shape == job.frame.shape:
            self._roi, self._roi_depth, self._roi_shape = out.roi, out.roi_depth, out.roi.shape
        if not acq.ok or acq.q is None:
            return None, acq
        tid = self._free_id() if job.target_id is None else job.target_id
        others = self._others(tid)
        if not _same(others, job.others):
            share = overlap_fraction(acq.q, list(others))
            if share > MAX_ADOPT_OVERLAP:
                return None, Acquisition(
                    False, reason=f"region taken meanwhile by another target ({share:.0%})"
                )
        self._start(tid, acq.q)
        self._targets[tid].seeded = True
        self._targets[tid].found_on, self._targets[tid].found_steps = job.frame, job.steps
        return tid, acq

    def _adopt_reacquired(
        self, job: AcquireJob, acq: Acquisition
    ) -> tuple[int | None, Acquisition]:
        tid = job.target_id
        t = self._targets.get(tid) if tid is not None else None
        if t is None or t.status != STATUS_LOST:
            return None, Acquisition(False, reason="target released or tracked meanwhile")
        if not acq.ok or acq.q is None:
            return None, Acquisition(False, reason=f"re-acquisition failed: {acq.reason}")
        # the region found must be the size the target had: a neighbour that merged with it
        # (the usual cause of the loss) would otherwise be taken for it
        r = features(acq.q).area / max(t.size_ref or t.area, 1e-9)
        factor = self.params.reacquire_size_factor
        if r > factor or r < 1.0 / factor:
            return None, Acquisition(
                False, reason=f"re-acquisition refused: region x{r:.2f} the target's size"
            )
        others = self._others(tid)
        if not _same(others, job.others) and overlap_fraction(acq.q, list(others)) > (
            MAX_ADOPT_OVERLAP
        ):
            return None, Acquisition(False, reason="re-acquisition refused: region taken meanwhile")
        q = acq.q
        f = features(q)
        t.q, t.area, t.fresh, t.status, t.unconverged = q, f.area, True, STATUS_ACQUIRING, 0
        t.seeded, t.rise_ref, t.found_on, t.found_steps = True, None, job.frame, job.steps
        t.geom = geometry(q, self._ops)
        return tid, acq

    def acquire_ellipse(
        self,
        cx: float,
        cy: float,
        a: float,
        b: float,
        theta_deg: float,
        target_id: int | None = None,
    ) -> int:
        q = ellipse_descriptors(cx, cy, a, b, theta_deg, self.params.design.harmonics)
        tid = self._free_id() if target_id is None else target_id
        self._start(tid, q)
        return tid

    def acquire_polygon(self, polygon: np.ndarray, target_id: int | None = None) -> int:
        p = self.params
        even = resample_polygon(np.asarray(polygon, float), p.design.points)
        q = make_positive(from_points(even, p.design.harmonics))
        tid = self._free_id() if target_id is None else target_id
        self._start(tid, q)
        return tid

    def _start(self, tid: int, q: np.ndarray) -> None:
        f = features(q)
        self._targets[tid] = _Target(
            tid, q, f.area, geometry(q, self._ops), last_centre=(f.cx, f.cy)
        )

    # ------------------------------------------------------------------ tracking
    def step(self, frame: np.ndarray, deadline_s: float | None = None,
             iteration_limits: Mapping[int, int] | None = None) -> list[TargetResult]:
        """Track every target through one frame. Raises FrameShapeError for a bad frame.

        ``iteration_limits`` (target id -> iterations): those targets stop after that many
        iterations in all (``stop = "budget"``) instead of at the deadline, as a live run's
        budget cut them: a replay of a recording gives the same contours."""
        check_frame(frame)
        self._steps += 1
        self.timings = Timings()
        roi = self.roi(frame)
        out = []
        n = max(len(self._targets), 1)
        for i, tid in enumerate(sorted(self._targets)):
            # share what is left of the budget among the targets still to do
            dl = None
            limit = None if iteration_limits is None else iteration_limits.get(tid)
            if deadline_s is not None and limit is None:
                now = time.perf_counter()
                dl = now + (deadline_s - now) / (n - i)
            out.append(self._step_one(self._targets[tid], frame, roi, dl, limit))
        self._last_frame = frame
        return out

    def _settled(self, res: EvolveResult) -> tuple[Geometry, ShapeFeatures] | None:
        """The contour and features of an evolution that converged (None otherwise)."""
        if res.stop != STOP_CONVERGED or not np.isfinite(res.q).all():
            return None
        geom = geometry(res.q, self._ops)
        try:
            return geom, self._features(res.q, geom)
        except ValueError:
            return None

    def _start_score(self, settled: tuple[Geometry, ShapeFeatures] | None, field: ForceField,
                     level: float, contrast: float, area_px: float) -> float:
        """How well a contour evolved from one start sits on the target: its edge support
        at one level for all starts (a contour settled inside the target on levels of its
        own has edges at those) less AREA_WEIGHT |log(area / area_px)| (the target's area
        seldom jumps in a frame); -inf for one that did not settle."""
        if settled is None:
            return -math.inf
        geom, f = settled
        supported = edge_support(field.smoothed, geom.points - field.origin_px, geom.normals,
                                 np.float32(level), contrast)
        support = float(np.count_nonzero(supported)) / supported.shape[0]
        return support - AREA_WEIGHT * abs(math.log(max(f.area, 1e-9) / max(area_px, 1e-9)))

    def _from_unmoved(
        self, t: _Target, frame: np.ndarray, roi: np.ndarray,
        first: tuple[np.ndarray, ForceField, EvolveResult], predicted: tuple[float, float, float],
        deadline_s: float | None, limit: int | None, total: int,
    ) -> tuple[np.ndarray, ForceField, EvolveResult, int]:
        """The contour evolved from the prediction (``first``: q, field, result), or, when
        that one is doubtful, the one evolved from where the target was if it sits better.

        A target that turns back (a probe's jerk, a breath's turn) lies about twice its last
        move from the prediction: a contour part started that far inside the target sees
        its outer ring inside the blurred rim, takes that for the outside and settles there,
        on a part of the target, with edges enough. Started from where the target was, it is
        half as far off. Doubtful: not settled, its area off the predicted one by
        AREA_RATE_FULL, or its centroid off the prediction by half the prediction's own
        move (a turn). Iterations count for both; a second evolution cut by the budget
        leaves the first result, stopped by the budget (a replay cuts it at the same
        iteration, ``limit``)."""
        q1, field1, res1 = first
        px, py, ratio = predicted
        area_px = t.area * ratio * ratio
        moved_px = math.hypot(px - t.last_centre[0], py - t.last_centre[1])
        settled1 = self._settled(res1)
        if settled1 is not None:
            f1 = settled1[1]
            turned = math.hypot(f1.cx - px, f1.cy - py) >= max(TURN_MIN_PX, 0.5 * moved_px)
            area_log1 = abs(math.log(max(f1.area, 1e-9) / max(area_px, 1e-9)))
            if not turned and area_log1 <= AREA_RATE_FULL:
                return q1, field1, res1, total
        # one level for both: the one taken where the target was (the nearer start)
        return self._evolve_again(t, frame, roi, first, settled1, (t.q, t.geom), area_px,
                                  deadline_s, limit, total, local=True, level=None)

    def _levels_inside(
        self, t: _Target, frame: np.ndarray, roi: np.ndarray,
        first: tuple[np.ndarray, ForceField, EvolveResult], area_px: float,
        deadline_s: float | None, limit: int | None, total: int,
    ) -> tuple[np.ndarray, ForceField, EvolveResult, int]:
        """The contour evolved on per-point levels (``first``: q, field, result), or, when an
        arc of it crosses those levels but not the contour's median one (LEVELS_GAP more of
        the contour in one arc without an edge at the median), the one evolved again from it
        on the window's class levels, if it sits better.

        After a miss of the prediction a contour part left inside the target takes the
        blurred rim, a few px out, for the outside: its own level drops and it settles there
        with edges at it, on a part of the target (sample01 at 23 px a frame: 5.5 px off,
        area -12 %). The window's two classes (Otsu) know the target's inside from the
        tissue around it and push that part out. Only after a move of SECOND_START_PX or
        more; iterations and the budget as in ``_from_unmoved``."""
        q1, field1, res1 = first
        settled1 = self._settled(res1)
        if settled1 is None or (limit is not None and limit <= total):
            return q1, field1, res1, total
        geom = settled1[0]
        inside, outside = edge_profiles(field1.smoothed, geom.points - field1.origin_px,
                                        geom.normals)
        level = field1.region_offset / field1.region_gain
        own = hidden_arc(crossings(inside, outside, level, t.contrast_ref))
        med = upper_median(level)
        one = hidden_arc(crossings(inside, outside, med, t.contrast_ref))
        if one - own < LEVELS_GAP:
            return q1, field1, res1, total
        return self._evolve_again(t, frame, roi, first, settled1, (res1.q, geom), area_px,
                                  deadline_s, limit, total, local=False, level=med)

    def _evolve_again(
        self, t: _Target, frame: np.ndarray, roi: np.ndarray,
        first: tuple[np.ndarray, ForceField, EvolveResult],
        settled1: tuple[Geometry, ShapeFeatures] | None, start: tuple[np.ndarray, Geometry],
        area_px: float, deadline_s: float | None, limit: int | None, total: int, *,
        local: bool, level: float | None,
    ) -> tuple[np.ndarray, ForceField, EvolveResult, int]:
        """``first`` (q, field, result; ``settled1`` its ``_settled``), or the contour evolved
        again from ``start`` (q and its geometry) when that one sits better by the start
        score at ``level`` (None: the median of the new field's per-point levels), by
        SECOND_MARGIN. ``local``: per-point levels with the rise floor, re-taken as the
        contour moves; else the window's class levels. The iterations count on ``total``;
        cut by the budget (or a replay's ``limit``), the frame keeps the first result,
        stopped by the budget."""
        q1, field1, res1 = first
        if limit is not None and limit <= total:
            return q1, field1, res1, total
        p = self.params
        q0, geom = start
        x0, y0, x1, y1 = self._window(geom.points, frame.shape, 1)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return q1, field1, res1, total
        floor = None if not local or t.rise_ref is None else RISE_FLOOR * t.rise_ref
        field = force_field(
            frame[y0:y1, x0:x1],
            None if self._inside_area(x0, y0, x1, y1) else roi[y0:y1, x0:x1],
            geom.points - (x0, y0), geom.normals, geom.speed, (x0, y0), p.potential,
            local=local, rise_floor=floor,
        )  # fmt: skip
        iters = p.max_iterations if limit is None else min(p.max_iterations, limit - total)
        res = evolve(
            q0, field, p.design, max_iterations=iters, tolerance_px=p.tolerance_px,
            window=p.window, deadline_s=deadline_s, ops=self._ops,
            relevel_px=p.relevel_px if local else None,
        )  # fmt: skip
        total += res.iterations
        if res.stop == STOP_BUDGET or (limit is not None and total >= limit
                                       and res.stop != STOP_CONVERGED):
            return q1, field1, replace(res1, stop=STOP_BUDGET), total
        if level is None:
            level = upper_median(field.region_offset / field.region_gain)
        score1 = self._start_score(settled1, field1, level, t.contrast_ref, area_px)
        score2 = self._start_score(self._settled(res), field, level, t.contrast_ref, area_px)
        if score2 > score1 + SECOND_MARGIN:
            return res.q, field, res, total
        return q1, field1, res1, total

    def _window(
        self, pts: np.ndarray, shape: tuple[int, int], grow: int = 1
    ) -> tuple[int, int, int, int]:
        """The window the contour ``pts`` needs: its bounding box plus the margin and the
        filters' reach."""
        p = self.params
        pad = (
            grow * p.window_margin_px
            + p.potential.speckle_radius_px
            + int(3 * p.potential.gaussian_sigma_px)
        )
        (lo_x, lo_y), (hi_x, hi_y) = np.minimum.reduce(pts), np.maximum.reduce(pts)
        x0 = max(math.floor(lo_x) - pad, 0)
        y0 = max(math.floor(lo_y) - pad, 0)
        x1 = min(math.ceil(hi_x) + pad + 1, shape[1])
        y1 = min(math.ceil(hi_y) + pad + 1, shape[0])
        return x0, y0, x1, y1

    def _features(self, q: np.ndarray, geom: Geometry) -> ShapeFeatures:
        """Exact features, from the contour's points when they are enough (N > 4h) for the
        trapezoid rule to be exact, else from the descriptors' own tables."""
        d = self.params.design
        if d.points > 4 * d.harmonics:
            pts = geom.points
            return features_from_moments(*sampled_moments(pts[:, 0], pts[:, 1], geom.dy_du))
        return features(q)

    def _inside_area(self, x0: int, y0: int, x1: int, y1: int) -> bool:
        """True when the window [x0, x1) x [y0, y1) lies wholly on the image area."""
        depth = self._roi_depth
        if depth is None:
            return False
        reach = math.hypot(x1 - x0, y1 - y0) / 2 + 1.0
        return bool(depth[(y0 + y1) // 2, (x0 + x1) // 2] > reach)

    def _step_one(
        self, t: _Target, frame: np.ndarray, roi: np.ndarray, deadline_s: float | None,
        limit: int | None = None,
    ) -> TargetResult:
        p = self.params
        if t.status == STATUS_LOST:
            if p.reacquire and t.guard.blocked:
                return self._lost(t, t.guard.blocked)
            if p.reacquire and self.defer_reacquire:
                self.reacquire_wanted.add(t.target_id)
                return self._lost(t, "lost: re-acquisition under way")
            if p.reacquire:
                return self._reacquire(t, frame, roi)
            return self._lost(t, "lost")
        t0 = time.perf_counter()
        q, geom = t.q, t.geom
        px, py, ratio = t.last_centre[0], t.last_centre[1], 1.0
        if not t.fresh and t.motion is not None:
            # start where the target will be: the contour moved by the predicted motion
            m = t.motion
            px, py, ratio = m.predicted()
            if px != m.cx_px or py != m.cy_px or ratio != 1.0:
                q = moved(q, m.cx_px, m.cy_px, px - m.cx_px, py - m.cy_px, ratio)
                geom = geometry(q, self._ops)
        if t.found_on is not None:
            shift = self._followed(t, frame, q, geom.points)
            t.found_on = None
            if shift is not None:
                q = moved(q, px, py, shift[0], shift[1], 1.0)
                geom = geometry(q, self._ops)
                px, py = px + shift[0], py + shift[1]
        # a fresh contour (just acquired) gets a wider window and a few rounds, each with
        # the inside/outside levels re-measured on the contour of the round before
        rounds, grow = (p.acquire_rounds, 3) if t.fresh else (1, 1)
        q_placed, area_placed = q, t.area
        placed_q: np.ndarray | None = None  # the region as found, when refined (seeded)
        iters = p.first_frame_iterations if t.fresh else p.max_iterations
        t_pre = 0.0
        total = 0  # iterations over the rounds (what ``iterations`` reports)
        for k in range(rounds):
            ta = time.perf_counter()
            if k:
                geom = geometry(q, self._ops)
            x0, y0, x1, y1 = self._window(geom.points, frame.shape, grow)
            if x1 - x0 < 8 or y1 - y0 < 8:
                return self._mark_lost(t, "contour left the frame")
            win = frame[y0:y1, x0:x1]
            field = force_field(
                win,
                None if self._inside_area(x0, y0, x1, y1) else roi[y0:y1, x0:x1],
                geom.points - (x0, y0),
                geom.normals,
                geom.speed,
                (x0, y0),
                p.potential,
                # a contour just placed from an ellipse or polygon may lie well inside or
                # outside the target: its first round takes the window's class levels
                local=not t.fresh or k > 0 or t.seeded,
                rise_floor=None if t.fresh or t.rise_ref is None else RISE_FLOOR * t.rise_ref,
            )
            t_pre += time.perf_counter() - ta
            res = evolve(
                q,
                field,
                p.design,
                max_iterations=iters if limit is None else min(iters, limit - total),
                tolerance_px=p.tolerance_px,
                window=p.window,
                deadline_s=deadline_s,
                ops=self._ops,
                relevel_px=None if t.fresh else p.relevel_px,
            )
            total += res.iterations
            if limit is not None and total >= limit and res.stop != STOP_CONVERGED:
                res = replace(res, stop=STOP_BUDGET)  # cut where the recorded budget cut it
            q = res.q
            if res.stop == STOP_BUDGET or not np.isfinite(q).all():
                break
        moved_px = math.hypot(px - t.last_centre[0], py - t.last_centre[1])
        if not t.fresh and moved_px >= SECOND_START_PX and res.stop != STOP_BUDGET:
            q, field, res, total = self._from_unmoved(
                t, frame, roi, (q, field, res), (px, py, ratio), deadline_s, limit, total)
            if res.stop == STOP_CONVERGED:
                q, field, res, total = self._levels_inside(
                    t, frame, roi, (q, field, res), t.area * ratio * ratio, deadline_s, limit,
                    total)  # fmt: skip
        res = replace(res, iterations=total)
        if t.fresh and t.seeded and np.isfinite(q).all():
            # a region found in the image lies on its edges already: a refinement that grows
            # it much has spilled into a touching dark neighbour; keep the region as found
            try:
                grown = features(q).area / max(area_placed, 1e-9)
            except ValueError:  # collapsed: judged below
                grown = 1.0
            if grown > SEEDED_GROWTH:
                q = q_placed
            else:
                placed_q = q_placed
        t1 = t0 + t_pre
        t2 = time.perf_counter()
        contrast = 2.0 * field.delta
        if t.fresh and t.contrast_ref <= 0.0:
            # the contrast of the first acquisition stays the reference through losses: a
            # re-acquisition in plain speckle must not set a reference of its own
            t.contrast_ref = contrast
        if contrast < p.min_contrast_fraction * t.contrast_ref:
            return self._mark_lost(
                t,
                f"{RETRY_REASONS[1]} to {contrast / t.contrast_ref:.0%} of its acquisition",
                res.iterations,
                res.stop,
            )
        reason = ""
        if not np.isfinite(q).all():
            return self._mark_lost(t, "contour diverged")
        geom = geometry(q, self._ops)
        ox, oy = field.origin_px
        inside, outside = edge_profiles(field.smoothed, geom.points - (ox, oy), geom.normals)
        level = field.region_offset / field.region_gain
        step_ref = contrast if t.fresh else t.contrast_ref
        supported = crossings(inside, outside, level, step_ref)
        hidden_one = hidden_arc(crossings(inside, outside, upper_median(level), step_ref))
        support = float(np.count_nonzero(supported)) / supported.shape[0]
        gap = gap_direction(supported, geom.normals)
        opposed = opposed_gap(supported, geom.normals)
        placed = None if placed_q is None else self._placed_reference(placed_q, geom, supported)
        # the speckle's spread outside the contour where it settled: with the contrast, how
        # well this image places an edge (the quality's size factor)
        noise = ring_noise(field.smoothed, geom.points - (ox, oy), geom.normals, field.ring_px)
        speed = geom.speed
        rise = field.rise  # per point of this contour, where its levels were last taken
        if speed.max() > p.max_spacing_ratio * max(speed.min(), 1e-9):
            # points bunched up (spacing follows the speed |dC/du|): re-parametrise by arc
            # length (thesis step 5); each point's contrast goes along to the point now
            # where it was (the next frame's rise floor), when the contour kept its way round
            if rise is not None and signed_area(q) > 0:
                rise = carried_to_even(rise, geom.points)
            else:
                rise = None
            q = resample_descriptors(q, p.design.points)
            geom = geometry(q, self._ops)
        contour = geom.points
        try:
            f = self._features(q, geom)
        except ValueError:
            return self._mark_lost(t, "contour collapsed")
        t3 = time.perf_counter()
        self.timings.preprocess_ms += (t1 - t0) * 1e3
        self.timings.evolve_ms += (t2 - t1) * 1e3
        self.timings.features_ms += (t3 - t2) * 1e3
        # ---- loss detection
        ratio = f.area / max(t.area, 1e-9)
        size_jump = f.area / t.size_ref if t.size_ref > 0 else 1.0
        if f.area < p.min_area_px:
            reason = f"area {f.area:.0f} px below {p.min_area_px:g}"
        elif t.fresh and not 1 / p.reacquire_size_factor <= size_jump <= p.reacquire_size_factor:
            # re-acquired, but not at the size the target had: most likely with a neighbour
            # that merged with it (the usual cause of the loss)
            reason = f"{SIZE_REFUSED} x{size_jump:.2f} the target's size"
        elif not t.fresh and (ratio > p.loss_area_factor or ratio < 1 / p.loss_area_factor):
            # most often the contour spilling into a touching dark neighbour (or shrinking
            # away from a bright one): hold the target where the motion predicts it instead,
            # not valid, and give up only when it persists
            return self._hold(t, f"area changed x{ratio:.2f} in one frame", res, support)
        else:
            outside = 1.0 - inside_fraction(contour, roi, self._roi_depth)
            if outside > p.max_outside_fraction:
                reason = f"contour left the image area ({outside:.0%} outside)"
            elif not simple_star(geom, f.cx, f.cy) and self_intersects(contour[::8]):
                reason = "contour intersects itself"
        if reason:
            return self._mark_lost(t, reason, iterations=res.iterations, stop=res.stop)
        t.held = 0
        if res.stop == STOP_CONVERGED:
            t.unconverged = 0
        else:
            t.unconverged += 1
            if t.unconverged >= p.max_unconverged_frames:
                return self._mark_lost(
                    t, f"no convergence for {t.unconverged} frames", res.iterations, res.stop
                )
        area_before, fresh = t.area, t.fresh
        if t.fresh or t.motion is None:
            t.motion = MotionState.start(f.cx, f.cy, f.area)
        else:
            t.motion.update(f.cx, f.cy, f.area)
        if t.fresh:
            t.guard.tracked()
        t.q, t.area, t.fresh, t.status = q, f.area, False, STATUS_TRACKING
        t.geom = geom
        t.last_centre = (f.cx, f.cy)
        # a contour stopped by the budget or the iteration cap carries on to the next frame,
        # but only a converged one is published as valid (fail safe)
        touching = field.anchor is not None and np.count_nonzero(field.anchor) >= TOUCH_POINTS
        # the area when a neighbour began to touch, kept until it has stopped touching for a
        # few frames (the anchored points come and go with the speckle)
        t.untouched = 0 if touching else t.untouched + 1
        # ... and back at that area: a contour that swallowed the neighbour whole has no
        # anchored points left, but stays that much larger
        if t.untouched > TOUCH_RELEASE_FRAMES and f.area <= 1.03 * t.touch_area:
            t.touch_area, t.touch_ref = 0.0, None
        elif touching and t.touch_area <= 0.0:
            known = t.size_ref > 0 and not fresh and t.trusted is not None
            t.touch_area = t.size_ref if known else f.area
            t.touch_ref = t.trusted if known else (f.cx, f.cy, geom.points)
        # the centroid's miss: of the prediction, or on the first frame of the region as found
        miss = (f.cx - px, f.cy - py) if placed is None else (f.cx - placed[0], f.cy - placed[1])
        area_rate = self._area_rate(t, fresh, f.area, area_before * ratio * ratio)
        evidence = Evidence(
            support=support,
            creep_px=res.displacement_px,
            tolerance_px=p.tolerance_px,
            # a fresh contour (just acquired) has no prediction to miss
            miss_px=0.0 if fresh else math.hypot(f.cx - px, f.cy - py),
            size_px=math.sqrt(f.area),
            area_rate=area_rate,
            contrast_ratio=1.0 if fresh else contrast / max(t.contrast_ref, 1e-9),
            touch_growth=f.area / t.touch_area if t.touch_area > 0 else 1.0,
            cnr=contrast / max(noise, 1e-9),
            size_ref_px=math.sqrt(t.size_ref) if t.size_ref > 0 else math.inf,
            pull_px=self._pull_px(t, fresh, gap, *miss, geom.points, f.area, placed),
            touch_drift_px=touch_drift_px(t.touch_ref, f.cx, f.cy, geom.points, gap),
            opposed=opposed,
            hidden=hidden_arc(supported),
            hidden_one=hidden_one,
            rough=roughness(q),
            grain_px=self._grain_px(t, fresh, frame, field, geom.points),
        )
        qual = quality(evidence)
        converged = res.stop == STOP_CONVERGED
        valid = converged and qual >= p.min_quality
        spilled = t.touch_area > 0 and f.area > 1.03 * t.touch_area
        t.low_quality = t.low_quality + 1 if spilled and qual < p.min_quality else 0
        if t.low_quality > p.max_unconverged_frames:
            # spilled into a touching neighbour for long: start again from the image (the
            # acquisition parts neighbours at their waist; re-acquisition checks the size)
            t.low_quality = 0
            return self._mark_lost(
                t, f"grown into a touching neighbour for {p.max_unconverged_frames + 1} frames",
                res.iterations, res.stop,
            )  # fmt: skip
        if t.jump_area > 0 and t.jump_frames > PULL_LATCH_FRAMES:
            # still away from the last valid frame's area after that long: the contour kept
            # the neighbour it took in; start again from the image (re-acquisition refuses a
            # region not of the target's size)
            jumped, t.jump_area = f.area / t.jump_area, 0.0
            return self._mark_lost(
                t, f"area x{jumped:.2f} the last valid frame's for {PULL_LATCH_FRAMES} frames",
                res.iterations, res.stop,
            )  # fmt: skip
        if t.latch is not None and t.latch.frames > PULL_LATCH_FRAMES:
            # still drawn toward the arc without an edge after that long: the contour took
            # the neighbour there (no frame of it was trusted); start again from the image,
            # whose re-acquisition refuses a region not of the target's size
            pulled, t.latch = t.latch.peak_px, None
            return self._mark_lost(
                t, f"drawn {pulled:.1f} px toward an arc without an edge for "
                f"{PULL_LATCH_FRAMES} frames", res.iterations, res.stop,
            )  # fmt: skip
        if valid:
            t.size_ref = f.area
            t.trusted = (f.cx, f.cy, geom.points)
            t.rise_ref = rise
        if not converged:
            why = f"not converged (stopped by {res.stop})"
        elif not valid:
            name, value = weakest(evidence)
            why = (f"quality {qual:.2f} below {p.min_quality:g}: {FACTOR_MEANINGS[name]} "
                   f"({name} {value:.2f}, edge support {support:.0%})")
        else:
            why = ""
        f, contour = self._published(f, geom, field)
        return TargetResult(
            t.target_id,
            STATUS_TRACKING,
            valid,
            f,
            q,
            contour,
            res.iterations,
            res.stop,
            why,
            qual,
            support,
        )

    def _placed_reference(
        self, q_placed: np.ndarray, geom: Geometry, supported: np.ndarray
    ) -> tuple[float, float, np.ndarray] | None:
        """The region found in the image, moved out along its normals by the refinement's
        growth where the refined contour has an edge across it (the median): what the first
        frame's refinement should have made of it where nothing spilled. The acquisition's
        threshold sets the region a little inside the edge all round, so a good refinement
        grows it evenly and leaves its centroid in place; the reference (centroid, points)
        of the first frame's pull toward an unsupported arc."""
        if np.count_nonzero(supported) < supported.shape[0] // 4:
            return None
        try:
            fp = features(q_placed)
        except ValueError:
            return None
        g0 = geometry(q_placed, self._ops)
        # the same parameter's point before and after: how far out the refinement moved it
        grow_px = np.einsum("ij,ij->i", geom.points - g0.points, g0.normals)
        pts = g0.points + float(np.median(grow_px[supported])) * g0.normals
        return fp.cx, fp.cy, pts

    def _followed(self, t: _Target, frame: np.ndarray, q: np.ndarray, points: np.ndarray
                  ) -> tuple[float, float] | None:
        """Where the region adopted from an earlier frame (``found_on``: the worker's result
        comes frames later) is on this one (``follow.displacement_px``): its shift, or None
        to start where it is. A frame after (an acquisition in the step before, a seed on
        the frame before) the first refinement's wider window catches it; a shift onto
        another target (a dark region much like it, within reach) is not taken."""
        found = t.found_on
        assert found is not None
        lag = self._steps - t.found_steps  # 1: no frame stepped through since
        if lag == 1 and found is not self._last_frame:
            lag = 0  # nor was its own (no target while it ran): how many, unknown
        if lag == 1 or found is frame or found.shape != frame.shape:
            return None
        reach = FOLLOW_SEARCH_PX if lag == 0 else FOLLOW_PX_PER_FRAME * lag
        shift = displacement_px(found, frame, points, min(reach, FOLLOW_SEARCH_PX))
        if shift is None or math.hypot(*shift) < 1.0:
            return None
        others = list(self._others(t.target_id))
        if others and overlap_fraction(moved(q, 0.0, 0.0, *shift, 1.0), others) > (
            MAX_ADOPT_OVERLAP
        ):
            return None
        return shift

    @staticmethod
    def _grain_px(
        t: _Target, fresh: bool, frame: np.ndarray, field: ForceField, points: np.ndarray
    ) -> float:
        """The speckle grain around the target, measured on its first frame and again every
        GRAIN_EVERY_FRAMES (it is the scanner's resolution at that depth and the pixel
        spacing, which change with a setting, not from frame to frame; 0.1-0.25 ms)."""
        t.grain_age += 1
        if fresh or t.grain_age >= GRAIN_EVERY_FRAMES:
            ox, oy = field.origin_px
            h, w = field.smoothed.shape
            t.grain_px = speckle_grain_px(frame[oy:oy + h, ox:ox + w], points - (ox, oy))
            t.grain_age = 0
        return t.grain_px

    @staticmethod
    def _area_rate(t: _Target, fresh: bool, area: float, predicted: float) -> float:
        """|log| of the area against the predicted one, or, after a jump (AREA_JUMP) until
        the area is back within AREA_RATE_FULL of it, against the last valid frame's area
        where that rate is larger (the state kept in ``t``)."""
        if fresh:
            t.jump_area, t.jump_frames = 0.0, 0
            return 0.0
        rate = abs(math.log(area / max(predicted, 1e-9)))
        if t.jump_area <= 0 and rate > AREA_JUMP and t.size_ref > 0:
            t.jump_area, t.jump_frames = t.size_ref, 0
        if t.jump_area > 0:
            off = abs(math.log(area / t.jump_area))
            if off <= AREA_RATE_FULL:
                t.jump_area, t.jump_frames = 0.0, 0
            else:
                t.jump_frames += 1
                rate = max(rate, off)
        return rate

    @staticmethod
    def _pull_px(
        t: _Target, fresh: bool, gap: tuple[float, float, float], mx_px: float, my_px: float,
        points: np.ndarray, area_px: float,
        placed: tuple[float, float, np.ndarray] | None = None,
    ) -> float:
        """The centroid's pull toward the unsupported arc (px, the quality's pull factor):
        this frame's miss toward it, or while latched how much farther the centroid is from
        the far side than when last trusted. On the first frame after acquisition from the
        image the miss is the refinement's shift of the region as found (``placed``): a
        refinement that slid into a touching neighbour moves the centroid toward it, and the
        region as found is the trail until a frame is trusted."""
        ux, uy, reach = gap
        toward = max(mx_px * ux + my_px * uy, 0.0)  # the miss toward the arc (px)
        now = toward * reach
        if fresh or t.trusted is None:
            # (re-)acquired: the trail starts again at this frame if it is valid
            t.latch, t.trusted = None, None
            if not fresh or placed is None:
                return 0.0
            # on the frame the region was found on nothing moved and nothing was predicted:
            # a shift of the centroid toward the part without an edge is the refinement's
            # slide, however spread that part is (valid first frames on the benches shift
            # under 1.1 px; ones slid into a neighbour 2.5-3 px, which the spread halves)
            now = toward if reach > 0.0 else 0.0
            if now > PULL_LATCH_PX:
                cx0, cy0, pts0 = placed
                t.trusted = placed
                t.latch = PullLatch(ux, uy, reach_from_far_side(cx0, cy0, pts0, ux, uy))
                t.latch.peak_px = now
            return now
        if math.hypot(mx_px, my_px) > PULL_MAX_MISS * math.sqrt(area_px):
            # a miss this large is the target's own motion the prediction did not know yet
            # (the first frame after acquisition) or a jump: a spill moves a centroid less
            now = 0.0
        if t.latch is None and now > PULL_LATCH_PX:
            cx0, cy0, pts0 = t.trusted
            t.latch = PullLatch(ux, uy, reach_from_far_side(cx0, cy0, pts0, ux, uy))
        if t.latch is None:
            return now
        la = t.latch
        la.frames += 1
        drift = la.drift_px(t.last_centre[0], t.last_centre[1], points)
        # a pull fades over a few frames: the prediction follows the contour after it
        la.peak_px = max(la.peak_px - PULL_DECAY_PX, now, drift)
        if la.peak_px < PULL_RELEASE_PX:
            # back on the target's far side: what it covers now is the target, grown since
            # the neighbour began to touch (a spill is judged against this area from now on)
            t.latch = None
            if t.touch_area > 0.0:
                t.touch_area = max(t.touch_area, area_px)
        return la.peak_px

    def _published(
        self, f: ShapeFeatures, geom: Geometry, field: ForceField
    ) -> tuple[ShapeFeatures, np.ndarray]:
        """The features and contour published: the contour moved out by the blur's inset of
        a curved edge (``edgebias``), sigma measured on this frame. The state keeps the
        contour as evolved (the next frame starts where the intensity put it)."""
        if field.smoothed is None or self.params.design.points <= 4 * self.params.design.harmonics:
            return f, geom.points
        sigma = edge_sigma_px(field.smoothed, geom.points - field.origin_px, geom.normals)
        if not math.isfinite(sigma):
            return f, geom.points
        pts, dy_du = corrected_contour(geom.points, geom.normals, geom.speed, geom.dy_du, sigma)
        try:
            return features_from_moments(*sampled_moments(pts[:, 0], pts[:, 1], dy_du)), pts
        except ValueError:
            return f, geom.points

    def _hold(self, t: _Target, why: str, res, support: float) -> TargetResult:
        """Refuse this frame's contour: the state coasts on the prediction, not valid."""
        t.held += 1
        if t.held > self.params.max_unconverged_frames:
            return self._mark_lost(t, f"{why}, for {t.held} frames", res.iterations, res.stop)
        if t.motion is not None:
            m = t.motion
            px, py, ratio = m.predicted()
            t.q = moved(t.q, m.cx_px, m.cy_px, px - m.cx_px, py - m.cy_px, ratio)
            t.geom = geometry(t.q, self._ops)
            m.coast()
            t.last_centre = (m.cx_px, m.cy_px)
        return TargetResult(
            t.target_id, STATUS_TRACKING, False, None, None, None, res.iterations, res.stop,
            f"held: {why}", 0.0, support,
        )  # fmt: skip

    def _mark_lost(
        self, t: _Target, reason: str, iterations: int = 0, stop: str = ""
    ) -> TargetResult:
        if t.fresh and not reason.startswith(RETRY_REASONS):
            # lost on its first frame: the same bad start again and again stops re-acquiring
            # (not a region refused for its size or faint contrast: the neighbour moves on,
            # the target comes back)
            t.guard.lost_fresh(reason)
        t.status = STATUS_LOST
        return TargetResult(
            t.target_id, STATUS_LOST, False, None, None, None, iterations, stop, reason
        )

    def _lost(self, t: _Target, reason: str) -> TargetResult:
        return TargetResult(t.target_id, STATUS_LOST, False, None, None, None, 0, "", reason)

    def _reacquire(self, t: _Target, frame: np.ndarray, roi: np.ndarray) -> TargetResult:
        """Re-acquire a lost target here, in the step (see ``reacquire_job`` for the window)."""
        job = self.reacquire_job(t.target_id, frame)
        assert job is not None
        tid, acq = self.adopt(job, compute_acquisition(job))
        if tid is None:
            return self._lost(t, acq.reason)
        return TargetResult(
            t.target_id, STATUS_ACQUIRING, False, None, t.q, None, 0, "", "re-acquired"
        )


def _same(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> bool:
    """The same contours (the same objects: a target's q is replaced, never changed in place)."""
    return len(a) == len(b) and all(x is y for x, y in zip(a, b, strict=True))
