"""Where the benchmarks and the tests find the pymust samples (one place for both).

``$SONOTRACK_SAMPLES`` when set (a directory laid out like ``shared/data/pymust_sample``;
relative to the repository); else the full shared copy beside the repository
(``../shared``) or at ``/work/shared``; else the copy in the repository: the first frames of
each sequence (``tests/data/pymust_sample``, made by ``tests/data/trim_pymust.py``), played
forward, back and forward again into sequences as long as the originals (28 frames, each
with its exact truth), built once into ``tests/data/.expanded/`` (not committed). So a fresh
clone runs every test.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
IN_REPO = REPO / "tests" / "data" / "pymust_sample"
EXPANDED = REPO / "tests" / "data" / ".expanded"
SEQUENCES = ("sample01_irregular", "sample02_two_targets")
#: the originals' length: the trimmed frames 0..9 play 0..9, 8..0, 1..9
FRAMES = 28


def pymust_dir() -> Path:
    env = os.environ.get("SONOTRACK_SAMPLES")
    if env:
        p = Path(env)
        p = p if p.is_absolute() else REPO / p
        return expanded(p) if p.resolve() == IN_REPO.resolve() else p
    for cand in (REPO.parent / "shared", Path("/work/shared")):
        if (cand / "data" / "pymust_sample").is_dir():
            return cand / "data" / "pymust_sample"
    return expanded(IN_REPO)


def ping_pong(n: int, length: int = FRAMES) -> list[int]:
    """Indices 0..n-1 forward, back, forward ... ``length`` of them."""
    order, i, step = [], 0, 1
    while len(order) < length:
        order.append(i)
        if not 0 <= i + step < n:
            step = -step
        i += step
    return order


def expanded(src: Path) -> Path:
    """The trimmed samples in ``src`` as 28-frame sequences (built once, then reused)."""
    out = EXPANDED / src.name
    if (out / "README.md").exists() or not src.is_dir():
        return out if out.is_dir() else src
    import cv2  # the tests' helpers import this module: OpenCV only when building

    EXPANDED.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=EXPANDED))
    for name in SEQUENCES:
        truth = json.loads((src / name / "truth.json").read_text())
        cap = cv2.VideoCapture(str(src / f"{name}.avi"))
        frames = []
        while True:
            ok, img = cap.read()
            if not ok:
                break
            frames.append(img[:, :, 0].copy())
        order = ping_pong(len(frames))
        w = cv2.VideoWriter(str(tmp / f"{name}.avi"), cv2.CAP_FFMPEG,
                            cv2.VideoWriter_fourcc(*"FFV1"), 25.0, (640, 480), False)
        for i in order:
            w.write(frames[i])
        w.release()
        truth["frames"] = [{**truth["frames"][i], "frame": k} for k, i in enumerate(order)]
        truth["n_frames"] = len(order)
        truth["expanded"] = f"frames {order} of the trimmed copy"
        (tmp / name).mkdir()
        (tmp / name / "truth.json").write_text(json.dumps(truth))
        shutil.copyfile(src / name / "frame_0000.png", tmp / name / "frame_0000.png")
    shutil.copyfile(src / "README.md", tmp / "README.md")
    try:
        tmp.rename(out)
    except OSError:  # built meanwhile by another process: use that one
        shutil.rmtree(tmp, ignore_errors=True)
    return out


PYMUST = pymust_dir()
