"""The evolution's operators, contour geometry, force field and loop, on synthetic images."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from daemon.config import Settings, settings_from_dict
from daemon.drivers.phantom import render
from daemon.features import TargetStatus
from daemon.frames import Frame
from daemon.tracker import descriptors as D  # noqa: N812
from daemon.tracker.evolve import (
    STOP_BUDGET,
    STOP_CONVERGED,
    STOP_MAX_ITER,
    evolve,
    geometry,
    operators,
)
from daemon.tracker.moments import features, features_from_moments, sampled_moments
from daemon.tracker.potentials import force_field, median_u8
from daemon.tracker.tracker import area_depth, inside_fraction, simple_star
from daemon.tracking import TrackingPipeline, track_params


def _irregular_q(h: int = 6) -> np.ndarray:
    u = np.linspace(0, 2 * np.pi, 128, endpoint=False)
    r = 30 + 4 * np.cos(3 * u) + 2 * np.sin(5 * u)
    pts = np.column_stack([200 + r * np.cos(u), 150 + 0.8 * r * np.sin(u)])
    return D.make_positive(D.from_points(pts, h))


def test_operators_are_the_basis_interleaved_and_the_force_is_b_jt() -> None:
    params = track_params(Settings())
    d = params.design
    ops = operators(d)
    q = _irregular_q(d.harmonics)
    n = d.points
    v = ops.geometry @ q
    pts = D.to_points(q, n)
    dphi = D.basis_derivative(d.harmonics, n)
    qx, qy = D.split(q)
    tx, ty = dphi @ qx, dphi @ qy
    np.testing.assert_allclose(v[: 2 * n].reshape(n, 2), pts, atol=1e-9)
    np.testing.assert_allclose(v[2 * n :].reshape(n, 2), np.column_stack([ty, -tx]), atol=1e-9)
    np.testing.assert_allclose(ops.loop_geometry @ q.astype(np.float32), v, rtol=1e-4, atol=1e-3)
    # force: B (N0/N) J^T with J's rows interleaved; a unit x force at point 0 moves a0 only
    # through the constant basis function
    f = np.zeros(2 * n, np.float32)
    f[0] = 1.0
    expect = np.diag(d.B) * d.force_scale * np.r_[D.basis(d.harmonics, n)[0], np.zeros(q.size // 2)]
    np.testing.assert_allclose(ops.force @ f, expect, rtol=1e-5, atol=1e-9)


def test_geometry_normals_point_outward_with_unit_length() -> None:
    d = track_params(Settings()).design
    q = _irregular_q(d.harmonics)
    g = geometry(q, operators(d))
    np.testing.assert_allclose(np.hypot(g.normals[:, 0], g.normals[:, 1]), 1.0, atol=1e-9)
    poly = D.to_points(q, 512).astype(np.float32)
    for p, nrm in zip(g.points[::16], g.normals[::16], strict=True):
        ox, oy = p + 2 * nrm
        ix, iy = p - 2 * nrm
        out = cv2.pointPolygonTest(poly, (float(ox), float(oy)), False)
        inn = cv2.pointPolygonTest(poly, (float(ix), float(iy)), False)
        assert out < 0 < inn
    # the speed is |dC/du|: neighbouring points are speed * 2 pi / N apart
    step = np.hypot(*np.diff(g.points, axis=0).T)
    mid_speed = (g.speed[:-1] + g.speed[1:]) / 2
    np.testing.assert_allclose(step, mid_speed * 2 * np.pi / d.points, rtol=0.02)


def test_features_from_the_contour_samples_equal_the_descriptor_moments() -> None:
    d = track_params(Settings()).design
    q = _irregular_q(d.harmonics)
    g = geometry(q, operators(d))
    f = features_from_moments(*sampled_moments(g.points[:, 0], g.points[:, 1], g.dy_du))
    ref = features(q)
    for name in ("area", "cx", "cy", "mu20", "mu02", "mu11", "semi_major", "semi_minor"):
        assert getattr(f, name) == pytest.approx(getattr(ref, name), rel=1e-10)


def _disk_image(cx: float, cy: float, r: float) -> np.ndarray:
    """A dark disk (40) on a bright (160) speckle-free background, 320 x 240."""
    img = np.full((240, 320), 160, np.uint8)
    big = np.full((240 * 8, 320 * 8), 160, np.uint8)
    cv2.circle(big, (int(cx * 8 + 4), int(cy * 8 + 4)), int(r * 8), 40, -1, cv2.LINE_AA)
    img[:] = cv2.resize(big, (320, 240), interpolation=cv2.INTER_AREA)
    return img


def _field_for(img: np.ndarray, q: np.ndarray):
    params = track_params(Settings())
    ops = operators(params.design)
    g = geometry(q, ops)
    field = force_field(
        img, None, g.points, g.normals, g.speed, (0, 0), params.potential, local=False
    )  # one contour-wide level, as for a contour just acquired
    return field, params, ops


def test_evolution_converges_onto_a_disk_from_an_ellipse_near_it() -> None:
    """From an off-centre ellipse a few px inside the edge (as an acquisition leaves it)."""
    img = _disk_image(160.0, 120.0, 40.0)
    q0 = D.ellipse_descriptors(162.0, 119.0, 37.0, 34.0, 20.0, 6)
    field, params, ops = _field_for(img, q0)
    res = evolve(
        q0, field, params.design, max_iterations=400, tolerance_px=0.1, window=4, ops=ops
    )
    assert res.stop == STOP_CONVERGED and res.displacement_px < 0.1
    f = features(res.q)
    assert math.hypot(f.cx - 160.0, f.cy - 120.0) < 0.5
    assert f.area == pytest.approx(math.pi * 40.0**2, rel=0.06)


def test_evolution_reports_the_iteration_cap_and_the_budget() -> None:
    img = _disk_image(160.0, 120.0, 40.0)
    q0 = D.ellipse_descriptors(160.0, 120.0, 36.0, 36.0, 0.0, 6)
    field, params, ops = _field_for(img, q0)
    capped = evolve(q0, field, params.design, max_iterations=3, tolerance_px=0.1, window=4, ops=ops)
    assert capped.stop == STOP_MAX_ITER and capped.iterations == 3
    assert features(capped.q).area > math.pi * 36.0**2  # it did grow
    ticks = iter(range(100))
    budget = evolve(
        q0, field, params.design, max_iterations=400, tolerance_px=0.1, window=4,
        deadline_s=2.0, clock=lambda: next(ticks), ops=ops,
    )  # fmt: skip
    assert budget.stop == STOP_BUDGET and budget.iterations == 3


def test_inside_fraction_fast_path_agrees_with_counting() -> None:
    """The depth map's shortcut answers 1.0 only where counting the points says so too."""
    roi = np.zeros((240, 320), np.uint8)
    cv2.ellipse(roi, (160, 100), (150, 130), 0, 0, 180, 1, -1)  # a sector-like area
    depth = area_depth(roi)
    rng = np.random.default_rng(3)
    shortcut = 0
    for _ in range(300):
        q = D.ellipse_descriptors(*rng.uniform((0, 0, 5, 5, 0), (320, 240, 40, 40, 180)), 4)
        pts = D.to_points(q, 64)
        fast = inside_fraction(pts, roi, depth)
        slow = inside_fraction(pts, roi)
        assert fast == pytest.approx(slow)
        shortcut += fast == 1.0
    assert shortcut > 20  # the shortcut was taken, not only the counting


@pytest.mark.parametrize("ksize", [3, 5, 7])
def test_the_speckle_median_equals_opencvs_on_windows_of_every_size(ksize: int) -> None:
    """The 5 x 5 median taken through uint16 gives OpenCV's uint8 values exactly, on
    tracking windows from the smallest to a whole frame, speckle and saturated alike."""
    rng = np.random.default_rng(ksize)
    for h, w in [(12, 9), (41, 60), (60, 61), (110, 117), (171, 140), (480, 640)]:
        img = rng.integers(0, 256, (h, w), dtype=np.uint8)
        img[: h // 4] = 255  # a saturated band and a black one: the range's ends
        img[-(h // 4) :] = 0
        view = img[1:, 2:]  # a window cut from a frame: not contiguous
        for src in (img, view):
            out = median_u8(src, ksize)
            assert out.dtype == np.uint8
            assert np.array_equal(out, cv2.medianBlur(np.ascontiguousarray(src), ksize))


def test_depth_counts_the_frame_edge_as_off_the_area() -> None:
    """A lower bound on the Euclidean distance, within 2 % of it, the frame's edge off."""
    depth = area_depth(np.ones((50, 60), np.uint8))
    assert 0.98 <= depth[0, 30] <= 1.0 and 0.98 * 25.0 <= depth[25, 30] <= 25.0
    roi = np.zeros((200, 300), np.uint8)
    cv2.circle(roi, (150, 100), 90, 1, -1)
    exact = cv2.distanceTransform(
        cv2.copyMakeBorder(roi, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0),
        cv2.DIST_L2, cv2.DIST_MASK_PRECISE,
    )[1:-1, 1:-1]  # fmt: skip
    depth = area_depth(roi)
    assert np.all(depth <= exact + 1e-4) and np.all(depth >= 0.96 * exact - 1e-4)


def test_reload_with_other_harmonics_and_points_keeps_tracking() -> None:
    """A configuration with other h and Np re-expresses the contour and tracks on."""
    pipe = TrackingPipeline(Settings())
    img, truths = render("lateral", 0, 1)
    t = truths[0]
    pipe.acquire_seed(img, t.cx_px, t.cy_px)
    for i in range(3):
        img, truths = render("lateral", i, 1)
        pipe.process(Frame(img, i, 0.0))
    pipe.reconfigure(settings_from_dict({"snake": {"harmonics": 8, "points": 192}}))
    for i in range(3, 12):
        img, truths = render("lateral", i, 1)
        (f,) = pipe.process(Frame(img, i, 0.0))
        assert f.status == TargetStatus.TRACKING, f.reason
    t = truths[0]
    assert math.hypot(f.cx_px - t.cx_px, f.cy_px - t.cy_px) < 1.0
    assert f.valid and abs(f.area_px - t.area_px) / t.area_px < 0.05


@pytest.mark.parametrize("scale", [0.5, 1.5])
def test_an_initial_ellipse_well_off_the_target_size_still_tracks(scale: float) -> None:
    """An ellipse half or one and a half times the target: the rings around it both miss the
    edge, the window's Otsu classes stand in, and the first frame is already on target."""
    pipe = TrackingPipeline(Settings())
    img, truths = render("lateral", 0, 1)
    t = truths[0]
    pipe.acquire_ellipse(img, t.cx_px + 4, t.cy_px - 3, scale * t.a_px, scale * t.b_px, 30.0)
    for i in range(4):
        img, truths = render("lateral", i, 1)
        (f,) = pipe.process(Frame(img, i, 0.0))
        t = truths[0]
        assert f.status == TargetStatus.TRACKING and f.valid, f"frame {i}: {f.reason}"
        assert math.hypot(f.cx_px - t.cx_px, f.cy_px - t.cy_px) < 1.0
        assert abs(f.area_px - t.area_px) / t.area_px < 0.05


def test_a_diverging_evolution_stops_early_without_numpy_warnings(recwarn) -> None:
    """Forces far beyond the design's (a grossly wrong field) make the contour blow up: the
    loop gives up once the displacement is absurd, and no RuntimeWarning escapes."""
    img = _disk_image(160.0, 120.0, 40.0)
    q0 = D.ellipse_descriptors(160.0, 120.0, 36.0, 36.0, 0.0, 6)
    field, params, ops = _field_for(img, q0)
    rng = np.random.default_rng(1)
    field.stack[..., :2] = rng.normal(0.0, 1e7, field.stack[..., :2].shape)
    res = evolve(q0, field, params.design, max_iterations=400, tolerance_px=0.1, window=4, ops=ops)
    assert res.stop == STOP_MAX_ITER and res.iterations < 50
    assert not res.displacement_px < 1e6
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_star_shortcut_never_passes_a_crossing_contour() -> None:
    """Random contours with strong harmonics: whenever the star test says "simple", the dense
    segment test finds no crossing; and it does say so for most of the tame ones."""
    d = track_params(Settings()).design
    ops = operators(d)
    rng = np.random.default_rng(7)
    passed = crossing = 0
    for _ in range(400):
        q = np.zeros(4 * d.harmonics + 2)
        n = 2 * d.harmonics + 1
        q[0], q[n] = 200.0, 150.0
        q[1], q[n + d.harmonics + 1] = 40.0, 40.0  # a circle of radius 40 ...
        ell = np.tile(np.arange(1, d.harmonics + 1), 2)  # harmonic of each coefficient
        size = rng.uniform(2, 30)  # ... with random harmonics, weaker as they go up
        q[1:n] += rng.normal(0, size, n - 1) / ell
        q[n + 1 :] += rng.normal(0, size, n - 1) / ell
        q = D.make_positive(q)
        f = features(q)
        star = simple_star(geometry(q, ops), f.cx, f.cy)
        crosses = D.self_intersects(D.to_points(q, 360))
        assert not (star and crosses)
        passed += star
        crossing += crosses
    assert passed > 50 and crossing > 50  # both kinds were drawn


def _graded_disk(gain_per_px: float, seed: int) -> np.ndarray:
    """A dark disk (r 45 px at 320, 240) on 150 grey, with a depth gain of gain_per_px grey
    levels a row added inside and out alike (as TGC or attenuation do), and noise."""
    h, w, ss = 480, 640, 8
    m = np.zeros((h * ss, w * ss), np.uint8)
    cv2.circle(m, (320 * ss + ss // 2, 240 * ss + ss // 2), 45 * ss, 255, -1, cv2.LINE_AA)
    cover = cv2.resize(m, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    rows = np.arange(h, dtype=np.float32)[:, None] - 240.0
    img = 150.0 - 100.0 * cover + gain_per_px * rows
    img += np.random.default_rng(seed).normal(0.0, 6.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_depth_gain_does_not_shift_the_centroid() -> None:
    """The inside level follows the outside's depth trend: with +-27 grey levels of gain
    across the disk, the centroid stays within 0.2 px in depth (one inside level for the
    whole contour put it 0.3 px off)."""
    pipe = TrackingPipeline(Settings())
    pipe.acquire_ellipse(None, 320.0, 240.0, 45.0, 45.0, 0.0)
    for i in range(5):
        (f,) = pipe.process(Frame(_graded_disk(0.6, i), i, 0.0))
    assert f.valid
    assert abs(f.cy_px - 240.0) < 0.2 and abs(f.cx_px - 320.0) < 0.2
    assert f.area_px == pytest.approx(math.pi * 45.0**2, rel=0.03)


@pytest.mark.parametrize("relevel_px", [None, 1.0])
def test_a_contour_dark_all_round_stops_at_the_window_edge(relevel_px: float | None) -> None:
    """Levels that say "dark" on both sides of every point push the contour outward
    everywhere: the region force (unit normal, w_region at most) and the wall beyond the
    window stop it at the window's edge, long before the cap, instead of inflating without
    end on the replicated border."""
    img = _disk_image(160.0, 120.0, 40.0)
    q0 = D.ellipse_descriptors(160.0, 120.0, 36.0, 36.0, 0.0, 6)
    field, params, ops = _field_for(img, q0)
    field.stack[..., 2] = 10.0  # darker than any level: outward force all round
    field.smoothed[:] = 10.0  # ... also where the levels are re-taken
    res = evolve(
        q0, field, params.design, max_iterations=600, tolerance_px=0.1, window=4, ops=ops,
        relevel_px=relevel_px,
    )  # fmt: skip
    pts = D.to_points(res.q, 128)
    h, w = field.stack.shape[:2]
    assert np.all(np.isfinite(pts))
    assert pts.min() >= -2.0 and pts[:, 0].max() <= w + 1.0 and pts[:, 1].max() <= h + 1.0
    assert res.iterations < 600


@pytest.mark.parametrize(
    ("points", "harmonics", "centroid_px", "area_rel"),
    [(256, 6, 0.5, 0.02), (64, 6, 0.5, 0.02), (16, 3, 1.0, 0.12)],  # 16: a coarse contour
)
def test_the_arc_a_touching_neighbour_hides_moves_with_the_target(
    points: int, harmonics: int, centroid_px: float, area_rel: float
) -> None:
    """A prediction that put the contour 4 px too far toward a touching dark neighbour: the
    points across the neighbour have no contrast and are held, but held where the frame
    began they stay 4 px into it while the rest of the contour goes back to the target's
    edge, and the contour stretches into the neighbour (area +4 %, centroid 1.3 px toward
    it). Held relative to the translation the points away from the arc have made, the arc
    goes back with them: at the design's 256 points and down to the fewest the
    configuration allows."""
    big = np.full((240 * 8, 320 * 8), 160, np.uint8)
    for cx, r in ((150.0, 35.0), (150.0 + 35.0 + 30.0 - 8.0, 30.0)):  # overlapping by 8 px
        cv2.circle(big, (int(cx * 8 + 4), 120 * 8 + 4), int(r * 8), 40, -1, cv2.LINE_AA)
    img = cv2.resize(big, (320, 240), interpolation=cv2.INTER_AREA)
    q0 = D.ellipse_descriptors(154.0, 120.0, 35.0, 35.0, 0.0, harmonics)  # 4 px to the right
    params = track_params(
        settings_from_dict({"snake": {"points": points, "harmonics": harmonics}})
    )
    ops = operators(params.design)
    g = geometry(q0, ops)
    field = force_field(img, None, g.points, g.normals, g.speed, (0, 0), params.potential)
    assert field.anchor is not None and np.count_nonzero(field.anchor) >= points // 32  # the arc
    res = evolve(q0, field, params.design, max_iterations=300, tolerance_px=0.05, window=4,
                 ops=ops)  # fmt: skip
    f = features(res.q)
    assert math.hypot(f.cx - 150.0, f.cy - 120.0) < centroid_px
    assert f.area == pytest.approx(math.pi * 35.0**2, rel=area_rel)
