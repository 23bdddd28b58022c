"""What the technician sees of a calibration: a terminal table, a JSON report and an annotated
PNG (detected centres numbered along the pattern, used distances in green with their length,
rejected distances and dots in red with the reason)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from daemon.errors import CalibrationError
from tools.nwire import REJECT_REASONS, AxisResult, Calibration, FrameAnalysis

GREEN = (60, 200, 60)
RED = (40, 40, 230)
ORANGE = (0, 150, 255)
YELLOW = (0, 210, 230)
WHITE = (255, 255, 255)
FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass
class Outcome:
    """What happened around the measurement: profile, file, writing, refusals."""

    profile: str | None
    config: str | None
    written: bool = False
    backup: str | None = None
    created_profile: bool = False
    #: calibration.active: whether it names this profile (after writing), and which it names
    active: bool = False
    active_profile: str | None = None
    dry_run: bool = False
    forced: bool = False
    refused: str | None = None
    png: str | None = None
    notes: list[str] = field(default_factory=list)


def _axis_name(axis: str) -> str:
    return "sx" if axis == "x" else "sy"


# --------------------------------------------------------------------------- JSON
def report_dict(cal: Calibration, out: Outcome) -> dict[str, Any]:
    """One JSON-ready object: the result, the counts, the outcome and every frame."""
    d: dict[str, Any] = {
        "pattern": cal.pattern,
        "profile": out.profile,
        "config": out.config,
        "spacing_mm": {"x": cal.spacing_mm[0], "y": cal.spacing_mm[1]},
        "tolerance_mm": cal.tolerance_mm,
    }
    for axis, res in (("x", cal.x), ("y", cal.y)):
        n = _axis_name(axis)
        d[f"{n}_mm_per_px"] = res.mm_per_px if res else None
        d[f"{n}_sigma"] = res.sigma if res else None
        d[f"{axis}_px_per_spacing"] = res.mean_px if res else None
        d[f"{axis}_px_per_spacing_sigma"] = res.sigma_px if res else None
    d.update(
        dots_used=cal.dots_used,
        dots_rejected=cal.dots_rejected,
        distances_used=cal.distances_used,
        distances_rejected=cal.distances_rejected,
        rejected_dots=_reasons(cal.frames),
        frames=len(cal.frames),
        written=out.written,
        backup=out.backup,
        created_profile=out.created_profile,
        active=out.active,
        dry_run=out.dry_run,
        forced=out.forced,
        refused=out.refused,
        png=out.png,
        notes=list(out.notes),
        per_frame=[_frame_dict(f) for f in cal.frames],
    )
    return d


def _frame_dict(f: FrameAnalysis) -> dict[str, Any]:
    return {
        "label": f.label,
        "dots_used": f.dots_used,
        "dots_rejected": f.dots_rejected,
        "distances_used": f.distances_used,
        "distances_rejected": f.distances_rejected,
        "rejected_dots": f.rejected_by_reason(),
        "x_px_per_spacing": f.x.mean_px if f.x else None,
        "y_px_per_spacing": f.y.mean_px if f.y else None,
        "image_area_found": f.area_found,
        "centres_px": [
            [round(d.x_px, 3), round(d.y_px, 3)]
            for d in sorted((d for d in f.dots if d.order is not None), key=lambda d: d.order)
        ],
    }


def _reasons(frames: list[FrameAnalysis]) -> dict[str, int]:
    total: dict[str, int] = {}
    for f in frames:
        for k, v in f.rejected_by_reason().items():
            total[k] = total.get(k, 0) + v
    return total


# --------------------------------------------------------------------------- terminal
def format_table(cal: Calibration, out: Outcome) -> str:
    """A plain-text table: one row per frame, then the result and what was done with it."""
    sx_d, sy_d = cal.spacing_mm
    spacing = " x ".join(f"{v:g}" for v in (sx_d, sy_d) if v is not None)
    title = (
        f"N-wire calibration: {cal.pattern} pattern ({spacing} mm between wires, "
        f"tolerance {cal.tolerance_mm:g} mm)"
    )
    lines = [title + (f", profile {out.profile!r}" if out.profile else "")]
    cols = [("frame", 28), ("dots", 5), ("rej", 4), ("dist", 5), ("rej", 4)]
    axes = [a for a, d in (("x", sx_d), ("y", sy_d)) if d is not None]
    cols += [(f"{a} px/spacing", 13) for a in axes]
    lines.append("  ".join(f"{n:<{w}}" if i == 0 else f"{n:>{w}}" for i, (n, w) in enumerate(cols)))
    for f in cal.frames:
        row = [f"{_short(f.label, 28):<28}", f"{f.dots_used:>5}", f"{f.dots_rejected:>4}",
               f"{f.distances_used:>5}", f"{f.distances_rejected:>4}"]
        for a in axes:
            e = getattr(f, a)
            row.append(f"{e.mean_px:>8.2f}±{e.sigma_px:<4.2f}" if e else f"{'-':>13}")
        lines.append("  ".join(row))
    lines.append(
        f"total: {cal.dots_used} dots used, {cal.dots_rejected} rejected; "
        f"{cal.distances_used} distances used, {cal.distances_rejected} rejected"
    )
    reasons = _reasons(cal.frames)
    if reasons:
        lines.append(
            "rejected dots: "
            + ", ".join(f"{v} {REJECT_REASONS[k]}" for k, v in sorted(reasons.items()))
        )
    for axis, res in (("x", cal.x), ("y", cal.y)):
        lines.append(_result_line(axis, res, cal.pattern))
    lines.extend(_outcome_lines(out))
    return "\n".join(lines)


def _result_line(axis: str, res: AxisResult | None, pattern: str) -> str:
    n = _axis_name(axis)
    if res is None:
        return f"{n}: not measured by the {pattern} pattern"
    return (
        f"{n} = {res.mm_per_px:.5f} ± {res.sigma:.5f} mm/px ({100 * res.relative_sigma:.2f} %), "
        f"{res.spacing_mm:g} mm over {res.mean_px:.2f} ± {res.sigma_px:.2f} px, "
        f"{res.distances} distances"
    )


def _outcome_lines(out: Outcome) -> list[str]:
    lines = list(out.notes)
    if out.written:
        lines.append(
            f"written: {out.config} [calibration.profiles.{out.profile}]"
            + (" (new profile)" if out.created_profile else "")
            + f"; previous file kept as {out.backup}"
        )
        if out.active:
            lines.append(f"calibration.active = {out.profile!r}: a running daemon applies it on "
                         "SIGHUP (systemctl reload sonotrackd)")
        else:
            lines.append(f"not active: the daemon keeps profile {out.active_profile!r} "
                         "(--activate makes this one active, applied on SIGHUP)")
    elif out.refused:
        lines.append(f"NOT written: {out.refused}")
    elif out.dry_run:
        lines.append("dry run: nothing written")
    if out.png:
        lines.append(f"annotated picture: {out.png}")
    return lines


def _short(text: str, n: int) -> str:
    return text if len(text) <= n else "..." + text[-(n - 3) :]


# --------------------------------------------------------------------------- PNG
def render_png(
    image: np.ndarray,
    fa: FrameAnalysis,
    path: str | Path,
    cal: Calibration | None = None,
    frame_note: str = "",
) -> Path:
    """Draw what was measured on ``image`` and write it to ``path`` (PNG)."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    h, w = gray.shape
    S = 2 if max(h, w) < 1000 else 1
    big = cv2.resize(gray, (w * S, h * S), interpolation=cv2.INTER_LINEAR)
    canvas = cv2.cvtColor(big, cv2.COLOR_GRAY2BGR)

    def at(x: float, y: float) -> tuple[int, int]:
        return int(round((x + 0.5) * S - 0.5)), int(round((y + 0.5) * S - 0.5))

    if fa.area_polygon is not None:
        cv2.polylines(canvas, [np.array([at(x, y) for x, y in fa.area_polygon], np.int32)],
                      True, YELLOW, 1, cv2.LINE_AA)
    for st in fa.steps:
        a, b = fa.dots[st.a], fa.dots[st.b]
        pa, pb = at(a.x_px, a.y_px), at(b.x_px, b.y_px)
        if st.status == "used":
            cv2.line(canvas, pa, pb, GREEN, 2, cv2.LINE_AA)
            label, colour = f"{st.length_px:.1f}", GREEN
        else:
            _dashed(canvas, pa, pb, RED)
            label, colour = f"{st.status} {st.length_px:.0f}", RED
        _label_beside(canvas, pa, pb, label, colour)
    for d in fa.dots:
        c = at(d.x_px, d.y_px)
        if d.status == "used":
            cv2.circle(canvas, c, 8, GREEN, 2, cv2.LINE_AA)
            _text(canvas, str((d.order or 0) + 1), (c[0] - 5, c[1] - 12), WHITE, 0.5)
        elif d.status in REJECT_REASONS:
            colour = ORANGE if d.status == "isolated" else RED
            r = 6
            cv2.line(canvas, (c[0] - r, c[1] - r), (c[0] + r, c[1] + r), colour, 2, cv2.LINE_AA)
            cv2.line(canvas, (c[0] - r, c[1] + r), (c[0] + r, c[1] - r), colour, 2, cv2.LINE_AA)
            _text(canvas, d.status.replace("_", "-"), (c[0] + 9, c[1] + 16), colour, 0.4)
        else:
            cv2.circle(canvas, c, 5, ORANGE, 1, cv2.LINE_AA)

    head = [f"N-wire {fa.pattern}: {fa.label}" + (f"  ({frame_note})" if frame_note else "")]
    if fa.problem:
        head.append(fa.problem)
    else:
        res = []
        if cal is not None:
            for axis, r in (("x", cal.x), ("y", cal.y)):
                if r is not None:
                    res.append(f"{_axis_name(axis)} = {r.mm_per_px:.4f} +- {r.sigma:.4f} mm/px")
        res.append(f"dots {fa.dots_used} used, {fa.dots_rejected} rejected")
        res.append(f"distances {fa.distances_used} used, {fa.distances_rejected} rejected")
        head.append(" | ".join(res))
    foot = ("green: used distance (length px), numbers: order along the pattern; "
            "red: rejected distance / dot (reason); yellow: image area searched")
    out = _with_bands(canvas, head, foot, problem=bool(fa.problem))
    p = Path(path)
    try:
        ok = cv2.imwrite(str(p), out)
    except cv2.error:
        ok = False
    if not ok:
        raise CalibrationError(f"{p}: cannot write the PNG report ({_why_unwritable(p)})")
    return p


def _with_bands(canvas: np.ndarray, head: list[str], foot: str, problem: bool) -> np.ndarray:
    h, w = canvas.shape[:2]
    scale = 0.55
    top = np.zeros((14 + 24 * len(head), w, 3), np.uint8)
    for i, line in enumerate(head):
        colour = RED if (problem and i == 1) else WHITE
        _fit_text(top, line, (8, 24 + 24 * i), colour, scale, w - 16)
    bottom = np.zeros((28, w, 3), np.uint8)
    _fit_text(bottom, foot, (8, 19), (200, 200, 200), 0.42, w - 16)
    return np.vstack([top, canvas, bottom])


def _fit_text(img, text, org, colour, scale, max_w) -> None:
    while scale > 0.3 and cv2.getTextSize(text, FONT, scale, 1)[0][0] > max_w:
        scale -= 0.03
    cv2.putText(img, text, org, FONT, scale, colour, 1, cv2.LINE_AA)


def _text(img, text, org, colour, scale) -> None:
    cv2.putText(img, text, org, FONT, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, FONT, scale, colour, 1, cv2.LINE_AA)


def _label_beside(img, pa, pb, text, colour) -> None:
    mx, my = (pa[0] + pb[0]) / 2, (pa[1] + pb[1]) / 2
    dx, dy = pb[0] - pa[0], pb[1] - pa[1]
    n = math.hypot(dx, dy) or 1.0
    nx, ny = -dy / n, dx / n
    if ny < 0:  # keep labels below / right of the line, away from the order numbers
        nx, ny = -nx, -ny
    tw, th = cv2.getTextSize(text, FONT, 0.4, 1)[0]
    org = (int(mx + 14 * nx - tw / 2), int(my + 14 * ny + th / 2))
    _text(img, text, org, colour, 0.4)


def _dashed(img, pa, pb, colour, dash_px: int = 6) -> None:
    n = max(1, int(math.hypot(pb[0] - pa[0], pb[1] - pa[1]) // dash_px))
    for i in range(0, n, 2):
        t0, t1 = i / n, min(1.0, (i + 1) / n)
        p0 = (int(pa[0] + (pb[0] - pa[0]) * t0), int(pa[1] + (pb[1] - pa[1]) * t0))
        p1 = (int(pa[0] + (pb[0] - pa[0]) * t1), int(pa[1] + (pb[1] - pa[1]) * t1))
        cv2.line(img, p0, p1, colour, 2, cv2.LINE_AA)


def _why_unwritable(p: Path) -> str:
    """The likely reason OpenCV could not write ``p`` (it says nothing itself)."""
    if p.is_dir():
        return "it is a folder"
    if p.suffix.lower() != ".png":
        return "the name must end in .png"
    folder = p.parent
    if not folder.is_dir():
        return f"no folder {folder}"
    if not os.access(folder, os.W_OK):
        return f"folder {folder} is not writable"
    try:
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return f"folder {folder} is on a read-only file system"
    except OSError:
        pass
    return "disk full or write refused"
