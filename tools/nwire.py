"""N-wire calibration analysis: wire cross-sections in a B-mode picture -> pixel spacing.

The method of the thesis (section 4.1): find the bright wire cross-sections, order them so
consecutive distances are minimal, take consecutive distances, drop those incompatible with the
pattern, average; the pixel spacing is ``s = d / P`` (5.1) for a real spacing ``d`` and a mean
pixel distance ``P``, with uncertainty ``sqrt(sd^2 / P^2 + d^2 sP^2 / P^4)`` (5.2), ``sd`` the
machining tolerance of the phantom.

Steps of one frame (:func:`analyse_frame`):

1. the scanner's image area (the B-mode region on the black canvas; overlays outside it are
   ignored), found automatically, or a given polygon;
2. bright dots: a light Gaussian filter minus the local background (over the area only), a
   robust threshold (median + k MAD of the image area), connected regions around each seed at
   a level relative to its peak, intensity-weighted centroids; blobs rejected by size, shape
   and contact with the area's border;
3. the pattern's line: the straight line through the most dots within the pattern's direction
   (a horizontal row, a vertical column or a diagonal); dots off it are rejected;
4. order along a minimal open path, consecutive distances; extra reflections on the line are
   the dots off the wires' lattice (one pitch); distances spanning a missing wire ("gap")
   and robust outliers (median / MAD) are rejected;
5. per-axis mean pixel distance and its standard error.

:func:`combine` averages frames, checks they agree within their uncertainty and applies 5.1 and
5.2. Pure numpy / OpenCV: no files, no configuration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from daemon.errors import CalibrationError

Pattern = Literal["horizontal", "vertical", "diagonal"]
PATTERNS: tuple[Pattern, ...] = ("horizontal", "vertical", "diagonal")

#: real spacing of consecutive wires per pattern: (along x, along y) in mm; None: not measured
DEFAULT_SPACING_MM: dict[str, tuple[float | None, float | None]] = {
    "horizontal": (15.0, None),
    "vertical": (None, 10.0),
    "diagonal": (7.5, 5.0),
}
DEFAULT_TOLERANCE_MM = 0.1

#: dot statuses that count as rejected, with what they mean (for reports)
REJECT_REASONS: dict[str, str] = {
    "large": "too large",
    "shape": "not dot-shaped (elongated or not convex)",
    "edge": "cut by the image area's border",
    "off_line": "off the pattern's line",
    "extra": "off the wire lattice (extra reflection)",
    "isolated": "no neighbour at one spacing",
}


@dataclass(frozen=True)
class DetectionParams:
    """Knobs of the dot detector; the defaults suit 0.05-0.5 mm/px pictures of 640x480."""

    smooth_sigma_px: float = 0.7
    background_sigma_px: float = 12.0
    seed_mads: float = 8.0  # seed threshold: median + seed_mads * MAD of the image area
    low_mads: float = 3.0  # region level never below median + low_mads * MAD
    region_fraction: float = 0.35  # region level relative to the dot's own peak
    seed_fraction_of_max: float = 0.2  # seeds also need this fraction of the brightest dot
    min_area_px: int = 3
    max_area_px: int = 1500
    max_elongation: float = 5.0
    min_solidity: float = 0.7  # pixels / pixels of the convex hull (letters are not convex)
    area_margin_px: int = 4
    line_direction_tol_deg: float = 20.0
    centroid_floor_px: float = 0.3  # floor of the per-distance scatter, for the uncertainty
    outlier_mads: float = 3.5
    outlier_floor: float = 0.015  # relative floor of the MAD scale of distances


@dataclass
class Dot:
    """One bright blob. ``status``: used, or a key of REJECT_REASONS, or 'candidate'."""

    x_px: float
    y_px: float
    area_px: int
    peak: float
    elongation: float
    status: str = "candidate"
    order: int | None = None  # position along the ordered chain of pattern dots


@dataclass
class Step:
    """A distance between consecutive pattern dots (indices into ``FrameAnalysis.dots``)."""

    a: int
    b: int
    dx_px: float
    dy_px: float
    status: str = "used"  # used | outlier | gap

    @property
    def length_px(self) -> float:
        return math.hypot(self.dx_px, self.dy_px)


@dataclass(frozen=True)
class AxisEstimate:
    """Mean pixel distance of one axis in one frame and its standard error."""

    mean_px: float
    sigma_px: float
    n: int


@dataclass
class FrameAnalysis:
    """Everything measured in one frame; ``problem`` says why it cannot be used."""

    label: str
    pattern: Pattern
    shape: tuple[int, int]
    area_polygon: np.ndarray | None  # (k, 2) int outline of the image area searched
    area_found: bool
    dots: list[Dot] = field(default_factory=list)
    steps: list[Step] = field(default_factory=list)
    noise_specks: int = 0
    pitch_px: float | None = None
    x: AxisEstimate | None = None
    y: AxisEstimate | None = None
    problem: str | None = None

    @property
    def dots_used(self) -> int:
        return sum(d.status == "used" for d in self.dots)

    @property
    def dots_rejected(self) -> int:
        return sum(d.status in REJECT_REASONS for d in self.dots)

    @property
    def distances_used(self) -> int:
        return sum(s.status == "used" for s in self.steps)

    @property
    def distances_rejected(self) -> int:
        return sum(s.status != "used" for s in self.steps)

    def rejected_by_reason(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for d in self.dots:
            if d.status in REJECT_REASONS:
                out[d.status] = out.get(d.status, 0) + 1
        return out


# --------------------------------------------------------------------------- image checks
def to_gray(image: np.ndarray, label: str) -> np.ndarray:
    """The picture as uint8 gray (BGR, BGRA and 16-bit pictures are converted)."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        img = cv2.cvtColor(img, code)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim != 2 or min(img.shape) < 16:
        raise CalibrationError(f"{label}: not a gray or colour picture (shape {img.shape})")
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        return (img >> 8).astype(np.uint8) if img.max() > 255 else img.astype(np.uint8)
    if np.issubdtype(img.dtype, np.floating) and np.isfinite(img).all():
        top = float(img.max())
        scale = 255.0 if top <= 1.0 else 1.0
        return np.clip(img * scale, 0, 255).astype(np.uint8)
    raise CalibrationError(f"{label}: unsupported pixel type {img.dtype}")


def check_signal(gray: np.ndarray, label: str) -> None:
    """Refuse black and blank (uniform) pictures with a clear line."""
    top = int(gray.max())
    if top < 16:
        raise CalibrationError(f"{label}: picture is black (brightest pixel {top} of 255)")
    lo, hi = np.percentile(gray, [1, 99.9])
    if hi - lo < 4 or float(gray.std()) < 1.0:
        raise CalibrationError(
            f"{label}: picture is blank (uniform gray about {int(np.median(gray))}, no echoes)"
        )


# --------------------------------------------------------------------------- image area
def find_image_area(
    gray: np.ndarray, margin_px: int, polygon: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Mask (uint8 0/1) of the scanner's image area, its outline, and whether it was found.

    Given a polygon, that is the area. Otherwise the B-mode region is the largest region
    brighter than the black canvas, after a closing of the speckle's dark holes and an opening
    that removes text, ticks and bars; its convex hull, eroded by ``margin_px``. When no such
    region stands out (a picture that is all image), the whole frame is searched.
    """
    h, w = gray.shape
    found = True
    if polygon is None:
        g = gray.astype(np.float32)
        lo, mid = np.percentile(cv2.GaussianBlur(g, (0, 0), 3.0), [1, 50])
        hull = None
        if mid - lo >= 3:
            # light blur, threshold, close the speckle's dark holes (not the gaps to the
            # overlays), open away text, ticks and bars
            mask = (cv2.GaussianBlur(g, (0, 0), 1.0) > lo + 0.4 * (mid - lo)).astype(np.uint8)
            ellipse = cv2.MORPH_ELLIPSE
            mask = cv2.morphologyEx(
                mask, cv2.MORPH_CLOSE, cv2.getStructuringElement(ellipse, (5, 5))
            )
            mask = cv2.morphologyEx(
                mask, cv2.MORPH_OPEN, cv2.getStructuringElement(ellipse, (15, 15))
            )
            n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
            if n > 1:
                big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
                if stats[big, cv2.CC_STAT_AREA] >= 0.2 * h * w:
                    pts = cv2.findNonZero((lab == big).astype(np.uint8))
                    hull = cv2.convexHull(pts).reshape(-1, 2)
        if hull is None:
            found = False
            hull = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
            margin_px = 0
        polygon = hull
    poly = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    if len(poly) < 3:
        raise CalibrationError(f"image area polygon needs at least 3 vertices, got {len(poly)}")
    outline = np.round(poly).astype(np.int32)
    area = np.zeros((h, w), np.uint8)
    cv2.fillPoly(area, [outline], 1)
    if margin_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1, 2 * margin_px + 1))
        area = cv2.erode(area, k)
    return area, outline, found


# --------------------------------------------------------------------------- dots
def enhance(gray: np.ndarray, area: np.ndarray, p: DetectionParams) -> np.ndarray:
    """Smoothed picture minus its local background, inside the area (0 outside).

    The background is a normalised convolution over the area only, so the black canvas does
    not make the area's border look bright.
    """
    g = gray.astype(np.float32)
    if p.smooth_sigma_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), p.smooth_sigma_px)
    m = area.astype(np.float32)
    num = cv2.GaussianBlur(g * m, (0, 0), p.background_sigma_px)
    den = cv2.GaussianBlur(m, (0, 0), p.background_sigma_px)
    bg = num / np.maximum(den, 1e-3)
    return (g - bg) * m


def detect_dots(
    gray: np.ndarray, area: np.ndarray, p: DetectionParams = DetectionParams()
) -> tuple[list[Dot], int]:
    """Bright blobs in the area: (dots with status candidate/large/shape/edge, noise specks)."""
    enh = enhance(gray, area, p)
    inside = enh[area > 0]
    if inside.size == 0:
        return [], 0
    med = float(np.median(inside))
    mad = 1.4826 * float(np.median(np.abs(inside - med))) + 1e-6
    top = float(inside.max())
    seed_thr = max(med + p.seed_mads * mad, med + p.seed_fraction_of_max * (top - med))
    low_thr = med + p.low_mads * mad
    seeds = ((enh > seed_thr) & (area > 0)).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(seeds, connectivity=8)
    h, w = gray.shape
    outside = (area == 0).astype(np.uint8)
    dots: list[Dot] = []
    noise = 0
    claimed: set[tuple[int, int]] = set()
    for i in range(1, n):
        x, y, bw, bh, _ = stats[i]
        sub = enh[y : y + bh, x : x + bw]
        py, px = np.unravel_index(np.argmax(np.where(lab[y : y + bh, x : x + bw] == i, sub, -1e9)),
                                  sub.shape)
        py, px = int(py + y), int(px + x)
        peak = float(enh[py, px])
        level = max(low_thr, med + p.region_fraction * (peak - med))
        pad = 10
        x0, y0 = max(0, x - pad - bw), max(0, y - pad - bh)
        x1, y1 = min(w, x + 2 * bw + pad), min(h, y + 2 * bh + pad)
        local = ((enh[y0:y1, x0:x1] > level) & (area[y0:y1, x0:x1] > 0)).astype(np.uint8)
        _, llab = cv2.connectedComponents(local, connectivity=8)
        region = llab == llab[py - y0, px - x0]
        ys, xs = np.nonzero(region)
        # a region holding a brighter seed's peak belongs to that seed
        rpk = int(np.argmax(enh[y0:y1, x0:x1][ys, xs]))
        key = (int(ys[rpk]) + y0, int(xs[rpk]) + x0)
        if key in claimed:
            continue
        claimed.add(key)
        area_px = int(region.sum())
        if area_px < p.min_area_px:
            noise += 1
            continue
        wts = enh[y0:y1, x0:x1][ys, xs] - level
        wts = np.maximum(wts, 0) + 1e-6
        cx = float((xs * wts).sum() / wts.sum()) + x0
        cy = float((ys * wts).sum() / wts.sum()) + y0
        elong = _elongation(xs, ys)
        solidity = _solidity(xs, ys)
        status = "candidate"
        touches_box = ys.min() == 0 or xs.min() == 0 or ys.max() == y1 - y0 - 1 or (
            xs.max() == x1 - x0 - 1
        )
        if area_px > p.max_area_px or touches_box:
            status = "large"
        elif elong > p.max_elongation or solidity < p.min_solidity:
            status = "shape"
        else:
            ring = cv2.dilate(region.astype(np.uint8), np.ones((5, 5), np.uint8))
            if (ring & outside[y0:y1, x0:x1]).any():
                status = "edge"
        dots.append(Dot(cx, cy, area_px, peak - med, elong, status))
    return dots, noise


def _solidity(xs: np.ndarray, ys: np.ndarray) -> float:
    """Share of the region's convex hull (in pixels) that the region fills."""
    if len(xs) < 3:
        return 1.0
    pts = np.stack([xs, ys], axis=1).astype(np.int32)
    hull = cv2.convexHull(pts)
    canvas = np.zeros((int(ys.max()) + 1, int(xs.max()) + 1), np.uint8)
    cv2.fillConvexPoly(canvas, hull, 1)
    return len(xs) / max(int(canvas.sum()), len(xs))


def _elongation(xs: np.ndarray, ys: np.ndarray) -> float:
    if len(xs) < 3:
        return 1.0
    cov = np.cov(np.stack([xs, ys]).astype(float)) + np.eye(2) / 12.0
    ev = np.linalg.eigvalsh(cov)
    return float(math.sqrt(ev[1] / max(ev[0], 1e-9)))


# --------------------------------------------------------------------------- geometry
def direction_ok(angle_deg: np.ndarray | float, pattern: Pattern, tol_deg: float) -> np.ndarray:
    """Whether a line direction (degrees, any sign) fits the pattern."""
    a = np.mod(np.asarray(angle_deg, float), 180.0)
    off_x = np.minimum(a, 180.0 - a)  # angle to the x axis, 0..90
    if pattern == "horizontal":
        return off_x <= tol_deg
    if pattern == "vertical":
        return off_x >= 90.0 - tol_deg
    return (off_x >= tol_deg * 0.6) & (off_x <= 90.0 - tol_deg * 0.6)


def fit_pattern_line(
    pts: np.ndarray, weights: np.ndarray, pattern: Pattern, tol_px: float, dir_tol_deg: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The line through most points within ``tol_px`` whose direction fits the pattern.

    Every pair of points proposes a line (RANSAC without sampling: there are few dots); the
    most inliers win, ties go to the brighter set; then a total-least-squares refit. Returns
    (inlier mask, point on line, unit direction) or None.
    """
    n = len(pts)
    if n < 2:
        return None
    i, j = np.triu_indices(n, 1)
    d = pts[j] - pts[i]
    ln = np.hypot(d[:, 0], d[:, 1])
    ok = (ln > 0) & direction_ok(np.degrees(np.arctan2(d[:, 1], d[:, 0])), pattern, dir_tol_deg)
    if not ok.any():
        return None
    i, d, ln = i[ok], d[ok], ln[ok]
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / ln[:, None]
    wn = weights / (weights.max() + 1e-9)
    best, best_score, inliers = 0, -1.0, np.zeros(n, bool)
    for lo in range(0, len(i), 2048):  # in chunks: many blobs must not cost much memory
        sl = slice(lo, lo + 2048)
        rel = pts[None, :, :] - pts[i[sl]][:, None, :]
        inl = np.abs(np.einsum("mnk,mk->mn", rel, normal[sl])) < tol_px
        score = inl.sum(axis=1) + 1e-3 * (inl * wn[None, :]).sum(axis=1)
        m = int(np.argmax(score))
        if score[m] > best_score:
            best, best_score, inliers = lo + m, float(score[m]), inl[m]
    c, u = pts[i[best]], d[best] / ln[best]
    for _ in range(3):
        if inliers.sum() < 2:
            break
        c_new = pts[inliers].mean(axis=0)
        _, _, vt = np.linalg.svd(pts[inliers] - c_new)
        u_new = vt[0]
        if not direction_ok(math.degrees(math.atan2(u_new[1], u_new[0])), pattern, dir_tol_deg):
            break
        c, u = c_new, u_new
        new = np.abs((pts - c) @ np.array([-u[1], u[0]])) < tol_px
        if (new == inliers).all():
            break
        inliers = new
    return inliers, c, u


def order_min_path(pts: np.ndarray) -> list[int]:
    """Indices ordering the points along a short open path (nearest neighbour from every start,
    improved by 2-opt): consecutive distances as small as the points allow."""
    n = len(pts)
    if n <= 2:
        return list(range(n))
    D = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
    starts = range(n) if n <= 40 else [int(np.argmin(pts[:, 0] + pts[:, 1]))]
    best: list[int] | None = None
    best_len = math.inf
    for s in starts:
        path = [s]
        free = set(range(n)) - {s}
        while free:
            last = path[-1]
            nxt = min(free, key=lambda k, last=last: D[last, k])
            path.append(nxt)
            free.remove(nxt)
        path = _two_opt(path, D)
        length = float(sum(D[path[k], path[k + 1]] for k in range(n - 1)))
        if length < best_len - 1e-9:
            best, best_len = path, length
    assert best is not None
    return best


def _two_opt(path: list[int], D: np.ndarray) -> list[int]:
    n = len(path)
    improved = True
    while improved:
        improved = False
        for i in range(n - 1):
            for j in range(i + 1, n):
                a = path[i - 1] if i > 0 else None
                b, c = path[i], path[j]
                e = path[j + 1] if j + 1 < n else None
                old = (D[a, b] if a is not None else 0.0) + (D[c, e] if e is not None else 0.0)
                new = (D[a, c] if a is not None else 0.0) + (D[b, e] if e is not None else 0.0)
                if new < old - 1e-9:
                    path[i : j + 1] = path[i : j + 1][::-1]
                    improved = True
    return path


def lattice_fit(
    t: np.ndarray,
    weights: np.ndarray,
    min_pitch_px: float,
    abs_tol_px: float = 2.5,
    rel_tol: float = 0.12,
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Which positions ``t`` along the line sit on one lattice ``t0 + k * pitch`` (the wires),
    and which do not (extra reflections on the line).

    Distances between near neighbours propose pitches and every point is an anchor; a lattice
    scores its occupied sites minus half its empty sites between the first and last occupied
    one (so a half pitch, which fits every wire but leaves every other site empty, loses to the
    true one, and a double pitch, which fits only every other wire, too), ties going to the
    brighter points. The winner is refitted by least squares. Two points on one site keep the
    closer. Returns (inlier mask, site numbers k, pitch) or None with fewer than two points.
    """
    n = len(t)
    if n < 2:
        return None
    ts = np.sort(t)
    # pitches proposed by neighbours up to three apart (a wire's neighbour wire is among them
    # unless two extra reflections sit between)
    cands = np.unique(np.round(np.concatenate([ts[lag:] - ts[:-lag] for lag in (1, 2, 3)
                                               if lag < n]), 3))
    cands = cands[cands >= min_pitch_px]
    if cands.size == 0:
        return None
    wn = weights / (weights.max() + 1e-9)
    rel = t[None, :] - t[:, None]  # anchor x point
    best: tuple[tuple[float, float], float, int] | None = None
    for pitch in cands:
        tol = max(abs_tol_px, rel_tol * pitch)
        r = rel / pitch
        k = np.round(r)
        inl = np.abs(r - k) * pitch < tol
        for a in range(n):
            sites = np.unique(k[a, inl[a]])
            empty = float(sites.max() - sites.min() + 1 - len(sites))
            key = (len(sites) - 0.5 * empty, float(wn[inl[a]].sum()))
            if best is None or key > best[0]:
                best = (key, float(pitch), a)
    assert best is not None
    _, p, a = best
    tol = max(abs_tol_px, rel_tol * p)
    t0 = float(t[a])
    for _ in range(3):
        k = np.round((t - t0) / p)
        inl = np.abs(t - t0 - k * p) < tol
        if inl.sum() >= 2 and np.ptp(k[inl]) > 0:
            p, t0 = (float(v) for v in np.polyfit(k[inl], t[inl], 1))
    k = np.round((t - t0) / p)
    res = np.abs(t - t0 - k * p)
    inl = res < tol
    for site in np.unique(k[inl]):
        same = np.nonzero(inl & (k == site))[0]
        if len(same) > 1:
            keep = same[np.argmin(res[same])]
            inl[same[same != keep]] = False
    return inl, k.astype(int), abs(p)


# --------------------------------------------------------------------------- one frame
def analyse_frame(
    image: np.ndarray,
    pattern: Pattern,
    label: str = "frame",
    params: DetectionParams = DetectionParams(),
    area_polygon: np.ndarray | None = None,
) -> FrameAnalysis:
    """Measure one picture. Raises CalibrationError for black/blank pictures; a picture
    without a usable pattern comes back with ``problem`` set (so a report can still show it)."""
    if pattern not in PATTERNS:
        raise CalibrationError(f"unknown pattern {pattern!r} (use one of {', '.join(PATTERNS)})")
    gray = to_gray(image, label)
    check_signal(gray, label)
    area, outline, found = find_image_area(gray, params.area_margin_px, area_polygon)
    if not found and float(np.median(gray)) < 8:
        fa = FrameAnalysis(label, pattern, gray.shape, outline, found)
        fa.problem = (
            "no B-mode image area: the picture is black apart from a few bright marks "
            "(no signal, frozen, or water without echoes: give the area with --area "
            "X0,Y0,X1,Y1 or roi.polygon)"
        )
        return fa
    dots, noise = detect_dots(gray, area, params)
    fa = FrameAnalysis(label, pattern, gray.shape, outline, found, dots, noise_specks=noise)
    cand = [k for k, d in enumerate(dots) if d.status == "candidate"]
    what = f"no recognisable {pattern} N-wire pattern"
    if len(cand) < 3:
        rej = fa.rejected_by_reason()
        why = ", ".join(f"{v} {REJECT_REASONS[k]}" for k, v in sorted(rej.items()))
        fa.problem = f"{what}: {len(cand)} wire-like bright dot(s) in the image area" + (
            f" ({sum(rej.values())} other blob(s): {why})" if rej else ""
        )
        return fa
    pts = np.array([[dots[k].x_px, dots[k].y_px] for k in cand])
    peaks = np.array([dots[k].peak for k in cand])
    sizes = np.sqrt(np.array([dots[k].area_px for k in cand], float))
    tol_px = max(3.0, 0.8 * float(np.median(sizes)))
    fit = fit_pattern_line(pts, peaks, pattern, tol_px, params.line_direction_tol_deg)
    if fit is None or fit[0].sum() < 3:
        most = 0 if fit is None else int(fit[0].sum())
        fa.problem = f"{what}: {len(cand)} bright dots, at most {most} on a {pattern} line"
        return fa
    inl, c, u = fit
    for k, on in zip(cand, inl, strict=True):
        if not on:
            dots[k].status = "off_line"
    line_idx = [k for k, on in zip(cand, inl, strict=True) if on]
    line_pts = pts[inl]
    order = [line_idx[k] for k in order_min_path(line_pts)]
    P = np.array([[dots[k].x_px, dots[k].y_px] for k in order])
    t = (P - c) @ u
    lat = lattice_fit(t, np.array([dots[k].peak for k in order]), min_pitch_px=2.5 * tol_px)
    if lat is None:
        fa.problem = f"{what}: {len(order)} dots on a line but none at a wire spacing apart"
        return fa
    on_lat, sites, pitch = lat
    for k, ok in zip(order, on_lat, strict=True):
        if not ok:
            dots[k].status = "extra"
    chain = [(k, s) for k, s, ok in zip(order, sites, on_lat, strict=True) if ok]
    for pos, (k, _) in enumerate(chain):
        dots[k].order = pos
    steps: list[Step] = []
    for (ka, sa), (kb, sb) in zip(chain, chain[1:], strict=False):
        st = Step(ka, kb, dots[kb].x_px - dots[ka].x_px, dots[kb].y_px - dots[ka].y_px)
        if abs(sb - sa) != 1:
            st.status = "gap"
        steps.append(st)
    _reject_outliers([s for s in steps if s.status == "used"], params)
    fa.steps, fa.pitch_px = steps, pitch
    used_dots = {k for s in steps if s.status == "used" for k in (s.a, s.b)}
    for k, _ in chain:
        dots[k].status = "used" if k in used_dots else "isolated"
    used = [s for s in steps if s.status == "used"]
    if not used:
        fa.problem = f"{what}: {len(chain)} dots on a line but no two at a consistent spacing"
        return fa
    fx, fy = DEFAULT_SPACING_MM[pattern]
    floor = params.centroid_floor_px
    if pattern == "diagonal":
        fa.x = _estimate([abs(s.dx_px) for s in used], floor)
        fa.y = _estimate([abs(s.dy_px) for s in used], floor)
    elif fx is not None:
        fa.x = _estimate([s.length_px for s in used], floor)
    else:
        fa.y = _estimate([s.length_px for s in used], floor)
    return fa


def _reject_outliers(steps: list[Step], p: DetectionParams) -> None:
    """Median / MAD rejection of distance lengths (scale floored, so near-identical distances
    are not thrown away for differing by a hundredth of a pixel)."""
    if len(steps) < 3:
        return
    ln = np.array([s.length_px for s in steps])
    med = float(np.median(ln))
    scale = max(1.4826 * float(np.median(np.abs(ln - med))), p.outlier_floor * med)
    for s, v in zip(steps, ln, strict=True):
        if abs(v - med) > p.outlier_mads * scale:
            s.status = "outlier"


def _estimate(values: list[float], floor_px: float) -> AxisEstimate:
    v = np.asarray(values, float)
    sd = float(v.std(ddof=1)) if len(v) > 1 else 0.0
    return AxisEstimate(float(v.mean()), max(sd, floor_px) / math.sqrt(len(v)), len(v))


# --------------------------------------------------------------------------- frames -> result
def spacing_with_uncertainty(
    d_mm: float, sd_mm: float, p_px: float, sp_px: float
) -> tuple[float, float]:
    """Pixel spacing s = d / P (thesis 5.1) and its uncertainty (5.2)."""
    s = d_mm / p_px
    sigma = math.sqrt(sd_mm**2 / p_px**2 + d_mm**2 * sp_px**2 / p_px**4)
    return s, sigma


@dataclass(frozen=True)
class AxisResult:
    """Calibration of one axis: mm per px with uncertainty, and what it came from."""

    mm_per_px: float
    sigma: float
    mean_px: float
    sigma_px: float
    spacing_mm: float
    distances: int

    @property
    def relative_sigma(self) -> float:
        return self.sigma / self.mm_per_px


@dataclass
class Calibration:
    pattern: Pattern
    spacing_mm: tuple[float | None, float | None]
    tolerance_mm: float
    x: AxisResult | None
    y: AxisResult | None
    frames: list[FrameAnalysis]

    @property
    def dots_used(self) -> int:
        return sum(f.dots_used for f in self.frames)

    @property
    def dots_rejected(self) -> int:
        return sum(f.dots_rejected for f in self.frames)

    @property
    def distances_used(self) -> int:
        return sum(f.distances_used for f in self.frames)

    @property
    def distances_rejected(self) -> int:
        return sum(f.distances_rejected for f in self.frames)

    @property
    def min_dots_per_frame(self) -> int:
        return min((f.dots_used for f in self.frames), default=0)


def combine(
    frames: list[FrameAnalysis],
    spacing_mm: tuple[float | None, float | None],
    tolerance_mm: float = DEFAULT_TOLERANCE_MM,
    consistency_sigmas: float = 4.0,
) -> Calibration:
    """Average the frames' pixel distances and turn them into mm/px with uncertainty.

    Frames of one static phantom share their speckle and their wires, so averaging them does
    not make the centroid error independent: the statistical uncertainty kept is the frames'
    root-mean-square one, not divided by the square root of their number. A frame whose mean
    distance differs from the other frames' by more than ``consistency_sigmas`` combined
    uncertainties makes the set inconsistent (CalibrationError).
    """
    if not frames:
        raise CalibrationError("no frames to calibrate from")
    for f in frames:
        if f.problem:
            raise CalibrationError(f"{f.label}: {f.problem}")
    pattern = frames[0].pattern
    results: list[AxisResult | None] = []
    for axis, d_mm in (("x", spacing_mm[0]), ("y", spacing_mm[1])):
        if d_mm is None:
            results.append(None)
            continue
        est = [getattr(f, axis) for f in frames]
        if any(e is None for e in est):
            raise CalibrationError(f"the {pattern} pattern measured no {axis} distances")
        n = np.array([e.n for e in est], float)
        m = np.array([e.mean_px for e in est])
        sg = np.array([e.sigma_px for e in est])
        mean = float((n * m).sum() / n.sum())
        sigma = float(np.sqrt((sg**2).mean()))
        _check_consistent(frames, axis, n, m, sg, consistency_sigmas)
        s, s_sigma = spacing_with_uncertainty(d_mm, tolerance_mm, mean, sigma)
        results.append(AxisResult(s, s_sigma, mean, sigma, d_mm, int(n.sum())))
    return Calibration(pattern, spacing_mm, tolerance_mm, results[0], results[1], frames)


def _check_consistent(
    frames: list[FrameAnalysis],
    axis: str,
    n: np.ndarray,
    m: np.ndarray,
    sg: np.ndarray,
    k_sigma: float,
) -> None:
    if len(frames) < 2:
        return
    worst = (0.0, 0, 0.0, 0.0)
    for i in range(len(frames)):
        others = np.arange(len(frames)) != i
        m_o = float((n[others] * m[others]).sum() / n[others].sum())
        s_o = float(np.sqrt((sg[others] ** 2).mean()))
        z = abs(m[i] - m_o) / math.hypot(sg[i], s_o)
        if z > worst[0]:
            worst = (z, i, m_o, s_o)
    z, i, m_o, s_o = worst
    if z > k_sigma:
        raise CalibrationError(
            f"inconsistent frames: {frames[i].label} gives {m[i]:.2f} ± {sg[i]:.2f} px per wire "
            f"spacing along {axis}, the other frames {m_o:.2f} ± {s_o:.2f} px "
            f"({z:.0f} sigma apart); use frames of one depth setting and probe position"
        )
