"""Descriptors, Jacobian, dynamics design and exact moments."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from daemon.config import SnakeConfig
from daemon.tracker import descriptors as D  # noqa: N812
from daemon.tracker.moments import features, to_mm
from daemon.tracking import snake_design


def test_round_trip_points_descriptors() -> None:
    h, n = 6, 256
    q = D.ellipse_descriptors(120.0, 90.0, 30.0, 12.0, -40.0, h)
    q[3] += 2.0
    q[2 * h + 1 + 5] -= 1.5
    assert np.allclose(D.from_points(D.to_points(q, n), h), q, atol=1e-12)
    # a0 is the mean of the points: the one convention
    assert D.to_points(q, n)[:, 0].mean() == pytest.approx(q[0], abs=1e-12)


def test_jacobian_matches_finite_differences() -> None:
    h, n = 5, 64
    q = D.ellipse_descriptors(50.0, 40.0, 20.0, 10.0, 10.0, h)
    J = D.jacobian(h, n)
    eps = 1e-6
    fd = np.empty_like(J)
    for k in range(q.size):
        dq = np.zeros_like(q)
        dq[k] = eps
        p1 = D.to_points(q + dq, n)
        p0 = D.to_points(q - dq, n)
        fd[:, k] = np.r_[(p1 - p0)[:, 0], (p1 - p0)[:, 1]] / (2 * eps)
    assert np.allclose(J, fd, atol=1e-7)


def test_resampling_spreads_points_evenly_and_keeps_the_shape() -> None:
    h, n = 6, 128
    q = D.ellipse_descriptors(100.0, 100.0, 50.0, 10.0, 0.0, h)
    pts = D.to_points(q, n)
    seg = np.hypot(*np.diff(np.vstack([pts, pts[:1]]), axis=0).T)
    assert seg.max() / seg.min() > 3  # an eccentric ellipse is unevenly spaced in u
    q2 = D.resample_descriptors(q, n)
    pts2 = D.to_points(q2, n)
    seg2 = np.hypot(*np.diff(np.vstack([pts2, pts2[:1]]), axis=0).T)
    # h harmonics cannot be exactly arc-length parametrised; far more even all the same
    assert seg2.max() / seg2.min() < 0.5 * seg.max() / seg.min()
    # truncation to h harmonics costs an extreme 5:1 ellipse under 1 % of its area ...
    assert features(q2).area == pytest.approx(features(q).area, rel=1e-2)
    # ... and a target-like 2:1 ellipse almost nothing
    q3 = D.ellipse_descriptors(100.0, 100.0, 40.0, 20.0, 30.0, h)
    assert features(D.resample_descriptors(q3, n)).area == pytest.approx(
        features(q3).area, rel=1e-3
    )


def test_orientation_is_normalised_positive() -> None:
    q = D.ellipse_descriptors(10.0, 10.0, 5.0, 3.0, 0.0, 3)
    rev = D.from_points(D.to_points(q, 64)[::-1], 3)
    assert D.signed_area(rev) < 0
    assert D.signed_area(D.make_positive(rev)) == pytest.approx(D.signed_area(q))


@pytest.mark.parametrize("h", [1, 3, 6, 9])
@pytest.mark.parametrize("theta", [-89.0, -30.0, 0.5, 45.0, 90.0])
def test_moments_exact_on_ellipses(h: int, theta: float) -> None:
    a, b, cx, cy = 47.3, 21.9, 311.2, 207.7
    f = features(D.ellipse_descriptors(cx, cy, a, b, theta, h))
    rel = 1e-9
    assert f.area == pytest.approx(math.pi * a * b, rel=rel)
    assert f.cx == pytest.approx(cx, rel=rel)
    assert f.cy == pytest.approx(cy, rel=rel)
    assert f.semi_major == pytest.approx(a, rel=rel)
    assert f.semi_minor == pytest.approx(b, rel=rel)
    assert f.theta_deg == pytest.approx(theta, abs=1e-7)
    assert f.eccentricity == pytest.approx(math.sqrt(1 - (b / a) ** 2), rel=rel)


def test_moments_match_polygon_moments() -> None:
    """A non-elliptic contour: the descriptor moments equal the polygon's (fine sampling)."""
    h = 6
    q = D.ellipse_descriptors(300.0, 240.0, 60.0, 40.0, 20.0, h)
    q[3] += 8.0  # a_3
    q[2 * h + 1 + h + 2] -= 6.0  # d_2
    f = features(q)
    poly = D.to_points(q, 20000).astype(np.float32)
    m = cv2.moments(poly)
    assert f.area == pytest.approx(abs(m["m00"]), rel=1e-6)
    assert f.cx == pytest.approx(m["m10"] / m["m00"], rel=1e-6)
    assert f.cy == pytest.approx(m["m01"] / m["m00"], rel=1e-6)
    assert f.mu20 == pytest.approx(m["mu20"] / m["m00"], rel=1e-5)
    assert f.mu11 == pytest.approx(m["mu11"] / m["m00"], rel=1e-5)


def test_anisotropic_pixels_are_physical() -> None:
    """A 40 x 20 px axis-aligned ellipse with 0.1 x 0.2 mm pixels is a 4 mm circle."""
    q = D.ellipse_descriptors(100.0, 60.0, 40.0, 20.0, 0.0, 4)
    mm = to_mm(features(q), 0.1, 0.2, (20.0, 10.0))
    assert mm.area == pytest.approx(math.pi * 16, rel=1e-9)
    assert mm.semi_major == pytest.approx(4.0, rel=1e-9)
    assert mm.semi_minor == pytest.approx(4.0, rel=1e-9)
    assert mm.cx == pytest.approx(8.0) and mm.cy == pytest.approx(10.0)
    # tilted: the physical angle differs from the pixel angle
    q2 = D.ellipse_descriptors(100.0, 60.0, 40.0, 10.0, 45.0, 4)
    px = features(q2)
    mm2 = to_mm(features(q2), 0.1, 0.2, (0.0, 0.0))
    assert px.theta_deg == pytest.approx(45.0)
    assert mm2.theta_deg == pytest.approx(math.degrees(math.atan2(0.2, 0.1)), abs=2.0)


def test_self_intersection() -> None:
    q = D.ellipse_descriptors(0.0, 0.0, 10.0, 5.0, 0.0, 3)
    assert not D.self_intersects(D.to_points(q, 64))
    t = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    eight = np.column_stack([np.sin(t), np.sin(2 * t)])
    assert D.self_intersects(eight)


def test_design_places_lowest_pole_at_p_and_keeps_balances_across_sizes() -> None:
    base = SnakeConfig()
    d0 = snake_design(base)
    assert d0.poles.min() == pytest.approx(base.p, abs=1e-9)
    r0 = d0.ratios()
    assert r0["alpha"] == pytest.approx(base.alpha) and r0["beta"] == pytest.approx(base.beta)
    for h, n in [(3, 128), (9, 256), (12, 512)]:
        d = snake_design(base.model_copy(update={"harmonics": h, "points": n}))
        r = d.ratios()
        assert r["alpha"] == pytest.approx(r0["alpha"], rel=1e-12)
        assert r["beta"] == pytest.approx(r0["beta"], rel=1e-12)
        assert d.poles.min() == pytest.approx(base.p, abs=1e-9)
        assert d.force_scale == pytest.approx(base.base_points / n)
    # the balloon: rho is kept, only the first harmonic may exceed a pole of 1
    db = snake_design(base.model_copy(update={"rho": 1.8}))
    assert db.ratios()["rho"] == pytest.approx(1.8, rel=1e-9)
    assert np.sum(db.poles > 1 + 1e-12) == 2  # the (a1, d1) and (b1, c1) inflation modes


def test_mm_features_equal_those_of_the_mapped_contour() -> None:
    """to_mm from pixel moments equals the features of the contour mapped to mm first."""
    pts = D.to_points(D.ellipse_descriptors(120.0, 80.0, 30.0, 12.0, 25.0, 5), 64)
    pts = pts + np.column_stack([3 * np.sin(5 * np.linspace(0, 2 * np.pi, 64)), np.zeros(64)])
    q = D.make_positive(D.from_points(pts, 5))
    sx, sy, origin = 0.12, 0.31, (17.0, -4.0)
    mapped = (D.to_points(q, 64) - origin) * (sx, sy)
    direct = features(D.make_positive(D.from_points(mapped, 5)))
    mm = to_mm(features(q), sx, sy, origin)
    for name in ("area", "cx", "cy", "mu20", "mu02", "mu11", "semi_major", "semi_minor"):
        assert getattr(mm, name) == pytest.approx(getattr(direct, name), rel=1e-9, abs=1e-12)
    assert mm.theta_deg == pytest.approx(direct.theta_deg, abs=1e-7)


def test_motion_prediction_locks_on_a_constant_velocity_and_is_bounded() -> None:
    from daemon.tracker.predict import MotionState, moved

    m = MotionState.start(100.0, 50.0, 1000.0)
    assert m.predicted() == (100.0, 50.0, 1.0)  # no velocity until measured
    for k in range(1, 8):
        m.update(100.0 + 6.0 * k, 50.0 - 3.0 * k, 1000.0 * 1.02**k)
    px, py, ratio = m.predicted()
    assert px == pytest.approx(100.0 + 6.0 * 8, abs=0.05)
    assert py == pytest.approx(50.0 - 3.0 * 8, abs=0.05)
    assert ratio == pytest.approx(math.sqrt(1.02), abs=1e-3)  # size is sqrt(area)
    m.update(1000.0, 50.0, 1000.0)  # one wild result cannot throw the next start far away
    assert math.hypot(m.vx_px, m.vy_px) <= 24.0 + 1e-9
    # the contour moved by the prediction: translated and scaled about the centroid
    q = D.ellipse_descriptors(20.0, 30.0, 10.0, 5.0, 0.0, 4)
    f0, f1 = features(q), features(moved(q, 20.0, 30.0, 3.0, -2.0, 1.1))
    assert (f1.cx, f1.cy) == pytest.approx((23.0, 28.0))
    assert f1.area == pytest.approx(f0.area * 1.21)


def test_edge_support_finds_the_edge_and_not_a_contour_inside_the_target() -> None:
    from daemon.tracker.quality import edge_support

    yy, xx = np.mgrid[0:200, 0:200].astype(np.float32)
    img = np.where(np.hypot(xx - 100, yy - 100) < 40, 40.0, 120.0).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    u = np.linspace(0, 2 * np.pi, 128, endpoint=False)
    normals = np.column_stack([np.cos(u), np.sin(u)])
    level = np.full(128, 40.0 + 0.6 * 80.0)
    on_edge = edge_support(img, 100 + 40 * normals, normals, level, 80.0)
    assert on_edge.mean() == 1.0
    off = 100 + 40 * normals + (0.0, 20.0)  # moved 20 px down: most of it off the edge
    s = edge_support(img, off, normals, level, 80.0)
    assert 0.0 < s.mean() < 0.5
    assert not s[(normals[:, 1] < -0.9)].any()  # the top lies 20 px inside the target
    assert not s[(normals[:, 1] > 0.9)].any()  # the bottom 20 px outside it


def test_quality_is_one_for_clean_evidence_and_falls_with_each_piece() -> None:
    from daemon.tracker.quality import FACTOR_MEANINGS, Evidence, quality, weakest

    good = Evidence(1.0, 0.05, 0.1, 0.5, 70.0, 0.01, 1.0)
    assert quality(good) == 1.0
    from dataclasses import replace

    for name, worse in (
        ("support", replace(good, support=0.5)),
        ("creep", replace(good, creep_px=0.6)),
        ("area", replace(good, area_rate=0.3)),
        ("contrast", replace(good, contrast_ratio=0.36)),
        ("size", replace(good, size_px=10.0 * math.sqrt(math.pi))),  # radius 10 px
        ("touch", replace(good, touch_growth=1.08)),
        ("pull", replace(good, pull_px=2.0)),
        ("opposed", replace(good, opposed=0.4)),
        ("hidden", replace(good, hidden=0.25)),
        ("hidden_one", replace(good, hidden_one=0.3)),
        ("rough", replace(good, rough=0.07)),
    ):
        assert quality(worse) < 0.5, worse
        # the reason a not-valid target gives names the piece of evidence against it
        assert weakest(worse) == (name, pytest.approx(quality(worse))), worse
        assert name in FACTOR_MEANINGS
    assert weakest(good) == ("support", 1.0)  # nothing against it: the first, at 1
    assert 0.5 <= quality(replace(good, miss_px=40.0)) < 1.0  # a miss alone halves it
    assert weakest(replace(good, miss_px=40.0))[0] == "miss"


def test_roughness_is_nothing_for_an_ellipse_or_lobes_and_much_for_a_disc_taken_in() -> None:
    """An ellipse of any elongation and a three-lobed outline like sample01's are smooth beyond
    their ellipse, and so is a circle with one smooth bulge; the lobed outline with a 15 px
    disc taken in between two lobes (two sharp concave corners) is not: the roughness puts
    the first under the factor's full mark and the last past its half."""
    from daemon.tracker.quality import ROUGH_FULL, ROUGH_NONE, roughness

    u = np.linspace(0, 2 * np.pi, 1024, endpoint=False)

    def fitted(points: np.ndarray) -> np.ndarray:
        return D.make_positive(D.from_points(D.resample_polygon(points, 256), 6))

    for aspect in (1.0, 2.0, 4.0, 8.0):
        for turn in (0.0, 0.7):
            x, y = 40 * np.cos(u), 40 / aspect * np.sin(u)
            c, s = math.cos(turn), math.sin(turn)
            q = fitted(np.c_[100 + c * x - s * y, 80 + s * x + c * y])
            assert roughness(q) < 0.02, (aspect, turn)
            assert roughness(q * 2.5) == pytest.approx(roughness(q), abs=1e-12)  # scale
    lobed = 42 * (1 + 0.03 * np.cos(u) + 0.14 * np.cos(2 * u) + 0.26 * np.cos(3 * u))
    outline = np.c_[lobed * np.cos(u), lobed * np.sin(u)]
    q_lobed = fitted(outline)
    assert roughness(q_lobed) < ROUGH_FULL
    # the same outline with a disc of radius 15 px taken in between two lobes, 10 px into it
    mask = np.zeros((200, 200), np.uint8)
    cv2.fillPoly(mask, [np.round(outline + 100).astype(np.int32)], 1)
    notch = math.pi / 3  # a lobe's radius is least here
    reach = 42 * (1 + 0.03 * math.cos(notch) + 0.14 * math.cos(2 * notch) - 0.26) + 5
    cv2.circle(mask, (round(100 + reach * math.cos(notch)), round(100 + reach * math.sin(notch))),
               15, 1, -1)
    cnts, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    q_merged = fitted(max(cnts, key=cv2.contourArea).reshape(-1, 2).astype(float))
    assert roughness(q_merged) > 0.5 * (ROUGH_FULL + ROUGH_NONE), roughness(q_merged)
    # the same outlines traversed the other way round (u -> -u: b and d negated)
    for q in (q_lobed, q_merged):
        h = D.harmonics_of(q)
        back = q.copy()
        back[h + 1 : 2 * h + 1] *= -1
        back[3 * h + 2 :] *= -1
        assert D.signed_area(back) < 0
        assert roughness(back) == pytest.approx(roughness(q), rel=1e-6)
    # a smooth bulge (8 px high, 0.3 rad wide on a 40 px circle) is a shape, not roughness
    bulge = 40 + 8 * np.exp(-((((u - 1.0 + np.pi) % (2 * np.pi)) - np.pi) / 0.3) ** 2)
    assert roughness(fitted(np.c_[bulge * np.cos(u), bulge * np.sin(u)])) < ROUGH_FULL


def test_after_an_area_jump_the_area_is_judged_against_the_last_valid_frame() -> None:
    """A jump of the area beyond the predicted one (a neighbour as dark taken in) is not
    forgiven on the next frame, whose prediction already holds it: until the area is back
    near the last valid frame's, the rate is taken against that; a fresh acquisition or a
    return clears it, and a small change never sets it."""
    from types import SimpleNamespace

    from daemon.tracker.quality import AREA_RATE_FULL
    from daemon.tracker.tracker import AREA_JUMP, MultiTracker

    t = SimpleNamespace(jump_area=0.0, jump_frames=0, size_ref=1000.0)
    rate = MultiTracker._area_rate
    assert rate(t, False, 1050.0, 1000.0) == pytest.approx(math.log(1.05))
    assert t.jump_area == 0.0  # under AREA_JUMP: nothing kept
    assert math.log(1.2) > AREA_JUMP
    assert rate(t, False, 1200.0, 1000.0) == pytest.approx(math.log(1.2))
    assert t.jump_area == 1000.0
    # the next frame is predicted at the jumped area, but still judged against 1000
    assert rate(t, False, 1190.0, 1200.0) == pytest.approx(math.log(1.19))
    assert t.jump_frames == 2
    assert rate(t, False, 1050.0, 1190.0) == pytest.approx(math.log(1190.0 / 1050.0))
    assert t.jump_area == 0.0 and math.log(1.05) <= AREA_RATE_FULL  # back: cleared
    rate(t, False, 1300.0, 1000.0)
    assert t.jump_area == 1000.0
    assert rate(t, True, 1300.0, 1000.0) == 0.0 and t.jump_area == 0.0  # re-acquired


def test_quality_size_needs_more_of_a_faint_target_and_ignores_growth() -> None:
    """A radius of 15 px is enough at the reference contrast-to-noise, not at a third less
    (the edge is placed that much less well); a contour grown from radius 15 to 30 px since
    the last valid frame is judged at 15."""
    from dataclasses import replace

    from daemon.tracker.quality import CNR_REF, Evidence, quality

    r15 = Evidence(1.0, 0.05, 0.1, 0.5, 15.0 * math.sqrt(math.pi), 0.01, 1.0)
    assert quality(r15) >= 0.7
    assert quality(replace(r15, cnr=2.0 * CNR_REF)) == quality(r15)  # no trust beyond 1 px
    faint = replace(r15, cnr=0.66 * CNR_REF)
    assert quality(faint) < 0.5
    grown = replace(faint, size_px=30.0 * math.sqrt(math.pi), size_ref_px=r15.size_px)
    assert quality(replace(grown, size_ref_px=math.inf)) >= 0.9
    assert quality(grown) == quality(faint)


def _circle(cx: float, cy: float, r: float, n: int = 256) -> tuple[np.ndarray, np.ndarray]:
    u = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    normals = np.stack([np.cos(u), np.sin(u)], 1)
    return np.array([cx, cy]) + r * normals, normals


def test_gap_direction_points_at_the_unsupported_arc_and_ignores_scattered_gaps() -> None:
    from daemon.tracker.quality import gap_direction

    _, normals = _circle(0.0, 0.0, 30.0)
    below = ~(normals[:, 1] > 0.9)  # the arc facing down (+y) has no edge across it
    ux, uy, reach = gap_direction(below, normals)
    assert abs(ux) < 1e-6 and uy > 0.999 and reach > 0.9  # 14 % of the contour
    scattered = np.ones(256, bool)
    scattered[::16] = False  # 16 points all round
    assert gap_direction(scattered, normals)[2] < 0.05
    assert gap_direction(np.ones(256, bool), normals) == (0.0, 0.0, 0.0)


def test_opposed_gap_sees_arcs_without_edges_at_both_ends_of_an_axis() -> None:
    """A target pressed between neighbours above and below (no edge at either end in depth)
    is free to slide in depth; one neighbour below, or gaps scattered all round, hold it."""
    from daemon.tracker.quality import Evidence, opposed_gap, quality

    _, normals = _circle(0.0, 0.0, 30.0)
    both = ~(np.abs(normals[:, 1]) > 0.9)  # the arcs facing up and down have no edge
    one = ~(normals[:, 1] > 0.9)  # only the arc facing down
    scattered = np.ones(256, bool)
    scattered[::8] = False
    assert opposed_gap(both, normals) > 0.5
    assert opposed_gap(one, normals) == 0.0
    assert opposed_gap(scattered, normals) < 0.2
    assert opposed_gap(np.ones(256, bool), normals) == 0.0
    good = Evidence(support=0.95, creep_px=0.05, tolerance_px=0.1, miss_px=0.2, size_px=60.0,
                    area_rate=0.0, contrast_ratio=1.0)
    assert quality(good) == 1.0
    assert quality(replace(good, opposed=opposed_gap(both, normals))) == 0.0
    assert quality(replace(good, opposed=opposed_gap(scattered, normals))) == 1.0


def test_pull_latch_sees_a_contour_sliding_past_its_far_side_not_a_move() -> None:
    """The lower part bulging 6 px into the neighbour below moves the centroid away from
    the top (which holds); the whole target moving down by 6 px does not."""
    from daemon.tracker.quality import PullLatch, reach_from_far_side

    pts0, _ = _circle(100.0, 100.0, 30.0)
    latch = PullLatch(0.0, 1.0, reach_from_far_side(100.0, 100.0, pts0, 0.0, 1.0))
    moved = pts0 + (0.0, 6.0)
    assert abs(latch.drift_px(100.0, 106.0, moved)) < 1e-6
    bulged = pts0.copy()
    bulged[:, 1] = np.where(pts0[:, 1] > 100.0, 100.0 + 1.2 * (pts0[:, 1] - 100.0), pts0[:, 1])
    f = features_of_polygon(bulged)
    assert f[1] > 101.0
    assert latch.drift_px(f[0], f[1], bulged) > 1.0


def features_of_polygon(pts: np.ndarray) -> tuple[float, float]:
    """Area centroid of a closed polygon (shoelace)."""
    x, y = pts[:, 0], pts[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    c = x * yn - xn * y
    a = c.sum() / 2.0
    return float(((x + xn) * c).sum() / (6.0 * a)), float(((y + yn) * c).sum() / (6.0 * a))


def test_quality_falls_with_the_pull_toward_the_unsupported_arc() -> None:
    from dataclasses import replace

    from daemon.tracker.quality import PULL_FULL_PX, PULL_NONE_PX, Evidence, quality

    good = Evidence(1.0, 0.05, 0.1, 0.5, 70.0, 0.01, 1.0)
    assert quality(replace(good, pull_px=PULL_FULL_PX)) == 1.0
    assert quality(replace(good, pull_px=PULL_NONE_PX)) == 0.0
    assert 0.0 < quality(replace(good, pull_px=0.5 * (PULL_FULL_PX + PULL_NONE_PX))) < 1.0


def test_touch_drift_sees_a_creep_into_the_neighbour_not_a_move() -> None:
    """Against the contour when the neighbour began to touch (below): the whole target moved
    down by 6 px has not drifted; its lower part bulged into the neighbour has."""
    from daemon.tracker.quality import touch_drift_px

    pts0, _ = _circle(100.0, 100.0, 30.0)
    ref = (100.0, 100.0, pts0)
    below = (0.0, 1.0, 1.0)
    assert touch_drift_px(ref, 100.0, 106.0, pts0 + (0.0, 6.0), below) < 1e-6
    bulged = pts0.copy()
    bulged[:, 1] = np.where(pts0[:, 1] > 100.0, 100.0 + 1.2 * (pts0[:, 1] - 100.0), pts0[:, 1])
    cx, cy = features_of_polygon(bulged)
    assert touch_drift_px(ref, cx, cy, bulged, below) > 1.0
    assert touch_drift_px(ref, cx, cy, bulged, (0.0, 1.0, 0.5)) == pytest.approx(
        0.5 * touch_drift_px(ref, cx, cy, bulged, below))  # weighted by how it gathers
    assert touch_drift_px(None, cx, cy, bulged, below) == 0.0  # nothing touches
    assert touch_drift_px(ref, cx, cy, bulged, (0.0, 0.0, 0.0)) == 0.0  # no arc without edge


def test_quality_falls_with_the_drift_since_the_touch_as_with_the_pull() -> None:
    from daemon.tracker.quality import PULL_FULL_PX, PULL_NONE_PX, Evidence, quality

    good = Evidence(1.0, 0.05, 0.1, 0.5, 70.0, 0.01, 1.0)
    assert quality(replace(good, touch_drift_px=PULL_FULL_PX)) == 1.0
    assert quality(replace(good, touch_drift_px=PULL_NONE_PX)) == 0.0


def test_the_hidden_arc_is_the_longest_run_without_an_edge_round_the_contour() -> None:
    from daemon.tracker.quality import hidden_arc

    s = np.ones(100, bool)
    assert hidden_arc(s) == 0.0
    s[10:22] = False  # 12 points
    s[50:55] = False
    assert hidden_arc(s) == pytest.approx(0.12)
    s[:] = True
    s[:9] = False  # a run across the start and the end of the points: one arc of 15
    s[-6:] = False
    assert hidden_arc(s) == pytest.approx(0.15)
    assert hidden_arc(np.zeros(64, bool)) == 1.0


def test_quality_refuses_a_contour_a_fifth_of_which_is_one_arc_without_an_edge() -> None:
    """A neighbour hiding that much of the target leaves its edge there to a guess (on the
    benches the wrong-valid frames of a neighbour overlapping a third of the radius had
    0.18-0.23, the right ones 95 % at or below 0.14)."""
    from daemon.tracker.quality import HIDDEN_FULL, HIDDEN_NONE, Evidence, quality

    good = Evidence(1.0, 0.05, 0.1, 0.5, 70.0, 0.01, 1.0)
    assert quality(replace(good, hidden=HIDDEN_FULL)) == 1.0
    assert quality(replace(good, hidden=HIDDEN_NONE)) == 0.0
    assert 0.0 < quality(replace(good, hidden=0.5 * (HIDDEN_FULL + HIDDEN_NONE))) < 1.0


def test_values_per_point_are_carried_to_where_the_point_is_after_resampling() -> None:
    """A per-point value (the tracker's contrast per normal, the next frame's rise floor)
    follows the contour through the re-parametrisation by arc length: each resampled point
    gets the value that was where it now is, not the value of the old point of its index."""
    from daemon.tracker.descriptors import (
        carried_to_even,
        ellipse_descriptors,
        resample_descriptors,
        to_points,
    )

    q = ellipse_descriptors(200.0, 150.0, 60.0, 20.0, 30.0, 6)  # speed varies 3 : 1
    old = to_points(q, 256)
    new = to_points(resample_descriptors(q, 256), 256)

    def value(p: np.ndarray) -> np.ndarray:  # a smooth function of where on the contour
        return np.cos(np.arctan2(p[:, 1] - 150.0, p[:, 0] - 200.0))

    carried = carried_to_even(value(old), old)
    assert np.max(np.abs(carried - value(new))) < 0.03
    assert np.max(np.abs(value(old) - value(new))) > 0.1  # by index: 8 times as far off


def test_an_arc_inside_the_target_crosses_its_own_levels_but_not_the_contours() -> None:
    """A disc of dark 20 in bright 120, blurred, and a contour whose top third lies 6 px
    inside it: per-point levels taken there (the blurred rim for the outside, 57-62) give
    that arc crossings; at one level for the whole contour (the median) it has none, so its
    hidden arc is the top third and the quality refuses it."""
    from daemon.tracker.potentials import upper_median
    from daemon.tracker.quality import (
        HIDDEN_ONE_NONE,
        crossings,
        edge_profiles,
        hidden_arc,
    )

    img = np.full((200, 200), 120.0, np.float32)
    cv2.circle(img, (100, 100), 50, 20.0, -1)
    img = cv2.GaussianBlur(img, (0, 0), 2.5)
    u = np.linspace(0.0, 2.0 * np.pi, 256, endpoint=False)
    normals = np.stack([np.cos(u), np.sin(u)], 1)
    top = normals[:, 1] < -0.5  # a third of the contour, facing up (y down)
    radius = np.where(top, 44.0, 50.0)
    pts = 100.0 + radius[:, None] * normals
    inside, outside = edge_profiles(img, pts, normals)
    own = np.where(top, 0.5 * (20.0 + outside), 70.0)  # levels of its own at the top arc
    assert crossings(inside, outside, own, 100.0)[top].mean() > 0.9
    one = crossings(inside, outside, upper_median(own), 100.0)
    assert not one[top].any() and one[~top].all()
    assert hidden_arc(one) > HIDDEN_ONE_NONE
