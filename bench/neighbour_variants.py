"""Neighbour variants: the pymust samples' three targets, each with a dark disc beside or below
it (``hard_cases.neighbour_frames``) over a grid of the disc's size, level and overlap, tracked
from a seed at the truth's centre with no time budget.

Grid: disc radius 15, 20, 30 and 45 px (the targets' are 35-46 px) as dark as the targets
(-14 dB), and 30 px discs greyer (-8 dB) and darker (-20 dB) than them; overlaps of the edges
2, 6 and 12 px; left, right and below (not above: the PSF's axial tail lights the target's top
from the speckle above, which a neighbour there would darken and this log-domain shift does
not). 162 sequences of 28 frames. Per group (level, radius, overlap; 9 sequences each): frames
valid and within bounds (centroid <= 3 px, area <= 15 %) and wrong-valid frames (valid but
outside them), the product's promise.

``python -m bench.neighbour_variants`` (``make bench`` runs it with the rest).
"""

from __future__ import annotations

from bench.hard_cases import (
    NEIGHBOUR_SIDES,
    SAMPLE_CASES,
    SAMPLES,
    CaseRun,
    neighbour_frames,
    track,
)

LEVELS_RADII_DB_PX = ((-14.0, 15.0), (-14.0, 20.0), (-14.0, 30.0), (-14.0, 45.0), (-8.0, 30.0),
                      (-20.0, 30.0))
OVERLAPS_PX = (2, 6, 12)


def run_grid() -> dict[tuple[float, float, int], list[CaseRun]]:
    """(level dB, radius px, overlap px) -> the runs of the 9 sequences of that group."""
    groups: dict[tuple[float, float, int], list[CaseRun]] = {}
    for db, radius in LEVELS_RADII_DB_PX:
        for ov in OVERLAPS_PX:
            runs = groups.setdefault((db, radius, ov), [])
            for s, k in SAMPLE_CASES.values():
                for side in NEIGHBOUR_SIDES:
                    name = f"{s[:8]}[{k}]_{side}_{ov}_{db:g}dB_r{radius:g}"
                    runs.append(track(name, neighbour_frames(s, k, side, ov, radius, db)))
    return groups


def table(groups: dict[tuple[float, float, int], list[CaseRun]]) -> list[str]:
    lines = [
        "| level dB | radius px | overlap px | sequences | frames | valid+ok % | wrong-valid "
        "| sequences with wrong-valid |",
        "|---|---|---|---|---|---|---|---|",
    ]
    total_frames = total_wrong = 0
    for (db, radius, ov), runs in groups.items():
        frames = sum(r.frames for r in runs)
        ok = sum(r.ok_fraction * r.frames for r in runs)
        wrong = sum(r.wrong_valid for r in runs)
        bad = sum(1 for r in runs if r.wrong_valid)
        total_frames += frames
        total_wrong += wrong
        lines.append(f"| {db:g} | {radius:g} | {ov} | {len(runs)} | {frames} | "
                     f"{100 * ok / max(frames, 1):.0f} | {wrong} | {bad} |")
    lines.append(f"\n{total_wrong} wrong-valid frames of {total_frames}.")
    return lines


def run() -> str:
    head = "## Neighbour variants of the pymust samples (tracked from a seed, no time budget)\n"
    if not SAMPLES.is_dir():
        return head + f"\nno samples at {SAMPLES}\n"
    return head + "\n" + "\n".join(table(run_grid())) + "\n"


if __name__ == "__main__":
    print(run())
