"""The seam between the pure tracker and the daemon: config in, TargetFeatures (px and mm) out.

Both ``sonotrackd replay`` and the real-time service use this class, so they give the same
numbers for the same frames. The configuration becomes the tracker's parameters here and only
here (``snake_design``, ``track_params``); the features come out named by ``features.FEATURES``.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from daemon.config import Settings, SnakeConfig
from daemon.errors import ConfigError
from daemon.features import FEATURES, TargetFeatures, TargetStatus
from daemon.frames import Frame
from daemon.tracker.acquire import AcquireParams
from daemon.tracker.dynamics import SnakeDesign, design_snake
from daemon.tracker.imagearea import area_origin
from daemon.tracker.moments import to_mm
from daemon.tracker.potentials import PotentialParams
from daemon.tracker.tracker import (
    AcquireJob,
    AcquireOutcome,
    FrameShapeError,
    MultiTracker,
    TargetResult,
    TrackParams,
)

log = logging.getLogger(__name__)


def snake_design(s: SnakeConfig) -> SnakeDesign:
    """The snake's derived physical parameters and matrices (raises DesignError)."""
    return design_snake(
        harmonics=s.harmonics,
        points=s.points,
        alpha=s.alpha,
        beta=s.beta,
        sensitivity=s.sensitivity,
        rho=s.rho,
        balloon_sign=-1.0 if s.balloon == "expand" else 1.0,
        p=s.p,
        force_norm=s.force_norm,
        base_harmonics=s.base_harmonics,
        base_points=s.base_points,
        dt=s.dt,
    )


def track_params(settings: Settings) -> TrackParams:
    """The tracker's parameters from a validated configuration.

    Harmonics and points are read once, into the design; acquisition takes them from there.
    """
    s, pre, pot, trk = settings.snake, settings.preprocess, settings.potential, settings.tracking
    design = snake_design(s)
    potential = PotentialParams(
        speckle_filter=pre.speckle_filter,
        speckle_radius_px=pre.speckle_radius_px,
        gaussian_sigma_px=pre.gaussian_sigma_px,
        w_roi=pot.w_roi,
        w_line=pot.w_line,
        w_edge=pot.w_edge,
        w_term=pot.w_term,
        w_region=pot.w_region,
        region_level=pot.region_level,
        local_levels=pot.local_levels,
        bright=settings.target.polarity == "bright",
    )
    acq = AcquireParams(
        harmonics=design.harmonics,
        points=design.points,
        otsu_levels=trk.otsu_levels,
        morph_radius_px=trk.morph_radius_px,
        min_area_px=trk.min_area_px,
    )
    roi = settings.roi
    return TrackParams(
        design=design,
        potential=potential,
        acquire=acq,
        max_iterations=s.max_iterations,
        first_frame_iterations=max(2 * s.max_iterations, 200),
        tolerance_px=s.tolerance_px,
        window=s.convergence_window,
        window_margin_px=trk.window_margin_px,
        loss_area_factor=trk.loss_area_factor,
        max_unconverged_frames=trk.max_unconverged_frames,
        min_area_px=trk.min_area_px,
        reacquire=trk.reacquire,
        roi_polygon=tuple(roi.polygon) if roi.mode == "polygon" and roi.polygon else None,
        roi_margin_px=roi.margin_px,
        min_quality=trk.min_quality,
    )


class TrackingPipeline:
    """Tracks the configured targets through frames and reports calibrated features."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.tracker = MultiTracker(track_params(settings))
        self.profile = settings.calibration.active
        self.timings_ms: dict[str, float] = {"preprocess": 0.0, "evolve": 0.0, "features": 0.0}
        self._image_origin: tuple[float, float] = (0.0, 0.0)
        self._roi_seen: np.ndarray | None = None

    # ---------------------------------------------------------------- configuration
    @property
    def targets(self) -> list[int]:
        return self.tracker.target_ids

    def select_profile(self, name: str) -> None:
        if name not in self.settings.calibration.profiles:
            raise ConfigError(
                f"calibration profile {name!r} does not exist "
                f"(have {sorted(self.settings.calibration.profiles)})"
            )
        self.profile = name

    def reconfigure(self, settings: Settings) -> None:
        """New parameters, same targets (their contours carry over)."""
        self.use_prepared(settings, self.prepare(settings))

    def prepare(self, settings: Settings) -> MultiTracker:
        """A tracker with the new parameters (the slow part of a reconfiguration, which may
        run off the loop; raises DesignError); ``use_prepared`` then takes it in."""
        return MultiTracker(track_params(settings))

    def use_prepared(self, settings: Settings, tracker: MultiTracker) -> None:
        """Take a prepared tracker in (cheap, on the loop): same targets, new parameters."""
        old = self.tracker
        self.settings = settings
        tracker.defer_reacquire = old.defer_reacquire
        tracker.adopt_targets(old)
        self.tracker = tracker
        if self.profile not in settings.calibration.profiles:
            self.profile = settings.calibration.active

    # ---------------------------------------------------------------- commands
    def acquire_seed(
        self, image: np.ndarray, x_px: float, y_px: float, target_id: int | None = None
    ) -> TargetFeatures:
        tid, acq = self.tracker.acquire_seed(image, (x_px, y_px), target_id)
        if tid is None:
            return TargetFeatures(
                target_id=-1 if target_id is None else target_id,
                status=TargetStatus.IDLE,
                valid=False,
                reason=f"not acquired: {acq.reason}",
            )
        return TargetFeatures(tid, TargetStatus.ACQUIRING, False, reason="acquired")

    def acquire_ellipse(
        self,
        image: np.ndarray | None,
        cx_px: float,
        cy_px: float,
        a_px: float,
        b_px: float,
        theta_deg: float,
        target_id: int | None = None,
    ) -> TargetFeatures:
        tid = self.tracker.acquire_ellipse(cx_px, cy_px, a_px, b_px, theta_deg, target_id)
        return TargetFeatures(tid, TargetStatus.ACQUIRING, False, reason="acquired")

    def acquire_polygon(self, polygon: np.ndarray, target_id: int | None = None
                        ) -> TargetFeatures:
        """A target from a polygon (frame px), e.g. a configured initial target."""
        tid = self.tracker.acquire_polygon(polygon, target_id)
        return TargetFeatures(tid, TargetStatus.ACQUIRING, False, reason="acquired")

    def auto_acquire(self, image: np.ndarray) -> TargetFeatures | None:
        """The darkest plausible region nearest the image centre; None when none is found."""
        tid, acq = self.tracker.acquire_seed(image, None)
        if tid is None:
            log.debug("auto-acquisition: %s", acq.reason)
            return None
        return TargetFeatures(tid, TargetStatus.ACQUIRING, False, reason="acquired")

    def release(self, target_id: int | None = None) -> None:
        self.tracker.release(target_id)

    # ---------------------------------------------------------------- acquisitions off the loop
    @property
    def defer_reacquire(self) -> bool:
        return self.tracker.defer_reacquire

    @defer_reacquire.setter
    def defer_reacquire(self, on: bool) -> None:
        self.tracker.defer_reacquire = on

    def seed_job(self, image: np.ndarray, seed_xy: tuple[float, float] | None,
                 target_id: int | None = None) -> AcquireJob:
        """An acquisition (at a seed, or None: automatic) as a job for a worker."""
        return self.tracker.seed_job(image, seed_xy, target_id)

    def reacquire_job(self, target_id: int, image: np.ndarray) -> AcquireJob | None:
        return self.tracker.reacquire_job(target_id, image)

    def take_reacquire_wanted(self) -> list[int]:
        """The lost targets the last frame wanted re-acquired (and forget them)."""
        wanted = sorted(self.tracker.reacquire_wanted)
        self.tracker.reacquire_wanted.clear()
        return wanted

    def adopt(self, job: AcquireJob, outcome: AcquireOutcome) -> TargetFeatures:
        """Apply a job's outcome computed elsewhere; what it gave, as ``acquire_seed`` says."""
        tid, acq = self.tracker.adopt(job, outcome)
        if tid is None:
            return TargetFeatures(
                target_id=-1 if job.target_id is None else job.target_id,
                status=TargetStatus.IDLE,
                valid=False,
                reason=f"not acquired: {acq.reason}",
            )
        return TargetFeatures(tid, TargetStatus.ACQUIRING, False, reason="acquired")

    # ---------------------------------------------------------------- frames
    def process(
        self, frame: Frame, budget_s: float | None = None, with_contour: bool = True,
        iteration_limits: dict[int, int] | None = None,
    ) -> tuple[TargetFeatures, ...]:
        """Track every target in the frame. A bad frame gives invalid targets, never raises.
        ``iteration_limits``: targets cut after that many iterations (a replay of a recorded
        budget cut, see ``MultiTracker.step``)."""
        deadline = None if budget_s is None else time.perf_counter() + budget_s
        try:
            results = self.tracker.step(frame.image, deadline, iteration_limits)
        except FrameShapeError as err:
            return tuple(
                TargetFeatures(tid, TargetStatus.LOST, False, reason=f"bad frame: {err}")
                for tid in self.tracker.target_ids
            ) or (TargetFeatures(-1, TargetStatus.IDLE, False, reason=f"bad frame: {err}"),)
        tm = self.tracker.timings
        self.timings_ms = {
            "preprocess": tm.preprocess_ms,
            "evolve": tm.evolve_ms,
            "features": tm.features_ms,
        }
        t0 = time.perf_counter()
        roi = self.tracker.roi(frame.image)
        if roi is not self._roi_seen:  # found again (new size, new acquisition): new origin
            margin = 0 if self.tracker.params.roi_polygon is not None else (
                self.tracker.params.roi_margin_px
            )
            self._image_origin = area_origin(frame.image, roi, margin)
            self._roi_seen = roi
        out = tuple(self._to_features(r, with_contour) for r in results)
        self.timings_ms["features"] += (time.perf_counter() - t0) * 1e3
        return out

    def _to_features(self, r: TargetResult, with_contour: bool) -> TargetFeatures:
        status = TargetStatus(r.status)
        if r.shape is None or r.q is None:
            return TargetFeatures(
                r.target_id, status, False, iterations=r.iterations, quality=r.quality,
                stop=r.stop, reason=r.reason,
            )
        prof = self.settings.calibration.profiles[self.profile]
        mm = to_mm(r.shape, prof.sx_mm_per_px, prof.sy_mm_per_px, self._image_origin)
        shapes = {"px": r.shape, "mm": mm}
        values = {f.name: getattr(shapes[f.frame], f.shape) for f in FEATURES}
        contour = (
            tuple((float(x), float(y)) for x, y in r.contour)
            if with_contour and r.contour is not None
            else None
        )
        return TargetFeatures(
            target_id=r.target_id,
            status=status,
            valid=r.valid,
            iterations=r.iterations,
            quality=r.quality,
            stop=r.stop,
            reason=r.reason,
            contour_px=contour,
            **values,
        )
