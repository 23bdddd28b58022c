"""Make ``tests/data/pymust_sample``: the first frames of the shared pymust samples, so the
suite runs in a fresh clone without ``../shared`` (``tests/sample_data.py`` finds it).

    python tests/data/trim_pymust.py /work/shared/data/pymust_sample [FRAMES]

Frames are copied bit for bit (lossless FFV1, gray, as the originals); truth.json keeps the
first FRAMES frame records with their polygons rounded to 1/1000 px (the area and moments
as computed by the generator), and says so under ``trimmed``.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

OUT = Path(__file__).resolve().parent / "pymust_sample"
SAMPLES = ("sample01_irregular", "sample02_two_targets")


def _round_polygons(obj):
    if isinstance(obj, dict):
        return {k: (np.round(np.asarray(v, float), 3).tolist() if k == "polygon"
                    else _round_polygons(v)) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_round_polygons(v) for v in obj]
    return obj


def trim(src: Path, name: str, frames: int) -> None:
    cap = cv2.VideoCapture(str(src / f"{name}.avi"))
    out = OUT / f"{name}.avi"
    w = cv2.VideoWriter(str(out), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"FFV1"), 25.0,
                        (640, 480), False)
    kept = []
    for _ in range(frames):
        ok, img = cap.read()
        assert ok
        kept.append(np.ascontiguousarray(img[:, :, 0]))
        w.write(kept[-1])
    w.release()
    back = cv2.VideoCapture(str(out))
    for img in kept:  # bit for bit, or no copy at all
        ok, again = back.read()
        assert ok and np.array_equal(again[:, :, 0], img)
    truth = json.loads((src / name / "truth.json").read_text())
    truth["frames"] = _round_polygons(truth["frames"][:frames])
    truth["trimmed"] = (f"first {frames} of {truth['n_frames']} frames of the shared sample; "
                        "polygon vertices rounded to 0.001 px")
    truth["n_frames"] = frames
    (OUT / name).mkdir(parents=True, exist_ok=True)
    (OUT / name / "truth.json").write_text(json.dumps(truth, separators=(",", ":")))
    shutil.copyfile(src / name / "frame_0000.png", OUT / name / "frame_0000.png")


def main() -> None:
    src = Path(sys.argv[1])
    frames = int(sys.argv[2]) if len(sys.argv) > 2 else 10
    OUT.mkdir(parents=True, exist_ok=True)
    for name in SAMPLES:
        trim(src, name, frames)
    readme = (src / "README.md").read_text()
    (OUT / "README.md").write_text(
        f"# Trimmed copy (tests/data/trim_pymust.py): the first {frames} frames of each "
        "sequence, truth polygons rounded to 0.001 px. The original README follows.\n\n"
        + readme)


if __name__ == "__main__":
    main()
