"""``sonotrackd calibrate``: pixel spacing of one depth setting from N-wire phantom pictures.

    sonotrackd calibrate IMAGE... --pattern {horizontal,vertical,diagonal} --profile NAME
        [--config FILE] [--activate] [--spacing-mm X[,Y]] [--frames N] [--dry-run] [--json]
        [--png FILE]

IMAGE: image files, video files (every frame) or folders of images; with none, ``--frames``
frames (default 10) are grabbed from the configuration's frame source. The result goes into
``[calibration.profiles.NAME]`` of the configuration (``--config``, else ``$SONOTRACK_CONFIG``,
else /etc/sonotrack/sonotrack.toml; comments kept, atomic, with a backup) unless ``--dry-run``,
and ``--activate`` makes it ``calibration.active``; it is refused when the uncertainty is above
``--max-rel-sigma`` or a frame has fewer than ``--min-dots`` usable wires (``--force`` writes
anyway). Bad input (unreadable, black or blank pictures, no pattern, frames that disagree) is
one line and exit status 2, with the configuration untouched. ``--self-test`` measures the
built-in synthetic phantom."""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from daemon.argtypes import count, non_negative_float, positive_float
from daemon.config import find_config, load_settings
from daemon.errors import CalibrationError
from tools import calib_input, calib_report, config_write, nwire
from tools.nwire import DEFAULT_SPACING_MM, PATTERNS, Calibration

DEFAULT_GRAB_FRAMES = 10
DEFAULT_MAX_REL_SIGMA = 0.05
DEFAULT_MIN_DOTS = 5
#: accuracy the self-test demands of the synthetic phantom, relative, per pattern
SELF_TEST_TOLERANCE = {"horizontal": 0.01, "vertical": 0.01, "diagonal": 0.02}
SELF_TEST_MM_PER_PX = (0.24, 0.31, 0.39)  # the thesis's 7.5, 10 and 13 cm settings


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "images", nargs="*", metavar="IMAGE",
        help="image or video files, or folders of images; none: grab from the configured source",
    )
    parser.add_argument("--pattern", choices=PATTERNS, help="the phantom's wire pattern")
    parser.add_argument("--profile", metavar="NAME", help="calibration profile (depth setting)")
    parser.add_argument(
        "--config", metavar="FILE",
        help="configuration to read and write (default: $SONOTRACK_CONFIG, else "
        "/etc/sonotrack/sonotrack.toml)",
    )
    parser.add_argument(
        "--activate", action="store_true",
        help="also make the profile the active one (calibration.active)",
    )
    parser.add_argument(
        "--spacing-mm", metavar="X[,Y]",
        help="real wire spacing (default 15 horizontal, 10 vertical, 7.5,5 diagonal)",
    )
    parser.add_argument(
        "--tolerance-mm", type=non_negative_float, default=nwire.DEFAULT_TOLERANCE_MM, metavar="MM",
        help="machining tolerance of the spacing (default 0.1)",
    )
    parser.add_argument(
        "--frames", type=count, metavar="N",
        help=f"frames to grab from the source (default {DEFAULT_GRAB_FRAMES}); "
        "with video files: at most N frames of each",
    )
    parser.add_argument(
        "--depth-mm", type=positive_float, metavar="MM", help="record the depth setting too"
    )
    parser.add_argument(
        "--max-rel-sigma", type=positive_float, default=DEFAULT_MAX_REL_SIGMA, metavar="R",
        help=f"refuse above this relative uncertainty (default {DEFAULT_MAX_REL_SIGMA})",
    )
    parser.add_argument(
        "--min-dots", type=count, default=DEFAULT_MIN_DOTS, metavar="N",
        help=f"refuse with fewer usable wires in a frame (default {DEFAULT_MIN_DOTS})",
    )
    parser.add_argument(
        "--area", metavar="X0,Y0,X1,Y1",
        help="search only this rectangle (default: roi.polygon if set, else found in the picture)",
    )
    parser.add_argument("--png", metavar="FILE", help="write an annotated picture of a frame")
    parser.add_argument("--force", action="store_true", help="write despite a refusal")
    parser.add_argument("--dry-run", action="store_true", help="measure and report, write nothing")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--self-test", action="store_true",
        help="measure the synthetic phantom at 0.24/0.31/0.39 mm/px and compare with the truth",
    )


def parse_spacing(text: str | None, pattern: str) -> tuple[float | None, float | None]:
    """The real spacing per axis for ``pattern`` from ``X`` or ``X,Y``."""
    default = DEFAULT_SPACING_MM[pattern]
    if text is None:
        return default
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise CalibrationError(f"--spacing-mm {text!r}: not a number or X,Y pair") from None
    if not all(math.isfinite(v) and v > 0 for v in values):
        raise CalibrationError(f"--spacing-mm {text!r}: spacings must be positive")
    if pattern == "diagonal":
        if len(values) != 2:
            raise CalibrationError(f"--spacing-mm {text!r}: the diagonal pattern needs X,Y")
        return values[0], values[1]
    if len(values) != 1:
        raise CalibrationError(f"--spacing-mm {text!r}: the {pattern} pattern needs one value")
    return (values[0], None) if pattern == "horizontal" else (None, values[0])


def parse_area(text: str) -> np.ndarray:
    try:
        x0, y0, x1, y1 = (float(v) for v in text.split(","))
    except ValueError:
        raise CalibrationError(f"--area {text!r}: give X0,Y0,X1,Y1 in pixels") from None
    if not (x1 > x0 and y1 > y0):
        raise CalibrationError(f"--area {text!r}: needs X1 > X0 and Y1 > Y0")
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def run(args: argparse.Namespace) -> int:
    if args.self_test:
        return self_test(args)
    if args.pattern is None:
        raise CalibrationError("--pattern is required (horizontal, vertical or diagonal)")
    if args.profile is None:
        raise CalibrationError("--profile NAME is required (the depth setting's profile)")
    pattern, profile = args.pattern, config_write.check_profile_name(args.profile)
    spacing = parse_spacing(args.spacing_mm, pattern)
    path, origin = find_config(args.config)
    config = str(path) if path is not None else None
    settings = load_settings(path)
    target = None
    if not args.dry_run:
        if path is None:
            raise CalibrationError(
                "nothing to write into: give --config FILE (the daemon's configuration) "
                "or --dry-run"
            )
        target = config_write.check_writable(path)
    if args.area:
        polygon = parse_area(args.area)
    elif settings.roi.mode == "polygon" and settings.roi.polygon:
        polygon = np.array(settings.roi.polygon, float)
    else:
        polygon = None

    if args.images:
        frames = calib_input.load_paths(args.images, args.frames)
    else:
        frames = calib_input.grab_frames(settings, args.frames or DEFAULT_GRAB_FRAMES)
    params = nwire.DetectionParams(area_margin_px=settings.roi.margin_px)
    analyses: list[nwire.FrameAnalysis] = []
    bad: int | None = None
    for i, f in enumerate(frames):  # stop at the first unusable frame: say so at once
        analyses.append(nwire.analyse_frame(f.image, pattern, f.label, params, polygon))
        if analyses[-1].problem:
            bad = i
            break
    if bad is not None:
        where = ""
        if args.png:
            note = f"frame {bad + 1} of {len(frames)}"
            calib_report.render_png(frames[bad].image, analyses[bad], args.png, None, note)
            where = f" (annotated picture: {args.png})"
        raise CalibrationError(f"{analyses[bad].label}: {analyses[bad].problem}{where}")
    cal = nwire.combine(analyses, spacing, args.tolerance_mm)

    out = calib_report.Outcome(
        profile, config, dry_run=args.dry_run, forced=args.force, png=args.png,
        active_profile=settings.calibration.active,
    )
    out.notes.append(f"configuration: {f'{path} ({origin})' if path else '<built-in default>'}")
    out.created_profile = profile not in settings.calibration.profiles
    refusal = quality_problem(cal, args.max_rel_sigma, args.min_dots)
    if refusal and args.force:
        out.notes.append(f"forced despite: {refusal}")
    elif refusal:
        out.refused = refusal
    if out.created_profile:
        for axis, res in (("sx", cal.x), ("sy", cal.y)):
            if res is None:
                out.notes.append(
                    f"{axis}_mm_per_px: not measured by the {pattern} pattern; the new profile "
                    f"{profile!r} keeps the default until it is"
                )
    if args.png:
        note = f"frame 1 of {len(frames)}"
        calib_report.render_png(frames[0].image, analyses[0], args.png, cal, note)

    if target is not None and not out.refused:
        res = config_write.write_profile(
            target, profile, profile_values(cal, args.depth_mm), activate=args.activate
        )
        out.written, out.backup = True, str(res.backup)
        out.created_profile = res.created_profile
        if res.new_id is not None:
            out.notes.append(f"new profile {profile!r}: id = {res.new_id} (its number in the "
                             "registers' profile_index and cmd_profile)")
        out.active = res.activated or settings.calibration.active == profile

    if args.json:
        print(json.dumps(calib_report.report_dict(cal, out), indent=2))
    else:
        print(calib_report.format_table(cal, out))
    if out.refused:
        raise CalibrationError(
            f"not written: {out.refused} (--force writes anyway)"
            if not args.dry_run else f"result refused: {out.refused}"
        )
    return 0


def quality_problem(cal: Calibration, max_rel_sigma: float, min_dots: int) -> str | None:
    """Why this result should not be written, or None."""
    for name, res in (("sx", cal.x), ("sy", cal.y)):
        if res is not None and res.relative_sigma > max_rel_sigma:
            return (
                f"uncertainty of {name} is {100 * res.relative_sigma:.1f} %, above the limit "
                f"{100 * max_rel_sigma:.1f} % (--max-rel-sigma)"
            )
    worst = min(cal.frames, key=lambda f: f.dots_used)
    if worst.dots_used < min_dots:
        return (
            f"too few wires: {worst.dots_used} usable in {worst.label}, need {min_dots} "
            "(--min-dots)"
        )
    return None


def profile_values(cal: Calibration, depth_mm: float | None) -> dict[str, float]:
    """The keys to write: measured axes (6 significant digits, uncertainty 3) and the depth."""
    values: dict[str, float] = {}
    for name, res in (("sx", cal.x), ("sy", cal.y)):
        if res is not None:
            values[f"{name}_mm_per_px"] = float(f"{res.mm_per_px:.6g}")
            values[f"{name}_sigma"] = float(f"{res.sigma:.3g}")
    if depth_mm is not None:
        values["depth_mm"] = float(depth_mm)
    return values


# --------------------------------------------------------------------------- self-test
def self_test(args: argparse.Namespace) -> int:
    """Measure the synthetic phantom (with a missing wire, extra reflections and overlays) at
    the thesis's three depth settings and compare with its truth. Writes nothing; exit 0 when
    every result is within tolerance and its uncertainty covers the truth, else 1."""
    from tools.nwire_phantom import PhantomSpec, render

    patterns = [args.pattern] if args.pattern else list(PATTERNS)
    rows = []
    for pattern in patterns:
        spacing = parse_spacing(args.spacing_mm, pattern)
        for k, s in enumerate(SELF_TEST_MM_PER_PX):
            step = (spacing[0] or 0.0, spacing[1] or 0.0)
            spec = PhantomSpec(pattern=pattern, sx_mm_per_px=s, step_mm=step, missing=(1,),
                               extra_reflections=3, seed=100 + k)
            ph = render(spec)
            fa = nwire.analyse_frame(ph.image, pattern, f"synthetic {pattern} {s} mm/px")
            if fa.problem:
                rows.append({"pattern": pattern, "truth": s, "ok": False, "problem": fa.problem})
                continue
            cal = nwire.combine([fa], spacing, args.tolerance_mm)
            for axis, res in (("sx", cal.x), ("sy", cal.y)):
                if res is None:
                    continue
                err = res.mm_per_px / s - 1.0
                ok = abs(err) <= SELF_TEST_TOLERANCE[pattern] and abs(
                    res.mm_per_px - s
                ) <= 2 * res.sigma
                rows.append({"pattern": pattern, "axis": axis, "truth": s,
                             "measured": res.mm_per_px, "sigma": res.sigma,
                             "error_rel": err, "ok": ok})
    passed = all(r["ok"] for r in rows)
    if args.json:
        print(json.dumps({"passed": passed, "results": rows}, indent=2))
    else:
        print("self-test on the synthetic N-wire phantom (1 wire missing, 3 extra reflections)")
        for r in rows:
            if "problem" in r:
                print(f"  {r['pattern']:<10} {r['truth']:.2f} mm/px  FAIL  {r['problem']}")
                continue
            print(f"  {r['pattern']:<10} {r['axis']} truth {r['truth']:.4f}  measured "
                  f"{r['measured']:.4f} ± {r['sigma']:.4f}  error {100 * r['error_rel']:+.2f} %"
                  f"  {'ok' if r['ok'] else 'FAIL'}")
        print("self-test passed" if passed else "self-test FAILED")
    if not passed:
        print("sonotrackd calibrate: self-test failed", file=sys.stderr)
    return 0 if passed else 1
