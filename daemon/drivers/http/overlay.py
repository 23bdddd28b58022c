"""The tracking screen's overlay (thesis Figure 4-9): contour, centre, principal axes, values.

Pure drawing on a copy of the frame; called by the status server's viewer threads only (never
by the real-time loop). Angles follow ``daemon.features``: ``theta_deg`` is the major axis,
counter-clockwise on screen, so its unit vector in pixel coordinates (y down) is
(cos, -sin); the minor axis is (sin, cos).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from daemon.features import FeatureVector, StatusFlags, TargetFeatures, TargetStatus

#: BGR colours per target state
COLOURS: dict[str, tuple[int, int, int]] = {
    TargetStatus.TRACKING.value: (80, 220, 80),
    TargetStatus.ACQUIRING.value: (0, 200, 255),
    TargetStatus.LOST.value: (70, 70, 255),
    TargetStatus.IDLE.value: (160, 160, 160),
}
MINOR_AXIS = (255, 200, 60)
#: BGR of the whole-image states (distinct from each other and from the targets' colours)
STATE_COLOURS: dict[str, tuple[int, int, int]] = {
    "NO DATA": (70, 70, 255),
    "STALE": (0, 140, 255),  # orange: the data is old, the source may be fine
    "SOURCE LOST": (70, 70, 255),  # red
    "PAUSED": (255, 160, 60),  # blue
    "VALID": (80, 220, 80),
    "NOT VALID": (70, 70, 255),
}
SIMULATED_COLOUR = (255, 90, 200)  # violet
SERVO_COLOUR = (255, 255, 0)  # cyan: the commanded probe velocity
#: the servo gauge (top left): its size, and px of arrow per mm/s (the arrow is clipped)
SERVO_BOX_PX = 112
SERVO_PX_PER_MM_S = 4.0
#: degrees of arc per deg/s of wz (clipped to 300 degrees)
SERVO_ARC_PER_DEG_S = 9.0
DASH_PX, GAP_PX = 8.0, 6.0
Contour = tuple[tuple[float, float], ...]
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_SHIFT = 4  # sub-pixel drawing: coordinates in 1/16 px
_ONE = 1 << _SHIFT


def _pt(x: float, y: float) -> tuple[int, int]:
    return (int(round(x * _ONE)), int(round(y * _ONE)))


def _text(img: np.ndarray, s: str, x: int, y: int, colour: tuple[int, int, int], scale=0.45):
    """Text with a dark outline, legible over speckle and over black."""
    cv2.putText(img, s, (x, y), _FONT, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, s, (x, y), _FONT, scale, colour, 1, cv2.LINE_AA)


def to_bgr(image: np.ndarray) -> np.ndarray:
    """A BGR copy of a gray (H, W) or colour frame."""
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.ndim == 3 and image.shape[2] == 3:
        return image.copy()
    raise ValueError(f"frame of shape {image.shape}: expected (H, W) or (H, W, 3)")


Box = tuple[int, int, int, int]  # x0, y0, x1, y1


def _box(t: TargetFeatures, last: Contour | None = None) -> Box | None:
    """Bounding box of what is drawn for a target (contour, last contour, or centre and axes)."""
    contour = t.contour_px or last
    if contour:
        c = np.asarray(contour, dtype=float)
        x0, y0 = c.min(axis=0)
        x1, y1 = c.max(axis=0)
    elif t.valid:
        r = max(t.semi_major_px, 6.0)
        x0, y0, x1, y1 = t.cx_px - r, t.cy_px - r, t.cx_px + r, t.cy_px + r
    else:
        return None
    return (int(x0) - 2, int(y0) - 2, int(x1) + 2, int(y1) + 2)


def _overlaps(a: Box, b: Box) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def draw_dashed(img: np.ndarray, contour: Contour, colour: tuple[int, int, int]) -> None:
    """A closed polygon as dashes of DASH_PX with gaps of GAP_PX, along its length."""
    pts = np.asarray(contour, dtype=float)
    if len(pts) < 2:
        return
    period, phase = DASH_PX + GAP_PX, 0.0
    for p, q in zip(pts, np.roll(pts, -1, axis=0), strict=True):
        seg = float(np.hypot(*(q - p)))
        s = 0.0
        while s < seg:
            into = phase % period
            if into < DASH_PX:
                e = min(seg, s + DASH_PX - into)
                a, b = p + (q - p) * (s / seg), p + (q - p) * (e / seg)
                cv2.line(img, _pt(*a), _pt(*b), colour, 2, cv2.LINE_AA, _SHIFT)
            else:
                e = min(seg, s + period - into)
            phase += e - s
            s = e


def draw_target(img: np.ndarray, t: TargetFeatures, last: Contour | None = None) -> None:
    """Contour, centre marker and principal axes of one target (labels: ``draw_label``).

    A target without a contour now (lost, re-acquiring) is drawn dashed at ``last``, the
    contour it last had while tracked, in its state's colour (lost: red)."""
    colour = COLOURS.get(str(t.status), COLOURS[TargetStatus.IDLE.value])
    if t.contour_px:
        pts = np.array([_pt(x, y) for x, y in t.contour_px], dtype=np.int32)
        cv2.polylines(img, [pts], True, colour, 2, cv2.LINE_AA, _SHIFT)
    elif last:
        draw_dashed(img, last, colour)
    if not t.valid:
        return
    cx, cy = t.cx_px, t.cy_px
    th = math.radians(t.theta_deg)
    ux, uy = math.cos(th), -math.sin(th)  # major axis, CCW on screen
    vx, vy = math.sin(th), math.cos(th)  # minor axis
    a, b = t.semi_major_px, t.semi_minor_px
    cv2.line(
        img,
        _pt(cx - a * ux, cy - a * uy),
        _pt(cx + a * ux, cy + a * uy),
        colour,
        1,
        cv2.LINE_AA,
        _SHIFT,
    )
    cv2.line(
        img,
        _pt(cx - b * vx, cy - b * vy),
        _pt(cx + b * vx, cy + b * vy),
        MINOR_AXIS,
        1,
        cv2.LINE_AA,
        _SHIFT,
    )
    # the axis frame's positive direction: an arrow head on the major axis
    cv2.arrowedLine(
        img, _pt(cx, cy), _pt(cx + a * ux, cy + a * uy), colour, 2, cv2.LINE_AA, _SHIFT, 0.15
    )
    cv2.drawMarker(img, (int(round(cx)), int(round(cy))), (0, 0, 255), cv2.MARKER_CROSS, 12, 2)


def draw_label(
    img: np.ndarray, t: TargetFeatures, taken: list[Box], last: Contour | None = None
) -> None:
    """The target's values beside it, where they cover no target and no other label; a
    target that is not valid says its state and why."""
    box = _box(t, last)
    if box is None:
        return
    colour = COLOURS.get(str(t.status), COLOURS[TargetStatus.IDLE.value])
    if t.valid:
        lines = [
            f"#{t.target_id} {t.area_mm2:.1f} mm2",
            f"({t.cx_mm:.1f}, {t.cy_mm:.1f}) mm {t.theta_mm_deg:+.1f} deg",
        ]
    else:
        lines = [f"#{t.target_id} {str(t.status).upper()}"]
        if t.reason:
            lines.append(t.reason[:40])
    w = max(cv2.getTextSize(s, _FONT, 0.45, 1)[0][0] for s in lines) + 4
    h = 16 * len(lines)
    x0, y0, x1, y1 = box
    xm = (x0 + x1) // 2
    candidates = [
        (x1 + 4, y0 - 4),  # right, top-aligned
        (x0 - 4 - w, y0 - 4),  # left
        (xm - w // 2, y1 + 4),  # below
        (xm - w // 2, y0 - 4 - h),  # above
        (x1 + 4, y1 - h),  # right, bottom-aligned
        (x0 - 4 - w, y1 - h),  # left, bottom-aligned
    ]
    height, width = img.shape[:2]
    choice = None
    for lx, ly in candidates:
        cand = (lx, ly, lx + w, ly + h)
        inside = lx >= 0 and ly >= 0 and lx + w <= width and ly + h <= height - 24
        if inside and not any(_overlaps(cand, o) for o in taken):
            choice = cand
            break
    if choice is None:  # crowded: the first place that fits in the image
        lx = min(max(candidates[0][0], 0), width - w)
        ly = min(max(candidates[0][1], 0), height - 24 - h)
        choice = (lx, ly, lx + w, ly + h)
    taken.append(choice)
    for i, s in enumerate(lines):
        _text(img, s, choice[0] + 2, choice[1] + 12 + 16 * i, colour)


def state_of(fv: FeatureVector | None) -> str:
    """The whole image's state, in the page's order: stale data before a lost source (an
    expired vector clears SOURCE_OK too, yet the source may be fine)."""
    if fv is None:
        return "NO DATA"
    if fv.flags & StatusFlags.DATA_STALE:
        return "STALE"
    if not fv.flags & StatusFlags.SOURCE_OK:
        return "SOURCE LOST"
    if fv.flags & StatusFlags.PAUSED:
        return "PAUSED"
    return "VALID" if fv.valid else "NOT VALID"


def draw_overlay(
    image: np.ndarray,
    fv: FeatureVector | None,
    fps: float | None,
    last_contours: dict[int, Contour] | None = None,
) -> np.ndarray:
    """The frame in BGR with every target drawn and a one-line status at the bottom left.

    ``last_contours``: per target id, the contour it had when last tracked (drawn dashed for
    a target that has none now)."""
    img = to_bgr(image)
    last_contours = last_contours or {}
    if fv is not None:
        for t in fv.targets:
            draw_target(img, t, last_contours.get(t.target_id))
        taken = [b for b in (_box(t, last_contours.get(t.target_id)) for t in fv.targets) if b]
        gauge = draw_servo(img, fv)
        if gauge is not None:
            taken.append(gauge)  # labels keep clear of it
        for t in fv.targets:
            draw_label(img, t, taken, last_contours.get(t.target_id))
    line = state_of(fv)
    colour = STATE_COLOURS[line]
    if fv is not None:
        rate = f"{fps:.1f} fps" if fps else "-- fps"
        line += f"  {rate}  lat {fv.latency_ms:.0f} ms  seq {fv.seq}"
    (tw, th_px), _ = cv2.getTextSize(line, _FONT, 0.5, 1)
    y0 = img.shape[0] - th_px - 14  # bottom left, on a dark box: legible over any overlay
    cv2.rectangle(img, (0, y0), (tw + 16, img.shape[0]), (0, 0, 0), -1)
    _text(img, line, 8, img.shape[0] - 8, colour, 0.5)
    if fv is not None and fv.flags & StatusFlags.SIMULATED:
        (sw, sh), _ = cv2.getTextSize("SIMULATED", _FONT, 0.5, 1)
        x0 = img.shape[1] - sw - 16
        cv2.rectangle(img, (x0, 0), (img.shape[1], sh + 14), (0, 0, 0), -1)
        _text(img, "SIMULATED", x0 + 8, sh + 6, SIMULATED_COLOUR, 0.5)
    return img


def draw_servo(img: np.ndarray, fv: FeatureVector) -> Box | None:
    """The commanded probe velocity as a gauge in the top left corner: an arrow for (vx, vy)
    in the probe frame's axes (x_P right, y_P down, as on screen without ``servo.flip_x``)
    and an arc for wz (clockwise positive, as z_P points into the screen); "NOT VALID" in
    red when the servo is enabled but its command is not valid. Nothing while disabled."""
    cmd = fv.servo
    if cmd is None or not fv.flags & StatusFlags.SERVO_ACTIVE:
        return None
    n = SERVO_BOX_PX
    if not (fv.valid and cmd.valid):
        cv2.rectangle(img, (0, 0), (n, 48), (0, 0, 0), -1)
        _text(img, "SERVO", 8, 20, STATE_COLOURS["NOT VALID"])
        _text(img, "NOT VALID", 8, 40, STATE_COLOURS["NOT VALID"])
        return (0, 0, n, 48)
    vx, vy, wz = cmd.velocity
    lines = (f"V {vx:+.1f} {vy:+.1f} mm/s", f"wz {wz:+.1f} deg/s")
    w = max(n, *(cv2.getTextSize(t, _FONT, 0.35, 1)[0][0] + 10 for t in lines))
    cv2.rectangle(img, (0, 0), (w, n + 20), (0, 0, 0), -1)
    cx = cy = n / 2.0
    r = n / 2.0 - 10.0
    cv2.circle(img, _pt(cx, cy), 3, SERVO_COLOUR, -1, cv2.LINE_AA, _SHIFT)
    if wz:
        sweep = max(min(wz * SERVO_ARC_PER_DEG_S, 300.0), -300.0)  # clockwise on screen
        start = -90.0
        cv2.ellipse(img, _pt(cx, cy), (int(r * _ONE), int(r * _ONE)), 0.0, start,
                    start + sweep, SERVO_COLOUR, 1, cv2.LINE_AA, _SHIFT)
        end = math.radians(start + sweep)
        tip = (cx + r * math.cos(end), cy + r * math.sin(end))
        back = math.radians(start + sweep - math.copysign(12.0, sweep))
        tail = (cx + r * math.cos(back), cy + r * math.sin(back))
        cv2.arrowedLine(img, _pt(*tail), _pt(*tip), SERVO_COLOUR, 1, cv2.LINE_AA, _SHIFT, 0.6)
    speed = math.hypot(vx, vy)
    if speed > 0.0:
        length = min(speed * SERVO_PX_PER_MM_S, r)
        tip = (cx + vx / speed * length, cy + vy / speed * length)
        cv2.arrowedLine(img, _pt(cx, cy), _pt(*tip), SERVO_COLOUR, 2, cv2.LINE_AA, _SHIFT,
                        0.25)
    _text(img, lines[0], 4, n + 4, SERVO_COLOUR, 0.35)
    _text(img, lines[1], 4, n + 16, SERVO_COLOUR, 0.35)
    return (0, 0, w, n + 20)


def encode_jpeg(bgr: np.ndarray, quality: int = 80) -> bytes:
    """JPEG bytes of a BGR image."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()
