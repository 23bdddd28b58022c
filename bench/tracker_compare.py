"""Tracker benchmark: ours vs scikit-image's active_contour vs a threshold baseline.

Same phantom frames, same initial contour (acquired on the first frame), one OpenCV thread,
all three methods in one run. Per-frame times exclude the acquisition frame; accuracy is the
centroid and area error against the phantom's ground truth.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from daemon.config import Settings
from daemon.drivers.phantom import render, sequence_length
from daemon.frames import Frame
from daemon.tracker.descriptors import to_points
from daemon.tracking import TrackingPipeline

SEQUENCES = ("lateral", "tilt", "contraction", "distractor")
SKIMAGE_FRAMES = None  # per sequence (None: all, the same frames as the others)


def _poly_features(pts: np.ndarray) -> tuple[float, float, float]:
    m = cv2.moments(pts.astype(np.float32))
    a = abs(m["m00"])
    return a, m["m10"] / m["m00"], m["m01"] / m["m00"]


def _errors(area: float, cx: float, cy: float, truth) -> tuple[float, float]:
    return float(np.hypot(cx - truth.cx_px, cy - truth.cy_px)), abs(
        area - truth.area_px
    ) / truth.area_px


def ours(seq: str, n: int):
    pipe = TrackingPipeline(Settings())
    times, split, errs = [], [], []
    for i in range(n):
        img, truths = render(seq, i, 1)
        tg = truths[0]
        if i == 0:
            pipe.acquire_seed(img, tg.cx_px, tg.cy_px)
            init = to_points(pipe.tracker._targets[0].q, 256)  # noqa: SLF001
        t0 = time.perf_counter()
        (f,) = pipe.process(Frame(img, i, 0.0), 0.025, with_contour=False)
        dt = (time.perf_counter() - t0) * 1e3
        if i == 0:
            continue
        times.append(dt)
        tm = pipe.timings_ms
        split.append((tm["preprocess"], tm["evolve"], tm["features"]))
        errs.append(_errors(f.area_px, f.cx_px, f.cy_px, tg))
    return times, split, errs, init


def skimage_snake(seq: str, n: int, init: np.ndarray):
    from skimage.filters import gaussian
    from skimage.segmentation import active_contour

    snake = init[:, ::-1].copy()  # (row, col)
    times, errs = [], []
    for i in range(n):
        img, truths = render(seq, i, 1)
        t0 = time.perf_counter()
        smooth = gaussian(img, 3, preserve_range=False)
        snake = active_contour(
            smooth,
            snake,
            alpha=0.01,
            beta=1.0,
            gamma=0.01,
            w_line=0.0,
            w_edge=1.0,
            max_num_iter=100,
            convergence=0.05,
            boundary_condition="periodic",
        )
        dt = (time.perf_counter() - t0) * 1e3
        if i == 0:
            continue
        times.append(dt)
        a, cx, cy = _poly_features(snake[:, ::-1])
        errs.append(_errors(a, cx, cy, truths[0]))
    return times, errs


def threshold_baseline(seq: str, n: int, init: np.ndarray):
    cx, cy = init.mean(axis=0)
    times, errs = [], []
    for i in range(n):
        img, truths = render(seq, i, 1)
        t0 = time.perf_counter()
        x0, y0 = int(max(cx - 90, 0)), int(max(cy - 90, 0))
        win = cv2.medianBlur(img[y0 : y0 + 180, x0 : x0 + 180], 5)
        win = cv2.GaussianBlur(win, (0, 0), 1.5)
        _, bw = cv2.threshold(win, 0, 1, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
        bw = cv2.morphologyEx(bw, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
        cnts, _ = cv2.findContours(bw, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        best = min(
            cnts,
            key=lambda c: (
                abs(cv2.pointPolygonTest(c, (cx - x0, cy - y0), True))
                if cv2.pointPolygonTest(c, (cx - x0, cy - y0), False) < 0
                else -cv2.contourArea(c)
            ),
        )
        m = cv2.moments(best)
        a, cx, cy = m["m00"], m["m10"] / m["m00"] + x0, m["m01"] / m["m00"] + y0
        dt = (time.perf_counter() - t0) * 1e3
        if i == 0:
            continue
        times.append(dt)
        errs.append(_errors(a, cx, cy, truths[0]))
    return times, errs


def _row(name: str, times, errs) -> str:
    t = np.asarray(times)
    e = np.asarray(errs)
    return (
        f"| {name} | {len(t)} | {np.median(t):.2f} | {np.percentile(t, 99):.2f} | "
        f"{np.median(e[:, 0]):.2f} | {e[:, 0].max():.2f} | {100 * np.median(e[:, 1]):.1f} | "
        f"{100 * e[:, 1].max():.1f} |"
    )


def run() -> str:
    o_t, o_s, o_e, s_t, s_e, b_t, b_e = [], [], [], [], [], [], []
    for seq in SEQUENCES:
        n = sequence_length(seq)
        t, sp, e, init = ours(seq, n)
        o_t += t
        o_s += sp
        o_e += e
        t, e = skimage_snake(seq, SKIMAGE_FRAMES or n, init)
        s_t += t
        s_e += e
        t, e = threshold_baseline(seq, n, init)
        b_t += t
        b_e += e
    sp = np.asarray(o_s)
    speedup = np.median(s_t) / np.median(o_t)
    lines = [
        "## Tracker: per-frame time and accuracy (phantom: " + ", ".join(SEQUENCES) + ")",
        "",
        "h = 6, Np = 256, 640x480 frames; times in ms per frame (acquisition frame excluded).",
        "",
        "| method | frames | median ms | p99 ms | centroid err median px | max px | "
        "area err median % | max % |",
        "|---|---|---|---|---|---|---|---|",
        _row("sonotrack (Fourier snake)", o_t, o_e),
        _row("scikit-image active_contour", s_t, s_e),
        _row("threshold + contours", b_t, b_e),
        "",
        f"sonotrack split (median ms): pre-process {np.median(sp[:, 0]):.2f}, evolve "
        f"{np.median(sp[:, 1]):.2f}, features {np.median(sp[:, 2]):.2f}; "
        f"speed-up over scikit-image (medians): x{speedup:.0f}",
    ]
    return "\n".join(lines)
