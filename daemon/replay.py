"""``sonotrackd replay``: track a video file, an image folder, a built-in phantom sequence, or
a recording.

One JSON object per frame and target (JSON lines) on stdout or in ``--out``. Frames are read
as fast as possible; every frame is processed (no budget), so a replay is deterministic. A
recording (``run --record DIR``) is replayed as the live loop ran it (``daemon.playback``):
its settings, its commands and acquisitions at their frames, its budget cut-offs, with full
precision, so ``sonotrackd compare DIR/frames.jsonl OUT`` finds no difference. With
``--seed`` or ``--init-ellipse`` its frames are tracked from those instead.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import IO, Any

from daemon.argtypes import count, floats
from daemon.config import SettingsBase as Settings
from daemon.config import load_settings, settings_from_dict
from daemon.errors import SourceError, UsageError
from daemon.features import FEATURE_FIELDS, TargetFeatures, TargetStatus
from daemon.frames import Frame, FrameSource
from daemon.playback import RecordingSource, follow, is_recording, read_meta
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
    p.add_argument("input", metavar="INPUT",
                   help="video file, image folder, phantom:NAME, or a recording directory")
    p.add_argument("--config", metavar="FILE",
                   help="configuration (default: a recording's own, else built-in)")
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


def record(frame: Frame, f: TargetFeatures, proc_ms: float, contour: bool,
           digits: int | None = 6) -> dict[str, Any]:
    """One output line; ``digits=None``: every value exactly (a recording's replay)."""
    rec: dict[str, Any] = {
        "frame": frame.seq,
        "target": f.target_id,
        "status": str(f.status),
        "valid": f.valid,
    }
    for k in FEATURE_FIELDS:
        v = float(getattr(f, k))
        rec[k] = (v if digits is None else round(v, digits)) \
            if f.valid or f.status == "tracking" else None
    rec.update(iterations=f.iterations, stop=f.stop, proc_ms=round(proc_ms, 3))
    if digits is None:
        rec["quality"] = f.quality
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

    area = pipeline.tracker.roi(frame.image)

    def inside(option: str, x: float, y: float) -> None:
        if not (0 <= x < w and 0 <= y < h):
            raise UsageError(f"{option} {x:g},{y:g}: outside the {w}x{h} px frame")
        if not area[int(round(y)), int(round(x))]:
            raise UsageError(f"{option} {x:g},{y:g}: outside the image area (the scan) of "
                             "the first frame")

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


def follow_recording(directory: str, pipeline: TrackingPipeline, out: IO[str], contour: bool,
                     max_frames: int | None) -> int:
    """Replay a recording as the live loop ran it; the number of frames."""
    n = 0
    for frame, targets in follow(directory, pipeline, contour, max_frames,
                                 warn=lambda w: print(f"sonotrackd replay: {w}", file=sys.stderr)):
        n += 1
        for f in targets or (TargetFeatures(-1, TargetStatus.ACQUIRING, False,
                                            reason="no target"),):
            out.write(json.dumps(record(frame, f, 0.0, contour, digits=None)) + "\n")
    out.flush()
    return n


def recording_settings(args: argparse.Namespace) -> Settings:
    """The settings a recording was made with (``--config`` overrides them)."""
    saved = read_meta(args.input).get("settings")
    if args.config or not saved:
        return load_settings(args.config)
    return settings_from_dict(saved, f"{args.input}/recording.json")


def run(args: argparse.Namespace) -> int:
    if is_recording(args.input):
        return _run_recording(args)
    settings = load_settings(args.config)
    pipeline = TrackingPipeline(settings)
    source = open_source(args.input, settings)
    return _run_source(args, pipeline, source)


def _run_recording(args: argparse.Namespace) -> int:
    settings = recording_settings(args)
    pipeline = TrackingPipeline(settings)
    if args.seed or args.init_ellipse:
        source = RecordingSource(args.input)
        source.open()
        return _run_source(args, pipeline, source)
    with _Output(args.out) as fh:
        follow_recording(args.input, pipeline, fh, args.contour, args.max_frames)
    return 0


class _Output:
    """``--out FILE`` or stdout, as a context manager (stdout is not closed)."""

    def __init__(self, path: str | None) -> None:
        self.path = path
        self.fh: IO[str] = sys.stdout

    def __enter__(self) -> IO[str]:
        if self.path:
            try:
                self.fh = open(self.path, "w", encoding="utf-8")  # noqa: SIM115
            except OSError as err:
                raise SourceError(f"{self.path}: cannot write: {err.strerror}") from None
        return self.fh

    def __exit__(self, *exc: object) -> None:
        if self.path:
            self.fh.close()


def _run_source(args: argparse.Namespace, pipeline: TrackingPipeline,
                source: FrameSource) -> int:
    try:
        with _Output(args.out) as fh:
            replay(source, pipeline, fh, args.seed, args.init_ellipse, args.contour,
                   args.max_frames)
    finally:
        source.close()
    return 0
