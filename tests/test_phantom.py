"""The built-in phantom: image content, truth conventions, scripted motions and the frame source."""

from __future__ import annotations

import dataclasses
import json
import math
import time

import cv2
import numpy as np
import pytest
from sample_data import PYMUST

from daemon.drivers import phantom as ph
from daemon.drivers.phantom import PhantomSource, TargetTruth, render, sequence_length
from daemon.errors import SourceError
from daemon.frames import Frame

SAMPLE_DIR = PYMUST
BOX = (ph.BMODE_X0_PX, ph.BMODE_Y0_PX, ph.BMODE_X1_PX, ph.BMODE_Y1_PX)
ALL = list(ph.SEQUENCES)


# --------------------------------------------------------------------------- helpers
def ellipse_from_moments(m: dict[str, float]) -> tuple[float, float, float, float, float]:
    """(cx, cy, a, b, angle_deg) of the moment-equivalent ellipse, README convention:
    a-axis angle positive counter-clockwise on screen, in (-90, 90]."""
    area = m["m00"]
    cx, cy = m["m10"] / area, m["m01"] / area
    mu20, mu02, mu11 = m["mu20"] / area, m["mu02"] / area, m["mu11"] / area
    root = math.sqrt((mu20 - mu02) ** 2 + 4 * mu11**2)
    a = math.sqrt(2 * (mu20 + mu02 + root))
    b = math.sqrt(2 * (mu20 + mu02 - root))
    angle = -0.5 * math.degrees(math.atan2(2 * mu11, mu20 - mu02))  # y down -> minus
    if angle <= -90:
        angle += 180
    return cx, cy, a, b, angle


def angle_diff_deg(a: float, b: float) -> float:
    """Smallest difference between two axis directions (period 180 deg)."""
    return abs((a - b + 90.0) % 180.0 - 90.0)


def ellipse_q(t: TargetTruth, shape=(480, 640)) -> np.ndarray:
    """Normalised elliptic radius of every canvas pixel centre (1 on the boundary)."""
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    th = math.radians(t.angle_deg)
    dx, dy = xx - t.cx_px, yy - t.cy_px
    u = dx * math.cos(th) - dy * math.sin(th)  # along (cos, -sin)
    v = dx * math.sin(th) + dy * math.cos(th)
    return np.sqrt((u / t.a_px) ** 2 + (v / t.b_px) ** 2)


def boundary_points(t: TargetTruth, n: int = 360) -> np.ndarray:
    """Boundary points in canvas px (x, y), from the truth's own convention."""
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    th = math.radians(t.angle_deg)
    ua = np.array([math.cos(th), -math.sin(th)])  # a-axis on screen
    ub = np.array([math.sin(th), math.cos(th)])
    return (np.array([t.cx_px, t.cy_px])[None, :] + (t.a_px * np.cos(phi))[:, None] * ua
            + (t.b_px * np.sin(phi))[:, None] * ub)


def dark_blob(image: np.ndarray, t: TargetTruth) -> np.ndarray:
    """The dark region around the truth's centre, segmented from the smoothed image at the
    level halfway between the blob's core and its surrounding ring (a local threshold)."""
    smooth = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 3.0)
    q = ellipse_q(t)
    level = 0.5 * (np.median(smooth[q < 0.5]) + np.median(smooth[(q > 1.3) & (q < 1.8)]))
    dark = (smooth < level).astype(np.uint8)
    dark[~ph.bmode_mask()] = 0
    _, labels = cv2.connectedComponents(dark)
    label = labels[int(round(t.cy_px)), int(round(t.cx_px))]
    assert label != 0, f"no dark blob at the centre of {t}"
    return labels == label


def contrast_db(image: np.ndarray, t: TargetTruth) -> float:
    """Mean gray inside (q < 0.7) against the ring 1.2 < q < 1.6, in dB of gray level."""
    q = ellipse_q(t)
    img = image.astype(float)
    return 20 * math.log10(img[q < 0.7].mean() / img[(q > 1.2) & (q < 1.6)].mean())


def all_truths(sequence: str) -> list[list[TargetTruth]]:
    return [ph.sequence_truth(sequence, i) for i in range(sequence_length(sequence))]


# --------------------------------------------------------------------------- frames
@pytest.mark.parametrize("sequence", ALL)
def test_frames_have_grabber_shape_and_truth(sequence: str) -> None:
    image, truth = render(sequence, 0)
    assert image.shape == (480, 640) and image.dtype == np.uint8
    assert truth and all(isinstance(t, TargetTruth) for t in truth)
    assert [t.target_id for t in truth] == list(range(len(truth)))
    assert truth[0].kind == "target"
    for t in truth:
        assert t.a_px >= t.b_px > 0 and -90 < t.angle_deg <= 90
        assert t.area_px == pytest.approx(math.pi * t.a_px * t.b_px)
        assert t.b_px >= 30 and t.a_px <= 66  # water-balloon sized at 0.1 mm/px


def test_render_is_deterministic_from_the_seed() -> None:
    first, truth1 = render("distractor", 17, seed=3)
    ph._phantom.cache_clear()  # a fresh simulation, not the cached arrays
    second, truth2 = render("distractor", 17, seed=3)
    assert first.tobytes() == second.tobytes()
    assert truth1 == truth2
    other, truth3 = render("distractor", 17, seed=4)
    assert truth3 == truth1  # the script does not depend on the seed, the speckle does
    inside = ph.bmode_mask()
    assert np.mean(first[inside] != other[inside]) > 0.9


def test_speckle_is_frozen_to_still_tissue_plus_small_noise() -> None:
    f0, t0 = render("tilt", 0)
    f1, _ = render("tilt", 1)
    rows = slice(ph.BMODE_Y0_PX + 5, ph.BMODE_Y0_PX + 100)  # far above the target
    d = f1[rows, 120:480].astype(float) - f0[rows, 120:480]
    assert 0.8 < d.std() < 4.0  # grabber noise only, but not identical frames


def test_speckle_moves_with_the_tissue_in_lateral() -> None:
    f0, t0 = render("lateral", 0)
    f1, t1 = render("lateral", 50)
    dx = int(round(t1[0].cx_px - t0[0].cx_px))
    assert dx > 50
    rows = slice(ph.BMODE_Y0_PX + 5, ph.BMODE_Y0_PX + 100)
    cols0 = slice(ph.BMODE_X0_PX + 5, ph.BMODE_X1_PX - dx - 5)
    cols1 = slice(ph.BMODE_X0_PX + 5 + dx, ph.BMODE_X1_PX - 5)
    moved = f1[rows, cols1].astype(float) - f0[rows, cols0]
    unmoved = f1[rows, cols0].astype(float) - f0[rows, cols0]
    assert moved.std() < 5.0 < 20.0 < unmoved.std()


@pytest.mark.parametrize("sequence", ALL)
def test_black_outside_the_bmode_area_apart_from_overlays(sequence: str) -> None:
    image, _ = render(sequence, 30)
    overlays = ph.overlay_image(sequence)
    outside = ~ph.bmode_mask()
    assert np.array_equal(image[outside], overlays[outside])
    # overlays exist (text, scale, logo) and never touch the B-mode area (2 px margin)
    assert (overlays > 128).sum() > 800
    x0, y0, x1, y1 = BOX
    assert not overlays[y0 - 2 : y1 + 3, x0 - 2 : x1 + 3].any()
    assert overlays[:45, :300].any() and overlays[y0:y1, x1 + 3 :].any()
    assert overlays[y1 + 3 :, :].any() and overlays[:40, 540:].any()
    # the image area itself is filled with speckle, not black
    inside = image[ph.bmode_mask()]
    assert 70 < inside.mean() < 140 and np.mean(inside == 0) < 0.05


@pytest.mark.parametrize("sequence", ALL)
def test_targets_are_darker_than_their_surroundings(sequence: str) -> None:
    for index in (0, 50):
        image, truth = render(sequence, index)
        for t in truth:
            assert -20.0 < contrast_db(image, t) < -10.0, (sequence, index, t)
    # and the interior is speckled, not flat black
    q = ellipse_q(truth[0])
    interior = image[q < 0.7].astype(float)
    assert interior.std() > 5 and np.mean(interior == 0) < 0.5


# --------------------------------------------------------------------------- truth vs mask
def test_moment_helper_reads_the_sample_truth_convention() -> None:
    """Our moments -> ellipse helper gives the README's angle for the sample's tilted target."""
    if not SAMPLE_DIR.exists():
        pytest.skip("shared pymust sample not present")
    truth = json.loads((SAMPLE_DIR / "sample02_two_targets" / "truth.json").read_text())
    tg = truth["frames"][0]["targets"][1]
    poly = np.round(np.array(tg["polygon"]) * 16).astype(np.int32)
    mask = np.zeros((480, 640), np.uint8)
    cv2.fillPoly(mask, [poly], 1, lineType=cv2.LINE_8, shift=4)
    cx, cy, a, b, angle = ellipse_from_moments(cv2.moments(mask, binaryImage=True))
    assert abs(tg["angle_deg"]) > 10
    assert angle_diff_deg(angle, tg["angle_deg"]) < 1.0
    assert (cx, cy) == pytest.approx((tg["cx"], tg["cy"]), abs=0.3)


@pytest.mark.parametrize(
    ("sequence", "index"),
    [("tilt", 25), ("tilt", 75), ("tilt", 10), ("elongation", 50), ("lateral", 33),
     ("distractor", 0), ("axial", 60)],
)
def test_drawn_mask_matches_the_truth_exactly(sequence: str, index: int) -> None:
    """The scatterer mask the renderer multiplies by has the truth's moments."""
    ys = np.arange(480, dtype=np.float32)[:, None]
    xs = np.arange(640, dtype=np.float32)[None, :]
    for t in ph.sequence_truth(sequence, index):
        cov = ph.ellipse_coverage(t, xs, ys)
        cx, cy, a, b, angle = ellipse_from_moments(cv2.moments(cov))
        assert (cx, cy) == pytest.approx((t.cx_px, t.cy_px), abs=0.02)
        assert cov.sum() == pytest.approx(t.area_px, rel=2e-3)
        assert (a, b) == pytest.approx((t.a_px, t.b_px), rel=2e-3)
        if t.a_px / t.b_px > 1.1:
            assert angle_diff_deg(angle, t.angle_deg) < 0.2
        # and OpenCV draws the same ellipse from the documented cv2 angle (-angle_deg)
        ref = np.zeros((480, 640), np.uint8)
        centre = (int(round(t.cx_px * 16)), int(round(t.cy_px * 16)))
        axes = (int(round(t.a_px * 16)), int(round(t.b_px * 16)))
        cv2.ellipse(ref, centre, axes, -t.angle_deg, 0, 360, 1, -1, cv2.LINE_8, 4)
        inter = np.logical_and(ref > 0, cov > 0.5).sum()
        union = np.logical_or(ref > 0, cov > 0.5).sum()
        assert inter / union > 0.95
        rcx, rcy, _, _, rangle = ellipse_from_moments(cv2.moments(ref, binaryImage=True))
        assert (rcx, rcy) == pytest.approx((t.cx_px, t.cy_px), abs=0.1)
        if t.a_px / t.b_px > 1.1:
            assert angle_diff_deg(rangle, t.angle_deg) < 0.5


@pytest.mark.parametrize("sequence", ALL)
def test_dark_blob_in_the_image_matches_the_truth(sequence: str) -> None:
    """Segmenting the rendered image alone recovers centre, size and orientation."""
    for index in (0, 25, 50, 75):
        image, truth = render(sequence, index)
        for t in truth:
            blob = dark_blob(image, t)
            cx, cy, a, b, angle = ellipse_from_moments(cv2.moments(blob.astype(np.uint8), True))
            assert (cx, cy) == pytest.approx((t.cx_px, t.cy_px), abs=1.5), (sequence, index)
            # the displayed edge sits slightly inside the geometric one (log compression of
            # the blurred edge), so the segmented blob is a few percent small, never large
            assert 0.85 < blob.sum() / t.area_px < 1.03, (sequence, index)
            assert 0.9 < a / t.a_px < 1.03 and 0.9 < b / t.b_px < 1.03, (sequence, index)
            if t.a_px / t.b_px >= 1.3:
                assert angle_diff_deg(angle, t.angle_deg) < 3.0, (sequence, index, angle, t)


# --------------------------------------------------------------------------- scripted motions
def _series(truths: list[list[TargetTruth]], field: str, target: int = 0) -> np.ndarray:
    return np.array([getattr(f[target], field) for f in truths])


@pytest.mark.parametrize("sequence", ALL)
def test_motion_is_smooth_slow_looping_and_stays_in_the_image(sequence: str) -> None:
    truths = all_truths(sequence)
    assert len(truths) == sequence_length(sequence) >= 50
    x0, y0, x1, y1 = BOX
    for k in range(len(truths)):
        nxt = truths[(k + 1) % len(truths)]  # includes the wrap back to frame 0
        for t, u in zip(truths[k], nxt, strict=True):
            step = np.linalg.norm(boundary_points(u) - boundary_points(t), axis=1).max()
            assert step <= 4.0, (sequence, k, step)
            pts = boundary_points(t)
            assert pts[:, 0].min() > x0 + 10 and pts[:, 0].max() < x1 - 10
            assert pts[:, 1].min() > y0 + 10 and pts[:, 1].max() < y1 - 10


def test_lateral_translates_in_x_only() -> None:
    tr = all_truths("lateral")
    assert np.ptp(_series(tr, "cx_px")) > 80
    for field in ("cy_px", "a_px", "b_px", "angle_deg"):
        assert np.ptp(_series(tr, field)) == 0, field


def test_axial_translates_in_y_only() -> None:
    tr = all_truths("axial")
    assert np.ptp(_series(tr, "cy_px")) > 80
    for field in ("cx_px", "a_px", "b_px", "angle_deg"):
        assert np.ptp(_series(tr, field)) == 0, field


def test_tilt_rotates_an_elongated_ellipse_in_plane() -> None:
    tr = all_truths("tilt")
    angle = _series(tr, "angle_deg")
    assert angle.min() == pytest.approx(-30, abs=0.5) and angle.max() == pytest.approx(30, abs=0.5)
    assert np.all(_series(tr, "a_px") / _series(tr, "b_px") >= 1.5)
    for field in ("cx_px", "cy_px", "a_px", "b_px"):
        assert np.ptp(_series(tr, field)) == 0, field


def test_elongation_grows_one_axis() -> None:
    tr = all_truths("elongation")
    ratio = _series(tr, "a_px") / _series(tr, "b_px")
    assert ratio.min() == pytest.approx(1.0) and ratio.max() == pytest.approx(1.8, abs=0.01)
    assert np.ptp(_series(tr, "b_px")) == 0
    assert np.ptp(_series(tr, "cx_px")) == 0 and np.ptp(_series(tr, "cy_px")) == 0


def test_contraction_shrinks_then_grows_a_circular_section() -> None:
    tr = all_truths("contraction")
    r = _series(tr, "a_px")
    assert np.array_equal(r, _series(tr, "b_px"))
    assert r[0] == pytest.approx(40) and r.min() == pytest.approx(25, abs=0.1)
    k = int(np.argmin(r))
    assert 0.3 * len(r) < k < 0.7 * len(r)
    assert np.all(np.diff(r[: k + 1]) <= 1e-9) and np.all(np.diff(r[k:]) >= -1e-9)
    assert np.ptp(_series(tr, "cx_px")) == 0 and np.ptp(_series(tr, "cy_px")) == 0


def test_distractor_moves_beside_the_target_and_stays_separate() -> None:
    tr = all_truths("distractor")
    assert all([t.kind for t in f] == ["target", "distractor"] for f in tr)
    assert all([t.target_id for t in f] == [0, 1] for f in tr)
    rel = np.array([(f[1].cx_px - f[0].cx_px, f[1].cy_px - f[0].cy_px) for f in tr])
    assert np.ptp(rel[:, 0]) > 20  # moves relative to the target
    gaps = []
    for f in tr:
        p0, p1 = boundary_points(f[0], 720), boundary_points(f[1], 720)
        gaps.append(np.linalg.norm(p0[:, None, :] - p1[None, :, :], axis=2).min())
    assert min(gaps) >= 48 and max(gaps) <= 82  # edges 5-8 mm apart at 0.1 mm/px
    # in the image, the two dark blobs stay two separate regions, even at the closest approach
    k = int(np.argmin(gaps))
    image, truth = render("distractor", k)
    b0, b1 = dark_blob(image, truth[0]), dark_blob(image, truth[1])
    assert not np.logical_and(b0, b1).any()


def test_make_truth_normalises_axes_and_angle() -> None:
    t = ph.make_truth(0, "target", 10.0, 20.0, 30.0, 45.0, 20.0)
    assert (t.a_px, t.b_px, t.angle_deg) == (45.0, 30.0, -70.0)
    assert ph.make_truth(0, "target", 0, 0, 40, 30, -90).angle_deg == 90.0
    assert ph.make_truth(0, "target", 0, 0, 40, 40, 33).angle_deg == 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.cx_px = 1.0  # type: ignore[misc]


def test_bad_arguments_raise_source_error_naming_them() -> None:
    with pytest.raises(SourceError, match=r"'helix'.*lateral.*distractor"):
        render("helix", 0)
    with pytest.raises(SourceError, match="helix"):
        PhantomSource("helix")
    with pytest.raises(SourceError, match="helix"):
        sequence_length("helix")
    with pytest.raises(SourceError, match="100"):
        render("lateral", 100)
    with pytest.raises(SourceError, match="fps"):
        PhantomSource("lateral", fps=0)


# --------------------------------------------------------------------------- the frame source
def test_source_loops_and_delivers_the_rendered_frames() -> None:
    n = sequence_length("axial")
    src = PhantomSource("axial", seed=2, loop=True, realtime=False)
    src.open()
    frames = [src.read(0.1) for _ in range(n + 3)]
    src.close()
    src.close()  # idempotent
    assert all(isinstance(f, Frame) for f in frames)
    assert [f.seq for f in frames] == list(range(n + 3))
    assert [f.meta["index"] for f in frames] == [k % n for k in range(n + 3)]
    image0, truth0 = render("axial", 0, seed=2)
    assert np.array_equal(frames[n].image, image0) and frames[n].truth == truth0
    assert frames[1].truth == render("axial", 1, seed=2)[1]
    assert all(b.t_capture_s >= a.t_capture_s for a, b in zip(frames, frames[1:], strict=False))
    assert src.name.startswith("phantom") and "axial" in src.name
    with pytest.raises(SourceError, match="not open"):
        src.read(0.1)


def test_source_without_loop_ends_with_eof() -> None:
    n = sequence_length("tilt")
    src = PhantomSource("tilt", loop=False, realtime=False)
    src.open()
    assert [src.read(0.0).seq for _ in range(n)] == list(range(n))
    for _ in range(2):
        with pytest.raises(EOFError):
            src.read(0.0)
    src.open()  # reopening restarts the sequence
    assert src.read(0.0).seq == 0
    src.close()


def test_realtime_source_paces_frames_at_fps() -> None:
    """Checked against the source's own frame clock (frame k falls due k periods after
    ``open``), bracketed by the monotonic times around ``open`` and each ``read``, not by
    wall-clock tolerances: a loaded machine may get a frame late (and skip some), but the
    source must never deliver one before it is due, nor fall behind the clock."""
    period_s = 0.04
    src = PhantomSource("lateral", realtime=True, fps=25.0)
    t_open_0 = time.monotonic()
    src.open()
    t_open_1 = time.monotonic()  # the frame clock started between these two
    reads = []  # (time read was called, the frame, time it returned)
    t_give_up = t_open_1 + 30.0
    while (not reads or reads[-1][1].seq < 15) and time.monotonic() < t_give_up:
        t_call = time.monotonic()
        f = src.read(0.05)
        if f is not None:
            reads.append((t_call, f, time.monotonic()))
    src.close()
    frames = [f for _, f, _ in reads]
    seqs = [f.seq for f in frames]
    assert seqs == sorted(set(seqs)) and seqs[0] == 0
    assert seqs[-1] >= 15
    # as fast as possible would be hundreds: no more frames than periods went by
    assert len(frames) <= (reads[-1][2] - t_open_0) / period_s + 1
    for t_call, f, t_return in reads:
        due_s = t_open_0 + f.seq * period_s  # at the earliest
        assert f.t_capture_s >= due_s - 1e-6, f.seq  # never delivered before it is due
        assert t_return >= due_s  # (so nor returned early)
        # the frame clock follows wall time: at least the frame due when read was called
        assert f.seq >= math.floor((t_call - t_open_1) / period_s - 1e-9), (f.seq, t_call)


def test_realtime_source_gives_a_late_reader_the_newest_frame() -> None:
    src = PhantomSource("lateral", realtime=True, fps=25.0)
    src.open()
    first = src.read(0.5)
    time.sleep(0.25)  # the scanner keeps producing frames meanwhile
    late = src.read(0.5)
    src.close()
    assert first.seq == 0
    assert late.seq >= 5  # frames 1..5 were never read: a gap, like a real grabber
    assert late.meta["index"] == late.seq and late.truth == render("lateral", late.seq)[1]


def test_realtime_source_returns_none_when_no_frame_is_due() -> None:
    src = PhantomSource("contraction", realtime=True, fps=4.0)
    src.open()
    assert src.read(0.5) is not None  # frame 0 is due at once
    t0 = time.monotonic()
    assert src.read(0.02) is None  # the next one is 250 ms away
    assert time.monotonic() - t0 < 0.2  # waited about the timeout, not until the frame
    assert src.read(0.5).seq == 1
    src.close()


def test_realtime_source_without_loop_ends() -> None:
    n = sequence_length("elongation")
    src = PhantomSource("elongation", loop=False, realtime=True, fps=1000.0)
    src.open()
    count = 0
    with pytest.raises(EOFError):
        for _ in range(10 * n):
            if src.read(0.05) is not None:
                count += 1
    assert 1 <= count <= n
    src.close()


# --------------------------------------------------------------------------- the hard cases
HARD = list(ph.HARD_CASES)


def test_hard_cases_cover_the_issue() -> None:
    for d in ("up", "down", "left", "right"):
        for v in (2, 5, 8, 12, 20):
            assert f"move_{d}_{v}" in ph.HARD_CASES
    for name in ("neighbour_touch", "neighbour_overlap", "bright_edge", "contrast_m12",
                 "contrast_m5", "radius_10", "radius_60", "scanner_sector"):
        assert name in ph.HARD_CASES
    assert not set(HARD) & set(ph.SEQUENCES)  # the base sequences stay as they were


@pytest.mark.parametrize("sequence", HARD)
def test_hard_case_truth_and_image(sequence: str) -> None:
    n = sequence_length(sequence)
    area = ph.image_area_mask(sequence)
    for index in (0, n // 2, n - 1):
        image, truth = render(sequence, index)
        assert image.shape == (480, 640) and image.dtype == np.uint8
        assert truth[0].kind == "target" and truth[0].target_id == 0
        assert [t.target_id for t in truth] == list(range(len(truth)))
        for t in truth:
            assert t.a_px >= t.b_px > 0 and -90 < t.angle_deg <= 90
            pts = np.rint(boundary_points(t)).astype(int)
            assert area[pts[:, 1], pts[:, 0]].all(), (sequence, index, t)  # in the image
        # the target is darker than its surround, within the contrast the case is about
        c = contrast_db(image, truth[0])
        assert -20.0 < c < -4.0, (sequence, index, c)
        # black outside the image area apart from the overlays
        overlays = ph.overlay_image(sequence)
        assert np.array_equal(image[~area], overlays[~area])


def test_hard_case_render_is_deterministic() -> None:
    a, ta = render("move_up_8", 21, seed=2)
    ph._phantom.cache_clear()
    render("move_up_8", 5, seed=2)  # another frame first: the speckle's history is replayed
    b, tb = render("move_up_8", 21, seed=2)
    assert a.tobytes() == b.tobytes() and ta == tb


@pytest.mark.parametrize("sequence", [f"move_{d}_{v}" for d in ("up", "down", "left", "right")
                                      for v in (2, 5, 8, 12, 20)])
def test_motion_cases_move_at_their_speed_in_their_direction(sequence: str) -> None:
    _, direction, speed = sequence.split("_")
    ux, uy = {"up": (0, -1), "down": (0, 1), "left": (-1, 0), "right": (1, 0)}[direction]
    tr = all_truths(sequence)
    c = np.array([(f[0].cx_px, f[0].cy_px) for f in tr])
    steps = np.diff(c, axis=0)
    along = steps @ np.array([ux, uy], float)
    across = steps @ np.array([-uy, ux], float)
    assert np.all(np.abs(across) < 1e-9) and np.all(along >= -1e-9)
    assert along.max() == pytest.approx(float(speed))
    assert np.count_nonzero(np.isclose(along, float(speed))) >= 4  # a constant-speed stretch
    assert np.all(steps[:2] == 0) and np.all(steps[-2:] == 0)  # starts and ends still
    assert np.all(np.abs(np.diff(along)) <= 0.5 * float(speed) + 1e-9)  # smooth ramps
    for f in tr:
        assert (f[0].a_px, f[0].b_px) == (tr[0][0].a_px, tr[0][0].b_px)


def test_moving_speckle_decorrelates_but_follows_the_tissue() -> None:
    """In the motion cases the tissue's speckle moves with the target and decorrelates a
    little each frame (out-of-plane motion), unlike the frozen base sequences."""
    seq = "move_right_5"
    tr = all_truths(seq)
    k = next(i for i in range(1, len(tr)) if tr[i][0].cx_px - tr[i - 1][0].cx_px == 5.0)
    f0, _ = render(seq, k - 1)
    f1, _ = render(seq, k)
    rows = slice(ph.BMODE_Y0_PX + 10, ph.BMODE_Y0_PX + 100)  # above the target
    a = f0[rows, 150:400].astype(float)
    b = f1[rows, 155:405].astype(float)
    r = np.corrcoef(a.ravel(), b.ravel())[0, 1]
    assert 0.6 < r < 0.97, r
    g0, _ = render("lateral", 0)
    g1, _ = render("lateral", 1)
    t0, t1 = ph.sequence_truth("lateral", 0)[0], ph.sequence_truth("lateral", 1)[0]
    dx = int(round(t1.cx_px - t0.cx_px))
    frozen = np.corrcoef(g0[rows, 150:400].astype(float).ravel(),
                         g1[rows, 150 + dx : 400 + dx].astype(float).ravel())[0, 1]
    assert frozen > r


@pytest.mark.parametrize("contrast", [-12, -10, -8, -6, -5])
def test_contrast_cases_show_their_contrast(contrast: int) -> None:
    seq = f"contrast_m{-contrast}"
    vals = [contrast_db(*(lambda im, t: (im, t[0]))(*render(seq, i))) for i in (0, 25)]
    assert np.mean(vals) == pytest.approx(contrast, abs=1.0), vals


def test_low_contrast_is_hard_cnr_about_two_at_minus_8_db() -> None:
    image, truth = render("contrast_m8", 0)
    q = ellipse_q(truth[0])
    inside = image[q < 0.7].astype(float)
    ring = image[(q > 1.2) & (q < 1.6)].astype(float)
    cnr = (ring.mean() - inside.mean()) / math.sqrt(0.5 * (inside.var() + ring.var()))
    assert 1.5 < cnr < 3.0, cnr


@pytest.mark.parametrize("radius", [10, 15, 20, 30, 45, 60])
def test_radius_cases_are_circles_of_their_radius(radius: int) -> None:
    for f in all_truths(f"radius_{radius}"):
        assert f[0].a_px == f[0].b_px == radius
    image, truth = render(f"radius_{radius}", 0)
    if radius >= 15:
        blob = dark_blob(image, truth[0])
        assert 0.75 < blob.sum() / truth[0].area_px < 1.05


@pytest.mark.parametrize(("sequence", "depth_px"),
                         [("neighbour_touch", 0.0), ("neighbour_overlap", 8.0),
                          ("neighbour_below", 8.0)])
def test_dark_neighbour_touches_or_overlaps_the_edge(sequence: str, depth_px: float) -> None:
    for f in all_truths(sequence):
        t, nb = f
        assert nb.kind == "neighbour" and nb.a_px == nb.b_px
        inside = np.hypot(*(boundary_points(t, 1440) - (nb.cx_px, nb.cy_px)).T) - nb.a_px
        assert inside.min() == pytest.approx(-depth_px, abs=0.5)
    # in the image the two make one dark blob
    image, truth = render(sequence, 0)
    assert dark_blob(image, truth[0])[int(truth[1].cy_px), int(truth[1].cx_px)]


def test_neighbour_approach_closes_in_and_backs_off() -> None:
    gaps = []
    for t, nb in all_truths("neighbour_approach"):
        gaps.append((np.hypot(*(boundary_points(t, 1440) - (nb.cx_px, nb.cy_px)).T)
                     - nb.a_px).min())
    assert max(gaps) > 20 and min(gaps) == pytest.approx(-8.0, abs=0.5)


@pytest.mark.parametrize("sequence", ["bright_edge", "bright_cross"])
def test_bright_band_lies_over_the_edge_outside_the_target(sequence: str) -> None:
    image, truth = render(sequence, 0)
    t, band = truth
    assert band.kind == "bright"
    qb = ellipse_q(band)
    qt = ellipse_q(t)
    img = image.astype(float)
    on_band = img[(qb < 0.6) & (qt > 1.15)].mean()
    assert on_band > img[(qt > 1.3) & (qt < 1.8) & (qb > 2.0)].mean() + 30
    # where the band crosses the target the target stays dark (the truth is the ellipse)
    assert img[(qb < 1.0) & (qt < 0.95)].mean() < on_band - 40
    assert (qb[qt < 1.0] < 1.0).any() and (qb[qt > 1.0] < 1.0).any()  # over the edge


@pytest.mark.parametrize("sequence", ["scanner_linear", "scanner_sector"])
def test_scanner_layout_overlays_touch_the_image(sequence: str) -> None:
    image, _ = render(sequence, 0)
    area = ph.image_area_mask(sequence)
    overlays = ph.overlay_image(sequence) > 0
    touching = cv2.dilate(area.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert (overlays & touching).sum() > 50  # ruler, annotation, marks against the image
    if sequence == "scanner_sector":
        box = ph.bmode_mask()
        assert np.count_nonzero(box & ~area) > 40000  # black beside the sector
        assert not image[box & ~area & ~overlays].any()


def test_source_plays_a_hard_case_with_its_truth() -> None:
    n = sequence_length("neighbour_overlap")
    src = PhantomSource("neighbour_overlap", realtime=False, loop=False)
    src.open()
    frames = []
    while True:
        try:
            frames.append(src.read(1.0))
        except EOFError:
            break
    src.close()
    assert len(frames) == n
    assert [t.kind for t in frames[7].truth] == ["target", "neighbour"]
    image, truth = render("neighbour_overlap", 7)
    assert frames[7].image.tobytes() == image.tobytes() and frames[7].truth == truth
