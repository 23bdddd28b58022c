"""``sonotrackd replay``: track a video file, an image folder or a built-in phantom sequence.

One JSON object per frame and target (JSON lines) on stdout or in ``--out``. Frames are read
as fast as possible; every frame is processed (no budget), so a replay is deterministic.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import IO, Any

from daemon.argtypes import count, floats
from daemon.config import SettingsBase as Settings
from daemon.config import load_settings
from daemon.errors import SourceError, UsageError
from daemon.features import FEATURE_FIELDS, TargetFeatures, TargetStatus
from daemon.frames import Frame, FrameSource
from daemon.sources import build_source, with_input
from daemon.tracking import TrackingPipeline


def _ellipse(text: str) -> tuple[float, ...]:
    vals = floats(5, "--init-ellipse")(text)
    if not (vals[2] > 0 and vals[3] > 0):
        raise argparse.ArgumentTypeError(
            f"--init-ellipse {text}: the semi-axes A and B must be above 0 px"
        )
    return vals


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="INPUT", help="video file, image folder, or phantom:NAME")
    p.add_argument("--config", metavar="FILE", help="configuration (default: built-in)")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--seed",
        action="append",
        metavar="X,Y",
        type=floats(2, "--seed"),
        help="a point inside a target on the first frame (repeat for several targets)",
    )
    g.add_argument(
        "--init-ellipse",
        action="append",
        metavar="CX,CY,A,B,DEG",
        type=_ellipse,
        help="initial ellipse: centre, semi-axes (px), angle (deg, CCW on screen)",
    )
    p.add_argument("--out", metavar="FILE.jsonl", help="write JSON lines here (default stdout)")
    p.add_argument("--contour", action="store_true", help="include the contour points")
    p.add_argument("--max-frames", type=count, metavar="N", help="stop after N frames")


def open_source(spec: str, settings: Settings) -> FrameSource:
    """A finite, as-fast-as-possible source for a replay input (``KIND:VALUE`` or a path),
    built by the one source factory from the configuration with that input."""
    src, _ = build_source(with_input(settings, spec), paced=False, finite=True)
    src.open()
    return src


def record(frame: Frame, f: TargetFeatures, proc_ms: float, contour: bool) -> dict[str, Any]:
    rec: dict[str, Any] = {
        "frame": frame.seq,
        "target": f.target_id,
        "status": str(f.status),
        "valid": f.valid,
    }
    for k in FEATURE_FIELDS:
        rec[k] = round(float(getattr(f, k)), 6) if f.valid or f.status == "tracking" else None
    rec.update(iterations=f.iterations, stop=f.stop, proc_ms=round(proc_ms, 3))
    if f.reason:
        rec["reason"] = f.reason
    if contour:
        rec["contour"] = (
            [[round(x, 3), round(y, 3)] for x, y in f.contour_px] if f.contour_px else None
        )
    return rec


def replay(
    source: FrameSource,
    pipeline: TrackingPipeline,
    out: IO[str],
    seeds: list[tuple[float, ...]] | None = None,
    ellipses: list[tuple[float, ...]] | None = None,
    contour: bool = False,
    max_frames: int | None = None,
) -> int:
    """Track every frame of ``source``; returns the number of frames processed."""
    started = False
    told: set[str] = set()  # a seed that finds nothing is said once, not on every frame
    n = 0
    while max_frames is None or n < max_frames:
        try:
            frame = source.read(1.0)
        except EOFError:
            break
        if frame is None:
            continue
        n += 1
        t0 = time.perf_counter()
        if frame.meta.get("bad"):
            why = f"bad frame: {frame.meta['bad']}"
            targets: tuple[TargetFeatures, ...] = tuple(
                TargetFeatures(tid, TargetStatus.LOST, False, reason=why)
                for tid in pipeline.targets
            ) or (TargetFeatures(-1, TargetStatus.LOST, False, reason=why),)
        else:
            if not started:
                started = _start(pipeline, frame, seeds, ellipses, told)
            if started:
                targets = pipeline.process(frame, None, with_contour=contour)
            else:
                targets = (
                    TargetFeatures(-1, TargetStatus.ACQUIRING, False, reason="no target found yet"),
                )
        ms = (time.perf_counter() - t0) * 1e3
        for f in targets:
            out.write(json.dumps(record(frame, f, ms, contour)) + "\n")
    out.flush()
    return n


def _start(
    pipeline: TrackingPipeline,
    frame: Frame,
    seeds: list[tuple[float, ...]] | None,
    ellipses: list[tuple[float, ...]] | None,
    told: set[str] | None = None,
) -> bool:
    h, w = frame.image.shape[:2]

    def inside(option: str, x: float, y: float) -> None:
        if not (0 <= x < w and 0 <= y < h):
            raise UsageError(f"{option} {x:g},{y:g}: outside the {w}x{h} px frame")

    if ellipses:
        for cx, cy, a, b, deg in ellipses:
            inside("--init-ellipse", cx, cy)
            try:
                pipeline.acquire_ellipse(frame.image, cx, cy, a, b, deg)
            except ValueError as err:
                raise UsageError(f"--init-ellipse {cx:g},{cy:g},{a:g},{b:g},{deg:g}: {err}") \
                    from None
        return True
    if seeds:
        told = set() if told is None else told
        for x, y in seeds:
            inside("--seed", x, y)
            res = pipeline.acquire_seed(frame.image, x, y)
            line = f"sonotrackd replay: seed ({x:g}, {y:g}): {res.reason}"
            if res.target_id < 0 and line not in told:
                told.add(line)
                print(f"{line} (trying again on the next frames)", file=sys.stderr)
        return bool(pipeline.targets)
    return pipeline.auto_acquire(frame.image) is not None


def run(args: argparse.Namespace) -> int:
    settings = load_settings(args.config)
    pipeline = TrackingPipeline(settings)
    source = open_source(args.input, settings)
    try:
        if args.out:
            try:
                fh = open(args.out, "w", encoding="utf-8")  # noqa: SIM115
            except OSError as err:
                raise SourceError(f"{args.out}: cannot write: {err.strerror}") from None
            with fh:
                replay(
                    source,
                    pipeline,
                    fh,
                    args.seed,
                    args.init_ellipse,
                    args.contour,
                    args.max_frames,
                )
        else:
            replay(
                source,
                pipeline,
                sys.stdout,
                args.seed,
                args.init_ellipse,
                args.contour,
                args.max_frames,
            )
    finally:
        source.close()
    return 0
