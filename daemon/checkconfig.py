"""``sonotrackd check-config [FILE]``: validate a configuration and show what it derives.

Prints the derived physical parameters (gamma, k1, k2, k3, dt), the force balances they keep
and the poles of the discrete system, or the errors (exit status 2 through the CLI). The frame
source is checked as ``sonotrackd run`` checks it, so a configuration that passes here is not
refused at start for its source (an absent grabber is only noted: the daemon waits for it).
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from daemon.config import Settings, load_settings, settings_checksum


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", nargs="?", metavar="FILE", help="configuration (default: built-in)")


def run(args: argparse.Namespace) -> int:
    settings = load_settings(args.file)
    from daemon.service import build_source  # the drivers: only once the file is valid

    build_source(settings, args.file)
    d = settings.design()
    s = settings.snake
    r = d.ratios()
    print(f"configuration: {args.file or '<built-in default>'}  OK")
    print(f"checksum: {settings_checksum(settings):08x}")
    print(
        f"snake: h = {d.harmonics}, Np = {d.points} (base h0 = {s.base_harmonics}, "
        f"N0 = {s.base_points})"
    )
    print("derived parameters:")
    for name, val in (
        ("gamma", d.gamma),
        ("k1", d.k1),
        ("k2", d.k2),
        ("k3", d.k3),
        ("dt", d.dt),
        ("force_scale", d.force_scale),
    ):
        print(f"  {name:<12} {val: .6g}")
    print(f"force balances: alpha = {r['alpha']:.6g}, beta = {r['beta']:.6g}, rho = {r['rho']:.6g}")
    h = d.harmonics
    lam = (d.k1 * h**2 + d.k2 * h**4 + abs(d.k3) * h) / d.gamma
    print(f"bounds: dt < {1 / lam:.6g} (non-oscillating, 3.52), dt < {2 / lam:.6g} (stable, 3.51)")
    poles = d.poles
    uniq = np.unique(np.round(poles, 9))
    print(f"poles ({poles.size}, {uniq.size} distinct): " + ", ".join(f"{p:.6f}" for p in uniq))
    prof = settings.calibration.active_profile()
    print(
        f"calibration: profile {settings.calibration.active!r}: "
        f"{prof.sx_mm_per_px:g} x {prof.sy_mm_per_px:g} mm/px"
    )
    print(f"source: {_describe_source(settings)}")
    return 0


def _describe_source(settings: Settings) -> str:
    src = settings.source
    if src.kind == "phantom":
        return f"phantom {src.phantom.sequence!r} (seed {src.phantom.seed})"
    if src.kind == "video":
        return f"video {src.video.path}"
    c = src.v4l2
    device = f"USB {c.usb_id}" if c.usb_id else c.device
    present = "" if c.usb_id or os.path.exists(c.device) else " (not present now: the daemon " \
        "reports the source lost and waits for it)"
    return f"v4l2 {device} {c.width}x{c.height} {c.fourcc} at {c.fps:g} fps{present}"
