"""``python -m bench [NAME ...]``: run the benchmarks side by side and print their tables."""

from __future__ import annotations

import importlib
import os
import platform
import sys

# one core for every method: numpy's BLAS (scikit-image's snake) on one thread as well
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import cv2  # noqa: E402

BENCHES = {
    "tracker": "bench.tracker_compare",
    "hard": "bench.hard_cases",
    "neighbours": "bench.neighbour_variants",
    "soak": "bench.soak",
    "modbus": "bench.modbus_load",
    "modbus_fuzz": "bench.modbus_fuzz",
    "viewer": "bench.viewer",
    "stall": "bench.loop_stall",
    "v4l2": "bench.v4l2_latency",
    "servo": "bench.servo",
    "record": "bench.record_drops",
    "pymust_eval": "bench.pymust_eval",
}
# benches that take arguments: ``python -m bench pymust_eval DIR`` passes DIR to its run()
TAKES_ARGS = {"pymust_eval"}


def main(argv: list[str]) -> int:
    cv2.setNumThreads(1)
    names = [a for a in argv if a in BENCHES]
    extra = [a for a in argv if a not in BENCHES]
    if extra and not TAKES_ARGS.intersection(names):
        print(f"bench: unknown benchmark {extra[0]!r}; known: {', '.join(BENCHES)}",
              file=sys.stderr)
        return 2
    names = names or list(BENCHES)
    print(
        f"# sonotrack benchmarks\n\nmachine: {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores; OpenCV {cv2.__version__} on 1 thread, BLAS on "
        f"{os.environ['OPENBLAS_NUM_THREADS']}; "
        f"Python {platform.python_version()}\n"
    )
    status = 0
    for name in names:
        try:
            mod = importlib.import_module(BENCHES[name])
        except ImportError as err:
            print(f"## {name}\n\nnot available: {err}\n")
            status = 1
            continue
        print(mod.run(*extra) if name in TAKES_ARGS else mod.run())
        print()
        sys.stdout.flush()
    return status


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
