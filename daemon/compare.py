"""``sonotrackd compare A.jsonl B.jsonl``: how far two runs' features are apart, per field.

Each file is either a replay's output (one line per frame and target) or a recording's index
(``DIR/frames.jsonl``, or the recording directory itself: its published vectors). Records are
matched by (source frame seq, target id); for each field the maximum and median absolute
difference and the number of frames that differ are printed, and the exit status is 1 when
any field's maximum exceeds its tolerance (``--tolerance 0``, the default, asks for the same
numbers bit for bit), or when a frame or target is in one file only.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from daemon.errors import SourceError, UsageError
from daemon.features import FEATURE_FIELDS
from daemon.journal import json_lines

#: the fields compared, numbers first; valid as 0/1; status and stop as same/different
NUMERIC = (*FEATURE_FIELDS, "quality", "iterations")
FLAGS = ("valid",)
LABELS = ("status", "stop")
Key = tuple[int, int]


def _target_record(t: dict[str, Any]) -> dict[str, Any]:
    """A recorded target as a replay prints it (features only where tracking or valid)."""
    shown = t.get("valid") or t.get("status") == "tracking"
    rec = {k: (t.get(k) if shown else None) for k in FEATURE_FIELDS}
    rec.update({k: t.get(k) for k in ("quality", "iterations", "valid", "status", "stop")})
    return rec


def load(path: str | Path) -> dict[Key, dict[str, Any]]:
    """(frame seq, target id) -> record, from a replay's output or a recording's index."""
    p = Path(path)
    if p.is_dir():
        p = p / "frames.jsonl"
    out: dict[Key, dict[str, Any]] = {}
    for n, line in json_lines(p):
        if "event" in line:
            continue
        if "features" in line:  # a recording's index: frames only (heartbeats repeat them)
            if not line.get("file"):
                continue
            for t in line["features"].get("targets", ()):
                if int(t["target_id"]) >= 0:
                    out[(int(line["seq"]), int(t["target_id"]))] = _target_record(t)
        elif "frame" in line and "target" in line:
            if int(line["target"]) >= 0:  # -1: no target on that frame
                out.setdefault((int(line["frame"]), int(line["target"])), line)
        else:
            raise SourceError(f"{p}:{n}: neither a replay line nor a recording line")
    return out


def _diff(a: Any, b: Any, name: str) -> float:
    if name in LABELS:
        return 0.0 if a == b else 1.0
    if a is None or b is None:
        return 0.0 if a is None and b is None else math.inf
    d = abs(float(a) - float(b))
    return 0.0 if d == 0.0 or math.isnan(d) and a == b else d


@dataclass(slots=True)
class FieldStats:
    name: str
    diffs: list[float] = field(default_factory=list)
    frames: set[int] = field(default_factory=set)

    @property
    def max(self) -> float:
        return max(self.diffs, default=0.0)

    @property
    def median(self) -> float:
        return statistics.median(self.diffs) if self.diffs else 0.0


def compare(a: dict[Key, dict[str, Any]], b: dict[Key, dict[str, Any]],
            ) -> tuple[list[FieldStats], list[Key], list[Key]]:
    """Per-field differences over the common keys, and the keys in one file only."""
    stats = [FieldStats(n) for n in (*NUMERIC, *FLAGS, *LABELS)]
    common = sorted(a.keys() & b.keys())
    for key in common:
        ra, rb = a[key], b[key]
        for s in stats:
            d = _diff(ra.get(s.name), rb.get(s.name), s.name)
            s.diffs.append(d)
            if d:
                s.frames.add(key[0])
    return stats, sorted(a.keys() - b.keys()), sorted(b.keys() - a.keys())


def parse_tolerances(items: list[str] | None) -> tuple[float, dict[str, float]]:
    """``--tolerance 1e-6`` (every field) and ``--tolerance cx_px=0.5`` (one field)."""
    default, per = 0.0, {}
    known = {*NUMERIC, *FLAGS, *LABELS}
    for item in items or ():
        name, _, value = item.rpartition("=")
        try:
            v = float(value)
        except ValueError:
            raise UsageError(f"--tolerance {item}: not a number") from None
        if not v >= 0:
            raise UsageError(f"--tolerance {item}: must be 0 or more")
        if not name:
            default = v
        elif name not in known:
            raise UsageError(f"--tolerance {item}: no field {name!r} (have {', '.join(known)})")
        else:
            per[name] = v
    return default, per


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("a", metavar="A.jsonl", help="a replay's output or a recording (its index)")
    p.add_argument("b", metavar="B.jsonl", help="the other one")
    p.add_argument("--tolerance", action="append", metavar="[FIELD=]VALUE",
                   help="largest difference allowed (default 0: the same numbers); "
                        "repeat for single fields")


def run(args: argparse.Namespace) -> int:
    default, per = parse_tolerances(args.tolerance)
    a, b = load(args.a), load(args.b)
    stats, only_a, only_b = compare(a, b)
    frames = len({k[0] for k in a.keys() & b.keys()})
    print(f"{len(a.keys() & b.keys())} records compared ({frames} frames)")
    print(f"{'field':<16}{'max':>14}{'median':>14}  frames differing")
    failed = False
    for s in stats:
        tol = per.get(s.name, default)
        over = s.max > tol
        failed |= over
        print(f"{s.name:<16}{s.max:>14.6g}{s.median:>14.6g}  {len(s.frames)}"
              f"{'  > tolerance ' + format(tol, 'g') if over else ''}")
    for what, keys in (("A", only_a), ("B", only_b)):
        if keys:
            failed = True
            shown = ", ".join(f"{f}/{t}" for f, t in keys[:8])
            print(f"only in {what}: {len(keys)} (frame/target: {shown}"
                  f"{', ...' if len(keys) > 8 else ''})")
    if not (a.keys() & b.keys()):
        print("nothing in common", file=sys.stderr)
        failed = True
    return 1 if failed else 0
