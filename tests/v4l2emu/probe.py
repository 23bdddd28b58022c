"""Read frames from a V4L2 device through ``V4l2Source`` (run under the emulator's LD_PRELOAD).

``python probe.py CONFIG_JSON FRAMES OUT.npz``: opens ``[source.v4l2]`` = CONFIG_JSON, reads
FRAMES frames (bounded waits) and writes their images, seq, capture and read times, bad
reasons, the negotiated mode and the driver's log lines to OUT.npz.
"""

from __future__ import annotations

import json
import logging
import sys
import time

import numpy as np

from daemon.drivers.v4l2 import V4l2Source, V4l2SourceConfig


def main() -> int:
    cfg = V4l2SourceConfig(**json.loads(sys.argv[1]))
    want, out = int(sys.argv[2]), sys.argv[3]
    records: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda r: records.append(f"{r.levelname} {r.getMessage()}")  # type: ignore
    logging.getLogger().addHandler(handler)
    logging.getLogger().setLevel(logging.INFO)
    src = V4l2Source(cfg)
    src.open()
    images, seqs, t_cap, t_read, bad = [], [], [], [], []
    deadline = time.monotonic() + 30.0
    while len(images) < want and time.monotonic() < deadline:
        frame = src.read(0.5)
        if frame is None:
            continue
        t_read.append(time.monotonic())
        images.append(frame.image)
        seqs.append(frame.seq)
        t_cap.append(frame.t_capture_s)
        bad.append(str(frame.meta.get("bad", "")))
    n = src.negotiated
    src.close()
    np.savez(out, images=np.stack(images), seq=np.array(seqs), t_capture=np.array(t_cap),
             t_read=np.array(t_read), bad=np.array(bad),
             negotiated=np.array([n.fourcc, n.width, n.height, n.fps]),
             log=np.array(records))
    return 0


if __name__ == "__main__":
    sys.exit(main())
