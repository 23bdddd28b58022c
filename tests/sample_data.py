"""The pymust samples for the tests: ``bench.samples`` decides where they are (the shared
copy, ``$SONOTRACK_SAMPLES``, or the trimmed copy in ``tests/data``).
``SONOTRACK_SAMPLES=tests/data/pymust_sample make test`` runs the suite as a fresh clone."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/ is not installed

from bench.samples import IN_REPO, PYMUST, pymust_dir  # noqa: E402

__all__ = ["IN_REPO", "PYMUST", "pymust_dir"]
