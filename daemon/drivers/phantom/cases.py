"""The phantom's hard cases: fast motion, touching neighbours, bright edges, low contrast, small
and large targets, real scanner layouts. Each is a ``SequenceSpec`` with exact truth, played by
name like the six base sequences (``render("move_up_8", i)``, ``[source.phantom] sequence``).

* ``move_{up,down,left,right}_{2,5,8,12,20}``: target and tissue translate (frozen speckle)
  at 2-20 px a frame: still for 3 frames, a 4-frame smooth ramp up, constant speed, a ramp
  down, still for 2 frames (the probe starts and stops); the speckle decorrelates by 5 % a
  frame (complex correlation 0.95), 2 % a frame in the slower cases; ``move_up_left_8``,
  ``move_down_right_8``, ``move_up_right_12``, ``move_down_left_12``: the same along a
  diagonal (across and in depth at once); ``turn_{up,down,left,right}_{8,12}``: the same
  ramp and speed, then at once the same speed back (a probe's jerk: the prediction misses
  by twice the speed, 16-24 px), a ramp down near the start;
* ``neighbour_touch``, ``neighbour_overlap``, ``neighbour_below``: a dark disc (radius 24 px)
  touching the target's edge, or overlapping it by 8 px (0.8 mm) beside or below it, the
  tissue drifting slowly; ``neighbour_approach``: the disc slides from 25 px away to 8 px
  into the target's edge and back;
* ``bright_edge``, ``bright_cross``: a bright fascia-like band (+11 dB, 8 px thick) along the
  target's upper edge or across its side, bright only outside the target;
* ``contrast_m12`` .. ``contrast_m5``: target-to-surround contrast of -12 .. -5 dB in gray
  level (``contrast_db``; CNR about 2 at -8 dB), drifting slowly;
* ``radius_10`` .. ``radius_60``: circular targets of radius 10-60 px, drifting slowly
  (``radius_10_still`` does not move);
* ``combo_sector_m8_down_8`` (a sector, -8 dB, moving down at 8 px a frame) and
  ``combo_radius_15_right_8`` (radius 15 px moving right at 8 px a frame),
  ``combo_radius_15_m8_down_left_5`` (radius 15 px at -8 dB moving obliquely at 5 px a
  frame): hard things together;
* ``scanner_linear``, ``scanner_sector``, ``scanner_sector_axial``: a scanner's layout, the
  depth ruler, annotations and the orientation mark touching the image (or a curvilinear
  sector with black beside it), so a blurred threshold and its hull take in the ruler and
  the black gap beside the image.

Truth kinds: ``target`` (id 0, the one to track), ``neighbour`` (a dark distractor) and
``bright`` (a bright structure, not a target).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from daemon.drivers.phantom.sequences import (
    SequenceSpec,
    TargetTruth,
    make_truth,
)

# motion cases: the target and the ramps of the velocity profile
MOTION_SPEEDS_PX = (2, 5, 8, 12, 20)
MOTION_DIRECTIONS = {"up": (0, -1), "down": (0, 1), "left": (-1, 0), "right": (1, 0)}
_D = math.sqrt(0.5)
# oblique motion (a probe swept across and in depth at once): the same speed along a diagonal
DIAGONAL_DIRECTIONS = {"up_left": (-_D, -_D), "up_right": (_D, -_D), "down_left": (-_D, _D),
                       "down_right": (_D, _D)}
DIAGONAL_CASES = (("up_left", 8), ("down_right", 8), ("up_right", 12), ("down_left", 12))
TURN_SPEEDS_PX = (8, 12)  # turn_*: the same motion, turned back at once at full speed
_HOLD_START = 3
_HOLD_END = 2
_RAMP = 4
_TRAVEL_MAX_PX = 240.0
_MOTION_A_PX, _MOTION_B_PX, _MOTION_ANGLE_DEG = 40.0, 34.0, 15.0
_CENTRE_X_PX, _CENTRE_Y_PX = 295.0, 230.0
_DRIFT_FRAMES = 50

CONTRASTS_DB = (-12, -10, -8, -6, -5)
RADII_PX = (10, 15, 20, 30, 45, 60)
BRIGHT_AMPLITUDE = 3.5  # +11 dB in scatterer amplitude
# frame-to-frame correlation of the complex scatterer field: a hand-held probe moving fast
# also moves out of plane and the tissue deforms, so the speckle does not stay frozen
MOVING_CORRELATION = 0.95
DRIFT_CORRELATION = 0.98


# scatterer amplitude inside the target that shows each contrast in gray level (interior
# against the ring 1.2 < q < 1.6, mean over 3 seeds x 4 frames): measured on this renderer,
# since log compression, clipping at black and the PSF make it no closed form
_CONTRAST_AMPLITUDE = {-14: 0.15, -12: 0.180, -10: 0.214, -8: 0.262, -6: 0.334, -5: 0.385}


def amplitude_for_contrast(contrast_db: float) -> float:
    """The scatterer amplitude inside a target that shows ``contrast_db`` (gray-level ratio of
    the interior to its surround, 20 log10) after 45 dB log compression to 8 bit; from the
    calibration table, interpolated in log amplitude, -14 .. -5 dB."""
    keys = sorted(_CONTRAST_AMPLITUDE)
    if not keys[0] <= contrast_db <= keys[-1]:
        raise ValueError(f"contrast {contrast_db} dB outside {keys[0]}..{keys[-1]} dB")
    logs = [math.log(_CONTRAST_AMPLITUDE[k]) for k in keys]
    return float(math.exp(np.interp(contrast_db, keys, logs)))


def _ramp_up() -> list[float]:
    """The speed's smooth ramp from still to full, as factors of the full speed."""
    return [math.sin(0.5 * math.pi * k / _RAMP) ** 2 for k in range(1, _RAMP + 1)]


def _displacements(factors: list[float], speed_px: float) -> np.ndarray:
    """The displacement at each frame (px, from 0) of per-frame steps ``factors`` x speed,
    held still for the first frames and the last."""
    steps = np.array([0.0] * _HOLD_START + factors + [0.0] * _HOLD_END) * speed_px
    steps[0] = 0.0
    return np.cumsum(steps)


def motion_profile(speed_px: float, travel_px: float) -> np.ndarray:
    """Displacement per frame (px, from 0): still, a smooth ramp up to ``speed_px`` a frame,
    constant speed, a ramp down, still; the travel is about ``travel_px``."""
    up = _ramp_up()
    ramp_travel = 2 * sum(up) - 1.0  # both ramps, the shared full-speed step counted once
    n_const = max(int(round(travel_px / speed_px - ramp_travel)), 0)
    return _displacements(up + [1.0] * n_const + up[::-1][1:], speed_px)


def turn_profile(speed_px: float, travel_px: float) -> np.ndarray:
    """Displacement per frame (px, from 0): still, a smooth ramp up to ``speed_px`` a frame,
    constant speed for about ``travel_px``, then at once the same speed back (a probe's jerk:
    the prediction misses by twice the speed), a ramp down near the start, still."""
    up = _ramp_up()
    n_const = max(int(round(travel_px / speed_px)), 2)
    return _displacements(up + [1.0] * n_const + [-1.0] * n_const + [-u for u in up[::-1]],
                          speed_px)


def _by_index(n: int, make: Callable[[int], list[TargetTruth]]) -> Callable[[float], list]:
    """A phase -> truths script from a frame-index -> truths one."""

    def truths(phase: float) -> list[TargetTruth]:
        return make(min(int(round(phase * n)), n - 1))

    return truths


def _motion_case(
    direction: str, speed_px: int, name: str | None = None, size_px: tuple[float, float] = (
        _MOTION_A_PX, _MOTION_B_PX), contrast_db: float | None = None, layout: str = "linear",
    travel_max_px: float = _TRAVEL_MAX_PX, turn: bool = False,
) -> SequenceSpec:
    ux, uy = MOTION_DIRECTIONS.get(direction) or DIAGONAL_DIRECTIONS[direction]
    travel = min(travel_max_px, max(60.0, 30.0 * speed_px))
    path = (turn_profile(float(speed_px), 8.0 * speed_px) if turn
            else motion_profile(float(speed_px), travel))
    span = float(path.max())  # the farthest point: the end, or where it turns
    # start so that the travel is centred on the image
    x0 = _CENTRE_X_PX - ux * span / 2
    y0 = _CENTRE_Y_PX - uy * span / 2
    a, b = size_px

    def make(i: int) -> list[TargetTruth]:
        s = float(path[i])
        return [make_truth(0, "target", x0 + ux * s, y0 + uy * s, a, b, _MOTION_ANGLE_DEG)]

    n = path.shape[0]
    amplitudes = {} if contrast_db is None else {"target": amplitude_for_contrast(contrast_db)}
    what = f"turned back at once after {span:.0f} px" if turn else f"{span:.0f} px"
    return SequenceSpec(
        name or f"{'turn' if turn else 'move'}_{direction}_{speed_px}", n,
        f"target and tissue move {direction} at {speed_px} px a frame ({what})",
        _by_index(n, make), tissue_follows=True, speckle_correlation=MOVING_CORRELATION,
        amplitudes=amplitudes, layout=layout,
    )


def _drift(i: int, amplitude_px: float = 30.0, n: int = _DRIFT_FRAMES) -> float:
    """A slow lateral drift: raised cosine of ``amplitude_px`` over ``n`` frames."""
    return amplitude_px * 0.5 * (1.0 - math.cos(2.0 * math.pi * i / n))


def _drifting(
    name: str, description: str, make: Callable[[float], list[TargetTruth]],
    amplitudes: dict[str, float] | None = None, layout: str = "linear",
    amplitude_px: float = 30.0, n: int = _DRIFT_FRAMES,
) -> SequenceSpec:
    """A case whose tissue (every structure) drifts slowly sideways and back."""
    return SequenceSpec(
        name, n, description, _by_index(n, lambda i: make(_drift(i, amplitude_px, n))),
        tissue_follows=True, amplitudes=amplitudes or {}, layout=layout,
        speckle_correlation=DRIFT_CORRELATION,
    )


def _neighbour_case(name: str, gap_px: float, below: bool) -> SequenceSpec:
    a, b, rn = 38.0, 34.0, 24.0

    def make(dx: float) -> list[TargetTruth]:
        cx, cy = 265.0 + dx, 235.0
        t = make_truth(0, "target", cx, cy, a, b, 0.0)
        if below:
            nb = make_truth(1, "neighbour", cx + 6.0, cy + b + gap_px + rn, rn, rn, 0.0)
        else:
            nb = make_truth(1, "neighbour", cx + a + gap_px + rn, cy - 5.0, rn, rn, 0.0)
        return [t, nb]

    where = "below" if below else "beside"
    what = f"{-gap_px:g} px into" if gap_px < 0 else "touching"
    return _drifting(name, f"a dark disc {where} the target, {what} its edge", make)


def _neighbour_approach() -> SequenceSpec:
    a, b, rn, n = 38.0, 34.0, 24.0, 60

    def make(i: int) -> list[TargetTruth]:
        gap = 25.0 - 33.0 * 0.5 * (1.0 - math.cos(2.0 * math.pi * i / n))  # 25 -> -8 -> 25
        cx, cy = 265.0, 235.0
        return [make_truth(0, "target", cx, cy, a, b, 0.0),
                make_truth(1, "neighbour", cx + a + gap + rn, cy - 5.0, rn, rn, 0.0)]

    return SequenceSpec(
        "neighbour_approach", n,
        "a dark disc slides from 25 px away to 8 px into the still target's edge and back",
        _by_index(n, make), speckle_correlation=DRIFT_CORRELATION,
    )


def _bright_case(name: str, across: bool) -> SequenceSpec:
    a, b = 40.0, 32.0

    def make(dx: float) -> list[TargetTruth]:
        cx, cy = 270.0 + dx, 240.0
        t = make_truth(0, "target", cx, cy, a, b, 0.0)
        if across:  # a band at 50 deg through the target's right edge
            band = make_truth(1, "bright", cx + a, cy, 60.0, 4.0, 50.0)
        else:  # a band lying along the upper edge
            band = make_truth(1, "bright", cx, cy - b, 60.0, 4.0, 0.0)
        return [t, band]

    where = "across the target's side" if across else "along the target's upper edge"
    return _drifting(name, f"a bright band (+11 dB) {where}", make,
                     amplitudes={"bright": BRIGHT_AMPLITUDE})


def _contrast_case(contrast_db: int) -> SequenceSpec:
    def make(dx: float) -> list[TargetTruth]:
        return [make_truth(0, "target", 265.0 + dx, 240.0, 38.0, 32.0, 0.0)]

    return _drifting(
        f"contrast_m{-contrast_db}", f"target at {contrast_db} dB to its surround", make,
        amplitudes={"target": amplitude_for_contrast(contrast_db)},
    )


def _radius_case(radius_px: int, still: bool = False) -> SequenceSpec:
    def make(dx: float) -> list[TargetTruth]:
        return [make_truth(0, "target", 265.0 + dx, 240.0, radius_px, radius_px, 0.0)]

    name = f"radius_{radius_px}" + ("_still" if still else "")
    return _drifting(name, f"circular target of radius {radius_px} px", make,
                     amplitude_px=0.0 if still else 30.0)


def _scanner_case(name: str, layout: str, axial: bool = False) -> SequenceSpec:
    n = 60

    def make(i: int) -> list[TargetTruth]:
        s = 0.5 * (1.0 - math.cos(2.0 * math.pi * i / n))
        if axial:
            return [make_truth(0, "target", 300.0, 190.0 + 120.0 * s, 36.0, 30.0, -20.0)]
        return [make_truth(0, "target", 260.0 + 80.0 * s, 250.0, 36.0, 30.0, -20.0)]

    where = "in depth" if axial else "sideways"
    return SequenceSpec(
        name, n, f"{layout} scanner layout, target and tissue moving {where}",
        _by_index(n, make), tissue_follows=True, layout=layout,
        speckle_correlation=MOVING_CORRELATION,
    )


def _cases() -> list[SequenceSpec]:
    out = [_motion_case(d, v) for d in MOTION_DIRECTIONS for v in MOTION_SPEEDS_PX]
    out += [_motion_case(d, v) for d, v in DIAGONAL_CASES]
    out += [_motion_case(d, v, turn=True) for d in MOTION_DIRECTIONS for v in TURN_SPEEDS_PX]
    out += [
        _neighbour_case("neighbour_touch", 0.0, below=False),
        _neighbour_case("neighbour_overlap", -8.0, below=False),
        _neighbour_case("neighbour_below", -8.0, below=True),
        _neighbour_approach(),
        _bright_case("bright_edge", across=False),
        _bright_case("bright_cross", across=True),
    ]
    out += [_contrast_case(c) for c in CONTRASTS_DB]
    out += [_radius_case(r) for r in RADII_PX] + [_radius_case(10, still=True)]
    out += [  # the hard things together, as a robot meets them
        _motion_case("down", 8, "combo_sector_m8_down_8", contrast_db=-8, layout="sector",
                     travel_max_px=160.0),
        _motion_case("right", 8, "combo_radius_15_right_8", size_px=(15.0, 15.0)),
        _motion_case("down_left", 5, "combo_radius_15_m8_down_left_5", size_px=(15.0, 15.0),
                     contrast_db=-8),
    ]
    out += [
        _scanner_case("scanner_linear", "scanner"),
        _scanner_case("scanner_sector", "sector"),
        _scanner_case("scanner_sector_axial", "sector", axial=True),
    ]
    return out


HARD_CASES: dict[str, SequenceSpec] = {s.name: s for s in _cases()}
