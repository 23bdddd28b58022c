"""The tracker on the held-out pymust sequences (``bench/pymust_gen.py`` makes them).

``python -m bench pymust_eval [DIR] [--png PNGDIR]``: each sequence of DIR (default
``$SONOTRACK_PMEVAL`` or /work/pymust_eval; laid out like ``pymust_sample``), each target of
it on its own, tracked from a seed at the first frame's true centre with the default
settings and no time budget (``bench.hard_cases.track``), so the figures do not depend on
the machine's load. Per case: lag (mean signed centroid error along the motion, + trails),
centroid error median / max, area error median / max, valid %, wrong-valid frames (valid
with the centroid more than 3 px or the area more than 15 % off the truth), lost frames.
With ``--png`` the wrong-valid and lost frames (a few per case) are drawn with the truth
(green) and the published contour (red: valid, yellow: not valid) for looking at.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from bench.hard_cases import CaseRun, Truth, table, track, truth_video_frames
from daemon.config import Settings
from daemon.frames import Frame
from daemon.tracking import TrackingPipeline

DEFAULT_DIR = Path(os.environ.get("SONOTRACK_PMEVAL", "/work/pymust_eval"))
PNGS_PER_CASE = 3


def sequences(root: Path) -> list[str]:
    """The sequences in root: NAME.avi beside NAME/truth.json, sorted by name."""
    return sorted(p.stem for p in root.glob("*.avi") if (root / p.stem / "truth.json").is_file())


def targets_of(root: Path, name: str) -> int:
    rec = json.loads((root / name / "truth.json").read_text())["frames"][0]
    return len(rec.get("targets", [rec["target"]]))


def frames(root: Path, name: str, target: int = 0) -> Iterator[tuple[np.ndarray, Truth]]:
    """(grey frame, (cx, cy, area) of the target's truth) per frame of one sequence."""
    return truth_video_frames(root, name, target)


def polygons(root: Path, name: str, target: int = 0) -> list[np.ndarray]:
    truth = json.loads((root / name / "truth.json").read_text())
    return [np.asarray(r.get("targets", [r["target"]])[target]["polygon"])
            for r in truth["frames"]]


def cases(root: Path) -> list[tuple[str, str, int]]:
    """(label, sequence, target index) for every target of every sequence."""
    out = []
    for name in sequences(root):
        n = targets_of(root, name)
        out += [(name if n == 1 else f"{name}[{k}]", name, k) for k in range(n)]
    return out


def run_cases(root: Path, only: list[str] | None = None) -> list[CaseRun]:
    return [track(label, frames(root, name, k)) for label, name, k in cases(root)
            if not only or label in only or name in only]


def bad_frames(r: CaseRun) -> list[int]:
    """Wrong-valid frames first, then lost ones, then not valid ones, at most
    PNGS_PER_CASE (spread over the sequence)."""
    picks: list[int] = []
    for kind in (r.valid & ~r.within, r.lost, ~r.valid):
        idx = np.flatnonzero(kind)
        idx = idx[np.linspace(0, idx.size - 1, min(idx.size, PNGS_PER_CASE)).astype(int)] \
            if idx.size else idx
        picks += [int(i) for i in idx if int(i) not in picks]
    return sorted(picks[:PNGS_PER_CASE])


def save_pngs(root: Path, label: str, name: str, target: int, picks: list[int],
              out: Path) -> list[Path]:
    """Track again with contours and draw the picked frames: truth green, contour red when
    published valid, yellow when not."""
    pipe = TrackingPipeline(Settings())
    seq = list(frames(root, name, target))
    polys = polygons(root, name, target)
    res = pipe.acquire_seed(seq[0][0], seq[0][1][0], seq[0][1][1])
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for i, (img, _) in enumerate(seq):
        feats = pipe.process(Frame(img, i, 0.0), None, with_contour=True) if res.target_id >= 0 \
            else ()
        if i not in picks:
            continue
        f = next((o for o in feats if o.target_id == res.target_id), None)
        bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        cv2.polylines(bgr, [np.round(polys[i]).astype(np.int32)], True, (0, 200, 0), 1)
        tag = "no contour"
        if f is not None and f.contour_px:
            colour = (0, 0, 255) if f.valid else (0, 220, 255)
            cv2.polylines(bgr, [np.round(np.asarray(f.contour_px)).astype(np.int32)], True,
                          colour, 1)
        if f is not None:
            tag = f"{f.status} valid={int(f.valid)} q={f.quality:.2f} {f.reason or ''}"
        bgr = cv2.copyMakeBorder(bgr, 0, 22, 0, 0, cv2.BORDER_CONSTANT)  # a caption band
        cv2.putText(bgr, f"{label} frame {i}: {tag}", (6, bgr.shape[0] - 7),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
        path = out / f"{label.replace('[', '_').replace(']', '')}_f{i:02d}.png"
        cv2.imwrite(str(path), bgr)
        written.append(path)
    return written


def report(root: Path, runs: list[CaseRun]) -> str:
    lines = [
        f"## pymust held-out sequences ({root}): tracked from a seed at the true centre "
        "(default settings, no time budget)",
        "",
        "lag: mean signed centroid error along the motion (+ trails); wrong-valid: valid with "
        "the centroid > 3 px or the area > 15 % off the truth; lost: status LOST.",
        "",
        *table(runs),
    ]
    return "\n".join(lines)


def run(*argv: str) -> str:
    args = list(argv)
    png = None
    if "--png" in args:
        k = args.index("--png")
        png = Path(args[k + 1])
        del args[k:k + 2]
    root = Path(args[0]) if args else DEFAULT_DIR
    if not root.is_dir() or not sequences(root):
        return f"## pymust_eval\n\nnot available: no sequences in {root} (bench/pymust_gen.py)"
    runs = run_cases(root, args[1:] or None)
    if png is not None:
        by_label = {label: (name, k) for label, name, k in cases(root)}
        for r in runs:
            picks = bad_frames(r)
            if picks:
                save_pngs(root, r.name, *by_label[r.name], picks, png)
    return report(root, runs)


def _main() -> None:
    cv2.setNumThreads(1)
    print(run(*sys.argv[1:]))


if __name__ == "__main__":
    _main()

