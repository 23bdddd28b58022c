"""``sonotrackd check-config [FILE]``: validate a configuration and show what it derives.

Prints the derived physical parameters (gamma, k1, k2, k3, dt), the force balances they keep
and the poles of the discrete system, or the errors (exit status 78, EX_CONFIG, through the
CLI). The frame source is checked as ``sonotrackd run`` checks it, so a configuration that
passes here is not refused at start for its source (an absent grabber is only noted: the daemon
waits for it)."""

from __future__ import annotations

import argparse

import numpy as np

from daemon.config import find_config, load_settings, settings_checksum
from daemon.sources import build_source, describe_source, simulated


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "file", nargs="?", metavar="FILE",
        help="configuration (default: $SONOTRACK_CONFIG, else /etc/sonotrack/sonotrack.toml, "
        "else the built-in defaults)",
    )


def run(args: argparse.Namespace) -> int:
    path, origin = find_config(args.file)
    settings = load_settings(path)
    build_source(settings, path)
    d = settings.design()
    s = settings.snake
    r = d.ratios()
    print(f"configuration: {f'{path} ({origin})' if path else '<built-in default>'}  OK")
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
    note = ""
    if simulated(settings):
        note = (" (simulated: every output says SIMULATED; the installed service runs on it "
                "only with source.allow_simulated = true)"
                if not settings.source.allow_simulated else " (simulated: allowed)")
    print(f"source: {describe_source(settings)}{note}")
    return 0

