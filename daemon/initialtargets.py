"""Targets acquired on the first frame: ``[[tracking.initial_targets]]`` or ``run --seed``.

Each target gets the id of its place in the list (0, 1, ...), logged with its name, so an
integrator knows which Modbus block is which. A seed becomes an acquisition job on the first
good frame (the worker finds the region around it; the loop adopts it between ticks, as a
click on the page); an ellipse or a polygon is placed on that frame at once. Everything is
told to the recording's journal so a replay places them alike (``daemon.playback``).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from daemon.errors import SonotrackError, UsageError

log = logging.getLogger("sonotrack.service")


def with_seeds(settings: Any, seeds: list[tuple[float, ...]] | None) -> Any:
    """The settings with ``run --seed X,Y`` (repeated) as the initial targets: they replace
    the configured ones. UsageError for more than ``tracking.max_targets``."""
    if not seeds:
        return settings
    from daemon.config import InitialTarget

    trk = settings.tracking
    if len(seeds) > trk.max_targets:
        raise UsageError(f"--seed: {len(seeds)} seeds, more than tracking.max_targets = "
                         f"{trk.max_targets}")
    for x, y in seeds:
        if x < 0 or y < 0:
            raise UsageError(f"--seed {x:g},{y:g}: frame coordinates are 0 or more")
    targets = [InitialTarget(name=f"seed {i}", seed=(float(x), float(y)))
               for i, (x, y) in enumerate(seeds)]
    return settings.model_copy(
        update={"tracking": trk.model_copy(update={"initial_targets": targets})})


class InitialTargets:
    """Applies the configured initial targets once, on the first good frame."""

    def __init__(self, targets: list[Any], pipeline: Any, acquisitions: Any, journal: Any) -> None:
        self.pending = list(targets)
        self.pipeline = pipeline
        self.acquisitions = acquisitions
        self.journal = journal

    def apply(self, image: np.ndarray) -> None:
        """Start every initial target on ``image``; one ERROR line for one that cannot be."""
        h, w = image.shape[:2]
        for tid, t in enumerate(self.pending):
            name = _get(t, "name") or f"initial target {tid}"
            try:
                self._one(tid, t, image, w, h, name)
            except (SonotrackError, ValueError) as err:
                log.error("initial target %r not acquired: %s", name, err)
        self.pending = []

    def _one(self, tid: int, t: Any, image: np.ndarray, w: int, h: int, name: str) -> None:
        seed, ellipse, polygon = _get(t, "seed"), _get(t, "ellipse"), _get(t, "polygon")
        points = [seed] if seed else list(polygon or []) + ([ellipse[:2]] if ellipse else [])
        for x, y in points:
            if not (0 <= x < w and 0 <= y < h):
                raise ValueError(f"({x:g}, {y:g}) lies outside the {w}x{h} px frame")
        if seed is not None:
            job = self.pipeline.seed_job(image, (float(seed[0]), float(seed[1])), tid)
            if self.acquisitions.submit(job, "initial"):
                log.info("initial target %r: acquiring at (%g, %g) px as target %d", name,
                         seed[0], seed[1], tid)
        elif ellipse is not None:
            cx, cy, a, b, deg = (float(v) for v in ellipse)
            self.journal.note("initial_ellipse", {"target_id": tid, "ellipse": [cx, cy, a, b, deg]})
            self.pipeline.acquire_ellipse(image, cx, cy, a, b, deg, tid)
            log.info("initial target %r: ellipse placed as target %d", name, tid)
        else:
            pts = [[float(x), float(y)] for x, y in polygon]
            self.journal.note("initial_polygon", {"target_id": tid, "polygon": pts})
            self.pipeline.acquire_polygon(np.asarray(pts), tid)
            log.info("initial target %r: polygon placed as target %d", name, tid)


def _get(t: Any, key: str) -> Any:
    return t.get(key) if isinstance(t, dict) else getattr(t, key, None)
