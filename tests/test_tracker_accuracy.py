"""Tracking accuracy against simulator ground truth, acquisition, loss and bad frames."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from sample_data import PYMUST

from daemon.config import Settings
from daemon.drivers.phantom import SEQUENCES, render, sequence_length
from daemon.features import TargetStatus
from daemon.frames import Frame
from daemon.tracking import TrackingPipeline

SAMPLES = PYMUST


def angle_diff(a: float, b: float) -> float:
    return (a - b + 90.0) % 180.0 - 90.0


@pytest.mark.parametrize("sequence", list(SEQUENCES))
def test_phantom_sequence_accuracy(sequence: str) -> None:
    """Seeded on the first frame, every frame tracked within the issue's error bounds."""
    pipe = TrackingPipeline(Settings())
    dc, da, dth = [], [], []
    for i in range(sequence_length(sequence)):
        img, truths = render(sequence, i, seed=1)
        tg = next(t for t in truths if t.kind == "target")
        if i == 0:
            res = pipe.acquire_seed(img, tg.cx_px, tg.cy_px)
            assert res.target_id == 0, res.reason
        (f,) = pipe.process(Frame(img, i, 0.0), None)
        assert f.status == TargetStatus.TRACKING and f.valid, f"frame {i}: {f.reason}"
        dc.append(np.hypot(f.cx_px - tg.cx_px, f.cy_px - tg.cy_px))
        da.append(abs(f.area_px - tg.area_px) / tg.area_px)
        if tg.a_px / tg.b_px >= 1.5:
            dth.append(abs(angle_diff(f.theta_deg, tg.angle_deg)))
    assert np.median(dc) <= 1.0 and max(dc) <= 3.0, (np.median(dc), max(dc))
    assert np.median(da) <= 0.05 and max(da) <= 0.10, (np.median(da), max(da))
    if dth:
        assert np.median(dth) <= 3.0, np.median(dth)


def test_distractor_does_not_capture_the_contour() -> None:
    pipe = TrackingPipeline(Settings())
    for i in range(sequence_length("distractor")):
        img, truths = render("distractor", i, seed=1)
        tg = next(t for t in truths if t.kind == "target")
        other = next(t for t in truths if t.kind == "distractor")
        if i == 0:
            pipe.acquire_seed(img, tg.cx_px, tg.cy_px)
        (f,) = pipe.process(Frame(img, i, 0.0), None)
        assert np.hypot(f.cx_px - tg.cx_px, f.cy_px - tg.cy_px) < 3.0
        # no contour point inside the distractor
        pts = np.asarray(f.contour_px)
        t = np.deg2rad(other.angle_deg)
        dx, dy = pts[:, 0] - other.cx_px, pts[:, 1] - other.cy_px
        u = dx * np.cos(t) - dy * np.sin(t)
        v = dx * np.sin(t) + dy * np.cos(t)
        assert np.all((u / other.a_px) ** 2 + (v / other.b_px) ** 2 > 1.0)


def load_sample(name: str) -> tuple[list[np.ndarray], dict]:
    if not SAMPLES.is_dir():
        pytest.skip(f"shared sample data not found at {SAMPLES}")
    truth = json.loads((SAMPLES / name / "truth.json").read_text())
    cap = cv2.VideoCapture(str(SAMPLES / f"{name}.avi"))
    frames = []
    while True:
        ok, fr = cap.read()
        if not ok:
            break
        frames.append(np.ascontiguousarray(fr[:, :, 0]))
    cap.release()
    assert len(frames) == truth["n_frames"]
    return frames, truth


@pytest.mark.parametrize("name", ["sample01_irregular", "sample02_two_targets"])
def test_pymust_samples_accuracy(name: str) -> None:
    """Physics-simulated B-mode, non-elliptic and two targets, against the exact polygons."""
    frames, truth = load_sample(name)
    pipe = TrackingPipeline(Settings())
    first = truth["frames"][0].get("targets", [truth["frames"][0]["target"]])
    for tg in first:
        assert pipe.acquire_seed(frames[0], tg["cx"], tg["cy"]).target_id >= 0
    dc, da = [], []
    for i, img in enumerate(frames):
        out = pipe.process(Frame(img, i, 0.0), None, with_contour=False)
        truths = truth["frames"][i].get("targets", [truth["frames"][i]["target"]])
        assert len(out) == len(truths)
        for f, tg in zip(out, truths, strict=True):
            assert f.valid, f"frame {i} target {f.target_id}: {f.reason}"
            dc.append(np.hypot(f.cx_px - tg["cx"], f.cy_px - tg["cy"]))
            da.append(abs(f.area_px - tg["area_px2"]) / tg["area_px2"])
            assert f.area_mm2 == pytest.approx(f.area_px * 0.01)
    assert np.median(dc) <= 1.5 and max(dc) <= 3.0, (np.median(dc), max(dc))
    assert np.median(da) <= 0.05 and max(da) <= 0.10, (np.median(da), max(da))


def test_automatic_acquisition_finds_the_target_nearest_the_centre() -> None:
    img, truths = render("lateral", 0, seed=1)
    pipe = TrackingPipeline(Settings())
    assert pipe.auto_acquire(img) is not None
    (f,) = pipe.process(Frame(img, 0, 0.0), None)
    tg = truths[0]
    assert np.hypot(f.cx_px - tg.cx_px, f.cy_px - tg.cy_px) < 1.5


def test_nothing_plausible_is_not_acquired_and_says_why() -> None:
    pipe = TrackingPipeline(Settings())
    blank = np.zeros((480, 640), np.uint8)
    res = pipe.acquire_seed(blank, 320, 240)
    assert res.target_id < 0 and not res.valid and "not acquired" in res.reason
    noise = np.random.default_rng(3).integers(90, 110, (480, 640), dtype=np.uint8)
    assert pipe.auto_acquire(noise) is None
    assert pipe.targets == []


def test_loss_is_detected_and_the_target_reacquired() -> None:
    """The target vanishes (speckle only): status lost, invalid; it returns: re-acquired."""
    pipe = TrackingPipeline(Settings())
    img, truths = render("lateral", 0, seed=1)
    pipe.acquire_seed(img, truths[0].cx_px, truths[0].cy_px)
    pipe.process(Frame(img, 0, 0.0), None)
    rng = np.random.default_rng(5)
    speckle = img.copy()
    roi = img > 0
    fill = rng.choice(img[roi & (img > 60)], size=int(roi.sum()))
    speckle[roi] = fill
    speckle = cv2.GaussianBlur(speckle, (0, 0), 1.0)
    statuses = []
    for i in range(1, 12):
        (f,) = pipe.process(Frame(speckle, i, 0.0), None)
        statuses.append(f.status)
        if f.status == TargetStatus.LOST:
            assert not f.valid and f.reason and f.values() == (0.0,) * len(f.values())
    assert TargetStatus.LOST in statuses
    # the target comes back: re-acquired around the last centre, then tracked again
    seen = []
    for i in range(12, 16):
        (f,) = pipe.process(Frame(img, i, 0.0), None)
        seen.append(f.status)
    assert seen[-1] == TargetStatus.TRACKING and TargetStatus.ACQUIRING in seen


@pytest.mark.parametrize("shape", [(576, 720), (480, 720), (480, 640)])
def test_frames_of_any_grabber_size(shape: tuple[int, int]) -> None:
    img, truths = render("lateral", 0, seed=1)
    canvas = np.zeros(shape, np.uint8)
    h, w = min(shape[0], 480), min(shape[1], 640)
    canvas[:h, :w] = img[:h, :w]
    pipe = TrackingPipeline(Settings())
    pipe.acquire_seed(canvas, truths[0].cx_px, truths[0].cy_px)
    (f,) = pipe.process(Frame(canvas, 0, 0.0), None)
    assert f.valid and abs(f.cx_px - truths[0].cx_px) < 1.5


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((480, 640), np.float32),
        np.zeros((480, 640, 3), np.uint8),
        np.zeros((4, 4), np.uint8),
    ],
)
def test_bad_frame_is_invalid_and_tracking_goes_on(bad: np.ndarray) -> None:
    pipe = TrackingPipeline(Settings())
    img, truths = render("lateral", 0, seed=1)
    pipe.acquire_seed(img, truths[0].cx_px, truths[0].cy_px)
    (f,) = pipe.process(Frame(bad, 0, 0.0), None)
    assert not f.valid and "bad frame" in f.reason
    (g,) = pipe.process(Frame(img, 1, 0.0), None)
    assert g.valid


def test_budget_stops_the_evolution_and_is_reported() -> None:
    pipe = TrackingPipeline(Settings())
    img, truths = render("lateral", 0, seed=1)
    pipe.acquire_seed(img, truths[0].cx_px + 15, truths[0].cy_px)
    (f,) = pipe.process(Frame(img, 0, 0.0), budget_s=0.0)
    assert f.stop == "budget" and not f.valid


def test_deterministic() -> None:
    img, truths = render("tilt", 3, seed=1)
    out = []
    for _ in range(2):
        pipe = TrackingPipeline(Settings())
        pipe.acquire_seed(img, truths[0].cx_px, truths[0].cy_px)
        out.append(pipe.process(Frame(img, 0, 0.0), None))
    assert out[0] == out[1]


def test_a_contour_that_did_not_converge_is_not_published_as_valid() -> None:
    """Fail safe: the iteration cap stops the evolution, the features are marked invalid."""
    from daemon.config import settings_from_dict

    pipe = TrackingPipeline(settings_from_dict({"snake": {"max_iterations": 1}}))
    img, truths = render("lateral", 0, seed=1)
    pipe.acquire_seed(img, truths[0].cx_px, truths[0].cy_px)
    pipe.process(Frame(img, 0, 0.0), None)
    img1, _ = render("lateral", 1, seed=1)
    (f,) = pipe.process(Frame(img1, 1, 0.0), None)
    assert f.status == TargetStatus.TRACKING and f.stop == "max_iter"
    assert not f.valid and "not converged" in f.reason and f.values() == (0.0,) * 13


def test_image_area_is_found_again_at_acquisition() -> None:
    """A blank first frame (grabber warming up) must not fix the image area, nor the mm origin."""
    pipe = TrackingPipeline(Settings())
    blank = np.zeros((480, 640), np.uint8)
    assert pipe.acquire_seed(blank, 320, 240).target_id < 0
    img, truths = render("lateral", 0, seed=1)
    assert pipe.acquire_seed(img, truths[0].cx_px, truths[0].cy_px).target_id == 0
    (f,) = pipe.process(Frame(img, 0, 0.0), None)
    # mm are measured from the image area's corner (the phantom's B-mode area: 112, 48), not 0
    x0, y0 = f.cx_px - f.cx_mm / 0.1, f.cy_px - f.cy_mm / 0.1
    assert 108 < x0 < 120 and 44 < y0 < 56, (x0, y0)


def test_acquisition_from_a_polygon() -> None:
    img, truths = render("tilt", 0, seed=1)
    t = truths[0]
    u = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    th = np.deg2rad(t.angle_deg)
    # a rough polygon inside the target, 80 % of its size
    x = t.cx_px + 0.8 * (t.a_px * np.cos(u) * np.cos(th) + t.b_px * np.sin(u) * np.sin(th))
    y = t.cy_px + 0.8 * (-t.a_px * np.cos(u) * np.sin(th) + t.b_px * np.sin(u) * np.cos(th))
    pipe = TrackingPipeline(Settings())
    tid = pipe.tracker.acquire_polygon(np.column_stack([x, y]))
    (f,) = pipe.process(Frame(img, 0, 0.0), None)
    assert f.target_id == tid and f.valid
    assert np.hypot(f.cx_px - t.cx_px, f.cy_px - t.cy_px) < 1.0
    assert abs(f.area_px - t.area_px) / t.area_px < 0.06
    assert abs(angle_diff(f.theta_deg, t.angle_deg)) < 3.0


DIRECTIONS = {"up": (0, -1), "down": (0, 1), "left": (-1, 0), "right": (1, 0)}
STARTS = {"up": (304, 390), "down": (304, 130), "left": (430, 248), "right": (180, 248)}


def track_moving_disc(
    direction: str, peak_px: float, sudden: bool = False, seed: int = 1
) -> tuple[list, list, int]:
    """A disc of radius 40 px moving through still speckle (re-simulated each frame), seeded
    on the first frame: (centroid errors, area errors, lost frames) after the first."""
    from speckle_support import Disc, SpeckleScene, raised_cosine_path, step_path

    from daemon.tracker.tracker import MultiTracker
    from daemon.tracking import track_params

    d = DIRECTIONS[direction]
    if sudden:
        path = step_path((0, 0), d, peak_px, int(150 // peak_px))
    else:
        path = raised_cosine_path((0, 0), d, peak_px, 20)
    scene = SpeckleScene(Disc(*STARTS[direction], 40.0), path, seed=seed, tissue_follows=False)
    tracker = MultiTracker(track_params(Settings()))
    tracker.acquire_seed(scene.frame(0), STARTS[direction])
    dc, da, lost = [], [], 0
    for i in range(len(scene)):
        (r,) = tracker.step(scene.frame(i))
        t = scene.truth(i)
        if r.shape is None or not r.valid:
            lost += 1
            continue
        if i:
            dc.append(float(np.hypot(r.shape.cx - t.cx_px, r.shape.cy - t.cy_px)))
            da.append(abs(r.shape.area - t.area_px) / t.area_px)
    return dc, da, lost


@pytest.mark.parametrize("direction", list(DIRECTIONS))
def test_motion_up_to_8_px_a_frame_is_followed(direction: str) -> None:
    """Rest to rest at up to 8 px a frame: the prediction starts the contour on target."""
    dc, da, lost = track_moving_disc(direction, 8.0)
    assert lost == 0
    assert np.median(dc) <= 0.5 and max(dc) <= 1.5, (np.median(dc), max(dc))
    assert max(da) <= 0.06, max(da)


@pytest.mark.parametrize("direction", list(DIRECTIONS))
def test_motion_at_12_px_a_frame_is_not_lost(direction: str) -> None:
    dc, _, lost = track_moving_disc(direction, 12.0)
    assert lost == 0 and max(dc) <= 3.0, (lost, max(dc))


@pytest.mark.parametrize("direction", list(DIRECTIONS))
def test_sudden_start_and_stop_at_12_px_is_never_valid_and_wrong(direction: str) -> None:
    """From rest to 12 px a frame in one frame, and back to rest: the prediction misses by
    12 px twice; no frame is published valid more than 3 px or 15 % off."""
    dc, da, lost = track_moving_disc(direction, 12.0, sudden=True)
    assert all(c <= 3.0 and a <= 0.15 for c, a in zip(dc, da, strict=True)), (max(dc), max(da))
    assert lost <= 2, lost


def test_min_quality_decides_validity() -> None:
    """A small target (radius 14 px: its area is uncertain to about 15 %) converges with a
    middling quality; tracking.min_quality above it makes every frame not valid, saying so."""
    from speckle_support import Disc, SpeckleScene

    from daemon.config import settings_from_dict
    from daemon.tracker.tracker import MultiTracker
    from daemon.tracking import track_params

    scene = SpeckleScene(Disc(300, 240, 14.0), [(0, 0)] * 6, seed=2)
    quals = {}
    for min_q in (0.1, 0.95):
        tracker = MultiTracker(
            track_params(settings_from_dict({"tracking": {"min_quality": min_q}}))
        )
        tracker.acquire_seed(scene.frame(0), (300, 240))
        out = [tracker.step(scene.frame(i))[0] for i in range(len(scene))]
        assert all(r.stop == "converged" for r in out[1:])
        quals[min_q] = [r.quality for r in out[1:]]
        if min_q == 0.1:
            assert all(r.valid for r in out[1:])
        else:
            assert not any(r.valid for r in out[1:])
            assert all("quality" in r.reason for r in out[1:])
    assert all(0.1 < q < 0.95 for q in quals[0.1]), quals


def test_a_dark_neighbour_sliding_into_the_edge_is_never_taken_for_the_target() -> None:
    """A dark disc slides from 20 px away to 8 px into the still target's edge and back:
    the contour is held to the target or goes not valid, never valid and wrong."""
    import math

    from speckle_support import Disc, SpeckleScene

    from daemon.tracker.tracker import MultiTracker
    from daemon.tracking import track_params

    r_t, r_n, n = 36.0, 22.0, 40

    def neighbour(i: int) -> Disc:
        gap = 20.0 - 28.0 * 0.5 * (1.0 - math.cos(2.0 * math.pi * i / n))  # 20 -> -8 -> 20
        return Disc(300.0 + r_t + gap + r_n, 236.0, r_n)

    scene = SpeckleScene(Disc(300, 240, r_t), [(0, 0)] * n, seed=4, neighbour=neighbour)
    tracker = MultiTracker(track_params(Settings()))
    tracker.acquire_seed(scene.frame(0), (300, 240))
    valid_ok = 0
    for i in range(n):
        (r,) = tracker.step(scene.frame(i))
        if not r.valid:
            continue
        t = scene.truth(i)
        e = math.hypot(r.shape.cx - t.cx_px, r.shape.cy - t.cy_px)
        a = abs(r.shape.area - t.area_px) / t.area_px
        assert e <= 3.0 and a <= 0.15, (i, e, a, r.quality)
        valid_ok += 1
    assert valid_ok >= n // 2, valid_ok  # and held in most frames, not merely invalid


@pytest.mark.parametrize("source", ["phantom", "sample01_irregular"])
def test_mm_are_measured_from_the_image_areas_edge(source: str) -> None:
    """x_mm = sx (x - x0): (x0, y0) is the top-left corner of the B-mode area (its first
    pixel's outer edge, 111.5, 47.5), not the first pixel's centre nor the eroded area's; the
    pymust truth gives the centre in mm from that edge."""
    if source == "phantom":
        img, truths = render("lateral", 0, seed=1)
        seed = (truths[0].cx_px, truths[0].cy_px)
        mm_truth = None
    else:
        frames, truth = load_sample(source)
        img, t = frames[0], truth["frames"][0]["target"]
        seed = (t["cx"], t["cy"])
        mm_truth = (t["centre_mm_from_bmode_left"], t["centre_depth_mm_from_bmode_top"], t)
    pipe = TrackingPipeline(Settings())
    assert pipe.acquire_seed(img, *seed).target_id == 0
    (f,) = pipe.process(Frame(img, 0, 0.0), None)
    assert f.valid, f.reason
    assert f.cx_px - f.cx_mm / 0.1 == pytest.approx(111.5, abs=1e-6)
    assert f.cy_px - f.cy_mm / 0.1 == pytest.approx(47.5, abs=1e-6)
    if mm_truth is not None:
        x_mm, y_mm, t = mm_truth
        # the mm error is the px error scaled: no offset of its own
        assert f.cx_mm - x_mm == pytest.approx(0.1 * (f.cx_px - t["cx"]), abs=1e-3)
        assert f.cy_mm - y_mm == pytest.approx(0.1 * (f.cy_px - t["cy"]), abs=1e-3)
