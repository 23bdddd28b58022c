"""Command-line value types shared by the subcommands: each refuses with one clear line."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def _number(text: str, kind: type, what: str) -> float:
    try:
        v = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a {what}: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return v


def positive_float(text: str) -> float:
    v = _number(text, float, "number")
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def non_negative_float(text: str) -> float:
    v = _number(text, float, "number")
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"must be zero or positive, got {text!r}")
    return v


def count(text: str) -> int:
    """A whole number of at least 1 (frames, dots)."""
    v = int(_number(text, int, "whole number"))
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def floats(n: int, what: str) -> Callable[[str], tuple[float, ...]]:
    """A parser for exactly ``n`` finite numbers separated by commas (``what``: the option)."""

    def parse(text: str) -> tuple[float, ...]:
        try:
            vals = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{what} needs {n} numbers separated by commas"
            ) from None
        if len(vals) != n:
            raise argparse.ArgumentTypeError(f"{what} needs {n} numbers separated by commas")
        if not all(math.isfinite(v) for v in vals):
            raise argparse.ArgumentTypeError(f"{what} {text}: every number must be finite")
        return vals

    return parse
