"""Hard cases: the phantom's fast motion, neighbours, bright edges, low contrast, sizes and
scanner layouts, plus the pymust samples, alone and with a dark disc touching or overlapping
the target (``neighbour_frames``), each tracked from a seed at the truth's centre.

Per case: lag (mean signed centroid error along the motion, positive = trailing), centroid
error median / max, area error max, the fraction of frames valid, the fraction valid and
within bounds (centroid <= 3 px, area <= 15 %), the wrong-valid frames (valid but outside
those bounds), lost frames, and the acquisition time from the seed. The tracker runs without
a time budget, so the figures do not depend on the machine's load (``tests/test_tracker_hard``
asserts bounds on the same figures); only the acquisition time is a timing.

``python -m bench.hard_cases [CASE ...]`` runs some cases alone (``make bench`` runs all).
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from bench.samples import pymust_dir
from daemon.config import Settings
from daemon.drivers.phantom import HARD_CASES, render, sequence_length
from daemon.features import TargetStatus
from daemon.frames import Frame
from daemon.tracking import TrackingPipeline

SAMPLES = pymust_dir()
# the pymust samples, one target at a time: label -> (sample, target index)
SAMPLE_CASES = {
    "sample01_irregular": ("sample01_irregular", 0),
    "sample02_two_targets[0]": ("sample02_two_targets", 0),
    "sample02_two_targets[1]": ("sample02_two_targets", 1),
}
WRONG_CENTROID_PX = 3.0
WRONG_AREA = 0.15
MOVING_PX = 0.5  # a frame whose truth moved more than this counts for the lag

Truth = tuple[float, float, float]  # cx_px, cy_px, area_px


@dataclass
class CaseRun:
    """One case tracked from a seed: per-frame errors (NaN where no contour was published)."""

    name: str
    acquired: bool
    reason: str
    acquire_ms: float
    first_frame_ms: float = math.nan  # the first frame after acquisition (its refinement)
    centroid_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    area_rel: np.ndarray = field(default_factory=lambda: np.zeros(0))
    along_px: np.ndarray = field(default_factory=lambda: np.zeros(0))  # NaN when still
    valid: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    lost: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    statuses: list[str] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)  # each frame's published reason

    @property
    def reacquisition_cycles(self) -> int:
        """The longest run of re-acquisitions each lost again on its first frame."""
        run = best = 0
        for a, b in zip(self.statuses, self.statuses[1:], strict=False):
            if a == TargetStatus.ACQUIRING and b == TargetStatus.LOST:
                run += 1
                best = max(best, run)
            elif a == TargetStatus.ACQUIRING:
                run = 0
        return best

    @property
    def frames(self) -> int:
        return int(self.valid.shape[0])

    def _finite(self, a: np.ndarray) -> np.ndarray:
        return a[np.isfinite(a)]

    @property
    def lag_px(self) -> float:
        a = self._finite(self.along_px)
        return float(a.mean()) if a.size else math.nan

    @property
    def centroid_median_px(self) -> float:
        a = self._finite(self.centroid_px)
        return float(np.median(a)) if a.size else math.inf

    @property
    def centroid_max_px(self) -> float:
        a = self._finite(self.centroid_px)
        return float(a.max()) if a.size else math.inf

    @property
    def area_median(self) -> float:
        a = self._finite(self.area_rel)
        return float(np.median(a)) if a.size else math.inf

    @property
    def area_max(self) -> float:
        a = self._finite(self.area_rel)
        return float(a.max()) if a.size else math.inf

    @property
    def within(self) -> np.ndarray:
        """Frames whose published contour is within the wrong-valid bounds."""
        with np.errstate(invalid="ignore"):
            return (self.centroid_px <= WRONG_CENTROID_PX) & (self.area_rel <= WRONG_AREA)

    @property
    def valid_fraction(self) -> float:
        return float(self.valid.mean()) if self.frames else 0.0

    @property
    def ok_fraction(self) -> float:
        """Frames valid and within bounds."""
        return float((self.valid & self.within).mean()) if self.frames else 0.0

    @property
    def wrong_valid(self) -> int:
        return int(np.count_nonzero(self.valid & ~self.within))

    @property
    def lost_frames(self) -> int:
        return int(np.count_nonzero(self.lost))


def phantom_frames(name: str, seed: int = 1) -> Iterator[tuple[np.ndarray, Truth]]:
    for i in range(sequence_length(name)):
        img, truths = render(name, i, seed)
        t = next(t for t in truths if t.kind == "target")
        yield img, (t.cx_px, t.cy_px, t.area_px)


def sample_frames(name: str, target: int = 0) -> Iterator[tuple[np.ndarray, Truth]]:
    return truth_video_frames(SAMPLES, name, target)


def truth_video_frames(root: Path, name: str, target: int = 0
                       ) -> Iterator[tuple[np.ndarray, Truth]]:
    """(grey frame, (cx, cy, area) of the target's truth) per frame of a sequence in the
    pymust samples' layout (``root/name.avi`` and ``root/name/truth.json``)."""
    truth = json.loads((root / name / "truth.json").read_text())
    cap = cv2.VideoCapture(str(root / f"{name}.avi"))
    try:
        for rec in truth["frames"]:
            ok, fr = cap.read()
            if not ok:
                break
            t = rec.get("targets", [rec["target"]])[target]
            yield np.ascontiguousarray(fr[:, :, 0]), (t["cx"], t["cy"], t["area_px2"])
    finally:
        cap.release()


# The pymust samples with a dark neighbour touching or overlapping the target (in the truth's
# frame, moving with it as the frozen field does)
NEIGHBOUR_SIDES = {"below": (0.0, 1.0), "left": (-1.0, 0.0), "right": (1.0, 0.0)}
NEIGHBOUR_RADIUS_PX = 30.0
NEIGHBOUR_DB = -14.0  # the neighbour's echo level against the speckle (the targets': -13..-14)
# label -> (sample, target, side, overlap px, neighbour radius px, neighbour level dB): a disc
# of 30 px as dark as the targets, a smaller one (20 px) than the targets (35-46 px)
# overlapping by a little, a small one (15 px) overlapping by two thirds of its radius (a
# bump with no waist), a big one (45 px) overlapping by a third of the targets' radius, and
# one darker than the targets (-20 dB); the wider grid (every size at every overlap, grey
# discs) is bench.neighbour_variants
SAMPLE_NEIGHBOUR_CASES = {
    f"{s[:8]}[{k}]_nb_{side}_{ov}{tag}": (s, k, side, ov, r, db)
    for s, k in SAMPLE_CASES.values()
    for side in NEIGHBOUR_SIDES
    for tag, r, db, overlaps in (
        ("", NEIGHBOUR_RADIUS_PX, NEIGHBOUR_DB, (0, 4, 8)),
        ("_r20", 20.0, NEIGHBOUR_DB, (2,)),
        ("_r15", 15.0, NEIGHBOUR_DB, (10,)),
        ("_r45", 45.0, NEIGHBOUR_DB, (12,)),  # a big disc over a third of the target's radius
        ("_dark", NEIGHBOUR_RADIUS_PX, -20.0, (2,)),
    )
    for ov in overlaps
}
GREY_PER_DB = 255.0 / 45.0  # the samples' log compression (45 dB dynamic range)


def _region_fraction(polygon: np.ndarray, shape: tuple[int, int], ss: int = 4) -> np.ndarray:
    """Per pixel, the part of it inside ``polygon`` (pixel-centre coordinates), float32."""
    m = np.zeros((shape[0] * ss, shape[1] * ss), np.uint8)
    cv2.fillPoly(m, [np.round((polygon + 0.5) * ss - 0.5).astype(np.int32)], 255)
    m = cv2.resize(m.astype(np.float32) / 255.0, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    return m


def neighbour_frames(
    name: str, target: int, side: str, overlap_px: float,
    radius_px: float = NEIGHBOUR_RADIUS_PX, level_db: float = NEIGHBOUR_DB,
) -> Iterator[tuple[np.ndarray, Truth]]:
    """A sample with a dark disc (``radius_px``) beside the target whose edge overlaps the
    target's by ``overlap_px`` along ``side``. The samples are log-compressed, where a
    reflectivity factor over a region is a grey shift (fully developed speckle keeps its
    spread in dB): the disc, less the target, is shifted by ``level_db``, blurred like the
    PSF (sigma 2.5 px across, 0.9 px in depth). Not above the target: the PSF's axial tail
    lights the target's top from the speckle above it, which a neighbour there would darken
    and this shift does not."""
    truth = json.loads((SAMPLES / name / "truth.json").read_text())
    dx, dy = NEIGHBOUR_SIDES[side]
    u = np.linspace(0.0, 2.0 * np.pi, 256, endpoint=False)
    disc = radius_px * np.stack([np.cos(u), np.sin(u)], 1)
    for (img, t), rec in zip(sample_frames(name, target), truth["frames"], strict=False):
        poly = np.asarray(rec.get("targets", [rec["target"]])[target]["polygon"], float)
        extent = float(np.max((poly - t[:2]) @ np.array([dx, dy])))
        reach = extent + radius_px - overlap_px
        nb = _region_fraction(disc + (t[0] + dx * reach, t[1] + dy * reach), img.shape)
        nb = np.clip(nb - _region_fraction(poly, img.shape), 0.0, 1.0)
        nb = cv2.GaussianBlur(nb, (0, 0), sigmaX=2.5, sigmaY=0.9)
        out = img.astype(np.float32) + (level_db * GREY_PER_DB) * nb
        yield np.clip(out, 0, 255).astype(np.uint8), t


def track(
    name: str, frames: Iterator[tuple[np.ndarray, Truth]], settings: Settings | None = None
) -> CaseRun:
    """Acquire from a seed at the first frame's true centre, then track every frame."""
    pipe = TrackingPipeline(settings or Settings())
    seq = list(frames)
    img0, t0 = seq[0]
    a0 = time.perf_counter()
    res = pipe.acquire_seed(img0, t0[0], t0[1])
    acquire_ms = (time.perf_counter() - a0) * 1e3
    run = CaseRun(name, res.target_id >= 0, res.reason, acquire_ms)
    n = len(seq)
    run.centroid_px = np.full(n, np.nan)
    run.area_rel = np.full(n, np.nan)
    run.along_px = np.full(n, np.nan)
    run.valid = np.zeros(n, bool)
    run.lost = np.zeros(n, bool)
    if not run.acquired:
        run.lost[:] = True
        return run
    prev = t0
    for i, (img, t) in enumerate(seq):
        p0 = time.perf_counter()
        out = pipe.process(Frame(img, i, 0.0), None, with_contour=False)
        if i == 0:
            run.first_frame_ms = (time.perf_counter() - p0) * 1e3
        f = next(o for o in out if o.target_id == res.target_id)
        run.valid[i] = f.valid
        run.lost[i] = f.status == TargetStatus.LOST
        run.statuses.append(str(f.status))
        run.reasons.append(f.reason)
        if f.status == TargetStatus.TRACKING and f.area_px > 0:  # a contour was published
            ex, ey = t[0] - f.cx_px, t[1] - f.cy_px
            run.centroid_px[i] = math.hypot(ex, ey)
            run.area_rel[i] = abs(f.area_px - t[2]) / t[2]
            vx, vy = t[0] - prev[0], t[1] - prev[1]
            speed = math.hypot(vx, vy)
            if speed > MOVING_PX:
                run.along_px[i] = (ex * vx + ey * vy) / speed
        prev = t
    return run


def acquire_times_ms(name: str, repeats: int = 5) -> list[tuple[float, float, bool]]:
    """Acquisition from the seed on the first frame, ``repeats`` times: ``MultiTracker.
    acquire_seed`` whole, the image area and its depth map included, as (wall ms, this
    thread's CPU ms, again): the first on a fresh pipeline, the others again on the same one
    (a re-acquisition or a new target, where the image area's depth map is kept)."""
    frames = sample_frames(*SAMPLE_CASES[name]) if name in SAMPLE_CASES else phantom_frames(name)
    img, t = next(frames)
    out = []
    pipe = TrackingPipeline(Settings())
    for k in range(repeats):
        pipe.tracker.release()
        a0, c0 = time.perf_counter(), time.thread_time()
        pipe.acquire_seed(img, t[0], t[1])
        out.append(((time.perf_counter() - a0) * 1e3, (time.thread_time() - c0) * 1e3, k > 0))
    return out


# The pymust samples played faster and turned back: every ``step``-th frame from ``start``,
# then the same frames backwards (the frozen field moves back with the target), so the target
# reaches 14 px a frame and turns back at once at up to 6 px a frame (a probe's jerk: the
# prediction misses by twice that); label -> (sample, target, step, start)
TURN_STEP = 4
SAMPLE_TURN_CASES = {
    f"{s[:8]}[{k}]_turn_x{TURN_STEP}_{start}": (s, k, TURN_STEP, start)
    for s, k in SAMPLE_CASES.values() for start in range(TURN_STEP)
}


def turned_frames(name: str, target: int, step: int, start: int
                  ) -> Iterator[tuple[np.ndarray, Truth]]:
    """Every ``step``-th frame of a sample from ``start``, then back to it (see
    SAMPLE_TURN_CASES)."""
    frames = list(sample_frames(name, target))[start::step]
    return iter(frames + frames[-2::-1])


def _stats(a: list[float]) -> str:
    return f"median {np.median(a):.1f} / p99 {np.percentile(a, 99):.1f} ms"


def run_all(names: list[str] | None = None) -> list[CaseRun]:
    names = names or list(HARD_CASES)
    runs = [track(n, phantom_frames(n)) for n in names if n in HARD_CASES]
    if SAMPLES.is_dir():
        for n in names:
            if n in SAMPLE_CASES:
                runs.append(track(n, sample_frames(*SAMPLE_CASES[n])))
            elif n in SAMPLE_NEIGHBOUR_CASES:
                runs.append(track(n, neighbour_frames(*SAMPLE_NEIGHBOUR_CASES[n])))
            elif n in SAMPLE_TURN_CASES:
                runs.append(track(n, turned_frames(*SAMPLE_TURN_CASES[n])))
    return runs


def _f(v: float, fmt: str) -> str:
    return "-" if not math.isfinite(v) else format(v, fmt)


def table(runs: list[CaseRun]) -> list[str]:
    lines = [
        "| case | frames | acq ms | lag px | centroid med px | max px | area med % | max % | "
        "valid % | valid+ok % | wrong-valid | lost | re-acq loops |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        acq = f"{r.acquire_ms:.1f}" if r.acquired else f"refused: {r.reason}"
        lines.append(
            f"| {r.name} | {r.frames} | {acq} | {_f(r.lag_px, '+.2f')} | "
            f"{_f(r.centroid_median_px, '.2f')} | {_f(r.centroid_max_px, '.2f')} | "
            f"{_f(100 * r.area_median, '.1f')} | {_f(100 * r.area_max, '.1f')} | "
            f"{100 * r.valid_fraction:.0f} | {100 * r.ok_fraction:.0f} | {r.wrong_valid} | "
            f"{r.lost_frames} | {r.reacquisition_cycles} |"
        )
    return lines


def run(names: list[str] | None = None) -> str:
    cases = names or (list(HARD_CASES) + list(SAMPLE_CASES) + list(SAMPLE_NEIGHBOUR_CASES)
                      + list(SAMPLE_TURN_CASES))
    acquire_times_ms("lateral", 2)  # one-time set-up (operators, caches) out of the figures
    runs = run_all(cases)
    ok = [n for n in cases if n in HARD_CASES or (n in SAMPLE_CASES and SAMPLES.is_dir())]
    acq = [t for n in ok for t in acquire_times_ms(n, 3)]
    lines = [
        "## Hard cases: tracked from a seed at the true centre (no time budget)",
        "",
        "lag: mean signed centroid error along the motion (+ trails); ok: valid and within "
        f"{WRONG_CENTROID_PX:g} px and {100 * WRONG_AREA:.0f} % of the truth; wrong-valid: "
        "valid and outside those bounds.",
        "",
        *table(runs),
    ]
    if acq:
        first = [r.first_frame_ms for r in runs if math.isfinite(r.first_frame_ms)]
        fresh = [a for a in acq if not a[2]]
        again = [a for a in acq if a[2]]
        lines += [
            "",
            f"acquisition from a seed (`MultiTracker.acquire_seed`, image area included; 3 "
            f"times per case, {len(acq)} in all): fresh pipeline CPU "
            f"{_stats([a[1] for a in fresh])}, wall {_stats([a[0] for a in fresh])}; again on "
            f"the same pipeline CPU {_stats([a[1] for a in again])}, wall "
            f"{_stats([a[0] for a in again])}; the first frame after it (refinement rounds, no "
            f"budget): median {np.median(first):.1f} ms, max {max(first):.1f} ms",
        ]
    return "\n".join(lines)


if __name__ == "__main__":
    cv2.setNumThreads(1)
    print(run(sys.argv[1:] or None))
