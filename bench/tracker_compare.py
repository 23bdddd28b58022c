"""Tracker benchmark: ours vs scikit-image's active_contour vs a threshold baseline.

Same frames, same initial contour (acquired by ours on the first frame), one OpenCV thread.
The three methods run interleaved frame by frame, so a busy moment of the shared machine
costs all of them alike. Per-frame times exclude the acquisition frame; accuracy is the
centroid and area error against ground truth and the overlap (IoU) of the region each method
outlines with the true region: the built-in phantom's sequences (true ellipses), and the
physics-simulated pymust samples in ../shared (true polygons; one target at a time).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator

import cv2
import numpy as np

from bench.samples import pymust_dir
from daemon.config import Settings
from daemon.drivers.phantom import render, sequence_length
from daemon.frames import Frame
from daemon.tracker.descriptors import to_points
from daemon.tracking import TrackingPipeline

PHANTOM = ("lateral", "tilt", "contraction", "distractor")
SAMPLES = pymust_dir()

Truth = tuple[float, float, float, np.ndarray]  # cx_px, cy_px, area_px, boundary (M, 2)
Outline = tuple[float, float, float, np.ndarray]  # area_px, cx_px, cy_px, contour (N, 2)
Step = tuple[float, float, float]  # area_px, cx_px, cy_px


def ellipse_polygon(
    cx: float, cy: float, a: float, b: float, angle_deg: float, n: int = 512
) -> np.ndarray:
    """The boundary of an ellipse (a-axis at angle_deg, counter-clockwise on screen)."""
    t = np.deg2rad(angle_deg)
    u = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ax, ay = np.cos(t), -np.sin(t)  # a-axis in image coordinates (y down)
    x = cx + a * np.cos(u) * ax - b * np.sin(u) * ay
    y = cy + a * np.cos(u) * ay + b * np.sin(u) * ax
    return np.column_stack([x, y])


def iou(p: np.ndarray, q: np.ndarray, supersample: int = 8) -> float:
    """Intersection over union of the regions inside two closed polygons (rasterised on a
    grid `supersample` times finer than the pixels)."""
    lo = np.minimum(p.min(axis=0), q.min(axis=0)) - 1.0
    hi = np.maximum(p.max(axis=0), q.max(axis=0)) + 1.0
    w, h = (np.ceil((hi - lo) * supersample)).astype(int) + 1
    if w * h > 4e6:  # a contour gone astray: no overlap worth rasterising
        return 0.0
    masks = []
    for poly in (p, q):
        m = np.zeros((h, w), np.uint8)
        pts = np.round((poly - lo) * supersample * 16).astype(np.int32)
        cv2.fillPoly(m, [pts], 1, lineType=cv2.LINE_8, shift=4)
        masks.append(m)
    inter = np.count_nonzero(masks[0] & masks[1])
    union = np.count_nonzero(masks[0] | masks[1])
    return inter / union if union else 0.0


def phantom_frames(seq: str) -> Iterator[tuple[np.ndarray, Truth]]:
    for i in range(sequence_length(seq)):
        img, truths = render(seq, i, 1)
        t = truths[0]
        poly = ellipse_polygon(t.cx_px, t.cy_px, t.a_px, t.b_px, t.angle_deg)
        yield img, (t.cx_px, t.cy_px, t.area_px, poly)


def sample_frames(name: str, target: int) -> Iterator[tuple[np.ndarray, Truth]]:
    truth = json.loads((SAMPLES / name / "truth.json").read_text())
    cap = cv2.VideoCapture(str(SAMPLES / f"{name}.avi"))
    for rec in truth["frames"]:
        ok, fr = cap.read()
        if not ok:
            break
        t = rec.get("targets", [rec["target"]])[target]
        poly = np.asarray(t["polygon"], float)
        yield np.ascontiguousarray(fr[:, :, 0]), (t["cx"], t["cy"], t["area_px2"], poly)
    cap.release()


def _errors(out: Outline, truth: Truth) -> tuple[float, float, float]:
    """(centroid error px, relative area error, IoU with the true region)."""
    area, cx, cy, contour = out
    return (
        float(np.hypot(cx - truth[0], cy - truth[1])),
        abs(area - truth[2]) / truth[2],
        iou(contour, truth[3]),
    )


class Ours:
    name = "sonotrack (Fourier snake)"

    def __init__(self, img: np.ndarray, truth: Truth) -> None:
        self.pipe = TrackingPipeline(Settings())
        self.pipe.acquire_seed(img, truth[0], truth[1])
        self.split: list[tuple[float, float, float, float, float, float]] = []

    def step(self, img: np.ndarray, i: int) -> Step:
        c0 = time.thread_time()
        (f,) = self.pipe.process(Frame(img, i, 0.0), 0.025, with_contour=False)
        cpu_ms = (time.thread_time() - c0) * 1e3  # this thread's CPU: no preemption in it
        tm = self.pipe.timings_ms
        self.split.append(
            (tm["preprocess"], tm["evolve"], tm["features"], f.iterations, float(f.valid), cpu_ms)
        )
        return f.area_px, f.cx_px, f.cy_px

    def contour(self) -> np.ndarray:
        """The tracked contour (at acquisition: the initial one the others start from)."""
        return to_points(self.pipe.tracker._targets[0].q, 256)  # noqa: SLF001


class SkimageSnake:
    """scikit-image's classic snake, warm-started from the previous frame's result."""

    name = "scikit-image active_contour"

    def __init__(self, init_xy: np.ndarray) -> None:
        from skimage.filters import gaussian
        from skimage.segmentation import active_contour

        self._gaussian, self._snake_fn = gaussian, active_contour
        self.snake = init_xy[:, ::-1].copy()  # (row, col)

    def step(self, img: np.ndarray, i: int) -> Step:
        smooth = self._gaussian(img, 3, preserve_range=False)
        self.snake = self._snake_fn(
            smooth,
            self.snake,
            alpha=0.01,
            beta=1.0,
            gamma=0.01,
            w_line=0.0,
            w_edge=1.0,
            max_num_iter=100,
            convergence=0.05,
            boundary_condition="periodic",
        )
        m = cv2.moments(self.snake[:, ::-1].astype(np.float32))
        return abs(m["m00"]), m["m10"] / m["m00"], m["m01"] / m["m00"]

    def contour(self) -> np.ndarray:
        return self.snake[:, ::-1]


class Threshold:
    """Median + Gaussian, Otsu in a window around the last centre, the region holding it."""

    name = "threshold + contours"

    def __init__(self, init_xy: np.ndarray) -> None:
        self.cx, self.cy = init_xy.mean(axis=0)

    def step(self, img: np.ndarray, i: int) -> Step:
        cx, cy = self.cx, self.cy
        x0, y0 = int(max(cx - 90, 0)), int(max(cy - 90, 0))
        win = cv2.medianBlur(img[y0 : y0 + 180, x0 : x0 + 180], 5)
        win = cv2.GaussianBlur(win, (0, 0), 1.5)
        _, bw = cv2.threshold(win, 0, 1, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
        bw = cv2.morphologyEx(bw, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
        cnts, _ = cv2.findContours(bw, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        seed = (cx - x0, cy - y0)

        def rank(c: np.ndarray) -> float:
            if cv2.pointPolygonTest(c, seed, False) >= 0:
                return -cv2.contourArea(c)
            return abs(cv2.pointPolygonTest(c, seed, True))

        best = min(cnts, key=rank)
        m = cv2.moments(best)
        self.cx, self.cy = m["m10"] / m["m00"] + x0, m["m01"] / m["m00"] + y0
        self._contour = best[:, 0, :] + (x0, y0)
        return m["m00"], self.cx, self.cy

    def contour(self) -> np.ndarray:
        return self._contour.astype(float)


def compare(frames: Iterator[tuple[np.ndarray, Truth]]) -> dict[str, tuple[list, list]]:
    """Run the three methods interleaved on one sequence: name -> (times ms, errors).

    Then ours again alone on the same frames, back to back (``_alone``): how much of its
    interleaved time is the other methods' work evicting its code and data from the caches.
    """
    seq = list(frames)
    frames = iter(seq)
    img0, truth0 = next(frames)
    ours = Ours(img0, truth0)
    init = ours.contour()
    methods = [ours, SkimageSnake(init), Threshold(init)]
    for m in methods:  # the first frame (acquisition) is not timed
        m.step(img0, 0)
    ours.split.clear()
    out: dict[str, tuple[list, list]] = {m.name: ([], []) for m in methods}
    for i, (img, truth) in enumerate(frames, start=1):
        for m in methods:
            t0 = time.perf_counter()
            area, cx, cy = m.step(img, i)
            out[m.name][0].append((time.perf_counter() - t0) * 1e3)
            out[m.name][1].append(_errors((area, cx, cy, m.contour()), truth))
    out["_split"] = (ours.split, [])
    alone = Ours(img0, truth0)
    alone.step(img0, 0)
    times = []
    for i, (img, _) in enumerate(seq[1:], start=1):
        t0 = time.perf_counter()
        alone.step(img, i)
        times.append((time.perf_counter() - t0) * 1e3)
    out["_alone"] = (times, [])
    return out


def _table(title: str, runs: list[dict[str, tuple[list, list]]]) -> list[str]:
    names = [k for k in runs[0] if not k.startswith("_")]
    lines = [
        title,
        "",
        "| method | frames | median ms | p99 ms | centroid err median px | max px | "
        "area err median % | max % | IoU median | min |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    med = {}
    for name in names:
        t = np.concatenate([r[name][0] for r in runs])
        e = np.concatenate([r[name][1] for r in runs])
        med[name] = np.median(t)
        lines.append(
            f"| {name} | {len(t)} | {np.median(t):.2f} | {np.percentile(t, 99):.2f} | "
            f"{np.median(e[:, 0]):.3f} | {e[:, 0].max():.2f} | {100 * np.median(e[:, 1]):.1f} | "
            f"{100 * e[:, 1].max():.1f} | {np.median(e[:, 2]):.3f} | {e[:, 2].min():.3f} |"
        )
    sp = np.concatenate([np.asarray(r["_split"][0]) for r in runs])
    alone = np.concatenate([r["_alone"][0] for r in runs])
    lines += [
        "",
        f"sonotrack split (median ms): pre-process {np.median(sp[:, 0]):.2f}, evolve "
        f"{np.median(sp[:, 1]):.2f}, features {np.median(sp[:, 2]):.2f}; iterations a frame "
        f"median {np.median(sp[:, 3]):.0f}, p99 {np.percentile(sp[:, 3], 99):.0f}, max "
        f"{sp[:, 3].max():.0f}; valid {100 * sp[:, 4].mean():.0f} % of frames; CPU time a frame "
        f"(thread time, what a busy machine's preemption leaves out) median "
        f"{np.median(sp[:, 5]):.2f} ms, p99 {np.percentile(sp[:, 5], 99):.2f} ms; speed-up over "
        f"scikit-image (medians): x{med[names[1]] / med[names[0]]:.0f}. "
        f"sonotrack alone on the same frames, back to back (warm caches): median "
        f"{np.median(alone):.2f} ms, p99 {np.percentile(alone, 99):.2f} ms.",
    ]
    return lines


# four targets at once: sample02's two, plus a copy of each pasted elsewhere in the B-mode
# area with its surround (the speckle is frozen, so the copies move with the originals), never
# over the originals' surrounds
COPY_SHIFTS = {0: (0, 140), 1: (0, -130)}  # target id -> (dx, dy) px of its copy
COPY_MARGIN_PX = 30
COPY_CLEAR_PX = 6  # what a copy leaves clear around another target's motion
FOUR_TARGET_PASSES = 5  # runs of the sequence (27 frames each) the timings pool


def four_target_frames() -> Iterator[tuple[np.ndarray, list[Truth]]]:
    """sample02 with a copy of each target: (frame, truth of the four targets)."""
    name = "sample02_two_targets"
    truth = json.loads((SAMPLES / name / "truth.json").read_text())
    cap = cv2.VideoCapture(str(SAMPLES / f"{name}.avi"))
    for rec in truth["frames"]:
        ok, fr = cap.read()
        if not ok:
            break
        img = np.ascontiguousarray(fr[:, :, 0])
        out = img.copy()
        truths: list[Truth] = []
        boxes, cores = {}, {}  # this frame's patch per target, and what to leave clear
        for t in rec["targets"]:
            poly = np.asarray(t["polygon"], float)
            lo, hi = poly.min(axis=0).astype(int), poly.max(axis=0).astype(int) + 1
            m, c = COPY_MARGIN_PX, COPY_CLEAR_PX
            boxes[t["id"]] = (lo[0] - m, lo[1] - m, hi[0] + m, hi[1] + m)
            cores[t["id"]] = (lo[0] - c, lo[1] - c, hi[0] + c, hi[1] + c)
        for t in rec["targets"]:
            poly = np.asarray(t["polygon"], float)
            truths.append((t["cx"], t["cy"], t["area_px2"], poly))
        for t in rec["targets"]:
            x0, y0, x1, y1 = boxes[t["id"]]
            dx, dy = COPY_SHIFTS[t["id"]]
            # never over an original target, nor taking a piece of the other one along
            keep = np.ones((y1 - y0, x1 - x0), bool)
            for tid, (bx0, by0, bx1, by1) in cores.items():
                for sx, sy in ((dx, dy), (0, 0)) if tid != t["id"] else ((dx, dy),):
                    ix0, iy0 = max(bx0, x0 + sx), max(by0, y0 + sy)
                    ix1, iy1 = min(bx1, x1 + sx), min(by1, y1 + sy)
                    if ix0 < ix1 and iy0 < iy1:
                        keep[iy0 - y0 - sy : iy1 - y0 - sy, ix0 - x0 - sx : ix1 - x0 - sx] = False
            dst = out[y0 + dy : y1 + dy, x0 + dx : x1 + dx]
            dst[keep] = img[y0:y1, x0:x1][keep]
            poly = np.asarray(t["polygon"], float) + (dx, dy)
            truths.append((t["cx"] + dx, t["cy"] + dy, t["area_px2"], poly))
        yield out, truths
    cap.release()


def four_targets(passes: int = FOUR_TARGET_PASSES) -> list[str]:
    """Four targets tracked at once: time per frame for all four, accuracy per target.

    The 27 frames run ``passes`` times, each from a fresh acquisition (not timed), so the
    p99 is not simply the slowest of 27 frames."""
    seq = list(four_target_frames())
    img0, truths0 = seq[0]
    times, cpu, errs, its, valid = [], [], [], [], []
    for _ in range(passes):
        pipe = TrackingPipeline(Settings())
        for t in truths0:
            res = pipe.acquire_seed(img0, t[0], t[1])
            if res.target_id < 0:
                return [f"four targets: acquisition failed: {res.reason}"]
        pipe.process(Frame(img0, 0, 0.0), None, with_contour=False)
        for i, (img, truths) in enumerate(seq[1:], start=1):
            t0, c0 = time.perf_counter(), time.thread_time()
            out = pipe.process(Frame(img, i, 0.0), 0.04, with_contour=False)
            times.append((time.perf_counter() - t0) * 1e3)
            cpu.append((time.thread_time() - c0) * 1e3)
            for f, t in zip(out, truths, strict=True):
                errs.append(
                    (float(np.hypot(f.cx_px - t[0], f.cy_px - t[1])), abs(f.area_px - t[2]) / t[2])
                )
                its.append(f.iterations)
                valid.append(f.valid)
    e = np.asarray(errs)
    return [
        "## Four targets at once (pymust sample02: its two targets and a copy of each)",
        "",
        f"The sequence's 27 frames {passes} times over, each time from a fresh acquisition.",
        "",
        "| frames | median ms (all four) | p99 ms | CPU median ms | CPU p99 ms | "
        "centroid err median px | max px | area err median % | max % | iterations median | max | "
        "valid % |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        f"| {len(times)} | {np.median(times):.2f} | {np.percentile(times, 99):.2f} | "
        f"{np.median(cpu):.2f} | {np.percentile(cpu, 99):.2f} | "
        f"{np.median(e[:, 0]):.3f} | {e[:, 0].max():.2f} | {100 * np.median(e[:, 1]):.1f} | "
        f"{100 * e[:, 1].max():.1f} | {np.median(its):.0f} | {max(its)} | "
        f"{100 * np.mean(valid):.0f} |",
    ]


def run() -> str:
    lines = _table(
        "## Tracker: per-frame time and accuracy, built-in phantom (" + ", ".join(PHANTOM) + ")\n\n"
        "h = 6, Np = 256, 640x480 frames, ms per frame (acquisition frame excluded); the methods "
        "run interleaved frame by frame.",
        [compare(phantom_frames(s)) for s in PHANTOM],
    )
    if SAMPLES.is_dir():
        runs = [
            compare(sample_frames("sample01_irregular", 0)),
            compare(sample_frames("sample02_two_targets", 0)),
            compare(sample_frames("sample02_two_targets", 1)),
        ]
        lines += [""] + _table(
            "## Tracker on the pymust samples (irregular target; two targets, one at a time)",
            runs,
        )
        lines += [""] + four_targets()
    return "\n".join(lines)
