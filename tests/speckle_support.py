"""Quick speckle frames of moving dark discs, with their ground truth, for the tracker tests.

One complex scatterer field is simulated once per case, with the discs' scatterers darkened
(the field moves rigidly with the target, as when the probe translates: frozen speckle, like
the pymust samples), or the target moves through still tissue (``tissue_follows`` False: the
field is re-simulated with the target's scatterers darkened where it is); each frame is a
whole-pixel crop of its log-compressed envelope, plus
a depth gain, fresh noise and a black canvas around the B-mode area. A neighbour disc may
move independently (re-simulated darkening is not needed: it is drawn on the field at each
frame's own position, so its speckle is the tissue's, darkened).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

CANVAS = (480, 640)
BMODE = (112, 48, 384, 400)  # x0, y0, width, height (as the phantom and the pymust samples)
PSF_SIGMA = (2.2, 0.9)  # lateral, axial (px)
AMPLITUDE = 0.15  # scatterer amplitude inside a target (-16.5 dB)


@dataclass(frozen=True, slots=True)
class Disc:
    cx_px: float
    cy_px: float
    r_px: float

    @property
    def area_px(self) -> float:
        return math.pi * self.r_px**2


def raised_cosine_path(
    start: tuple[float, float], direction: tuple[float, float], peak_px: float, frames: int
) -> list[tuple[int, int]]:
    """Whole-pixel offsets of a rest-to-rest move (half a raised cosine over ``frames``)
    whose peak speed is ``peak_px`` a frame, then ``frames // 4`` frames at rest."""
    dist = peak_px * 2.0 * frames / math.pi
    dx, dy = direction
    out = []
    for i in range(frames + 1 + frames // 4):
        s = 0.5 * dist * (1.0 - math.cos(math.pi * min(i, frames) / frames))
        out.append((int(round(start[0] + dx * s)), int(round(start[1] + dy * s))))
    return out


class SpeckleScene:
    """A target disc fixed in tissue; frames are crops that move the tissue by ``shifts``."""

    def __init__(
        self,
        target: Disc,
        shifts: list[tuple[int, int]],
        seed: int = 1,
        neighbour: Callable[[int], Disc | None] | None = None,
        amplitude: float = AMPLITUDE,
        tissue_follows: bool = True,
    ) -> None:
        self.shifts = shifts
        self.tissue_follows = tissue_follows
        self.target = target
        self.neighbour = neighbour
        self.amplitude = amplitude
        rng = np.random.default_rng(seed)
        x0, y0, w, h = BMODE
        sx = [s[0] for s in shifts]
        sy = [s[1] for s in shifts]
        pad = 12
        # canvas (X, Y) shows field (X - shift_x + ox, Y - shift_y + oy)
        self.ox, self.oy = pad + max(sx), pad + max(sy)
        fw = w + x0 + 2 * pad + max(sx) - min(sx)
        fh = h + y0 + 2 * pad + max(sy) - min(sy)
        self.scat = rng.standard_normal((fh, fw, 2), dtype=np.float32) * np.float32(0.7071)
        self.rng = rng
        kx = cv2.getGaussianKernel(2 * math.ceil(3 * PSF_SIGMA[0]) + 1, PSF_SIGMA[0], cv2.CV_32F)
        ky = cv2.getGaussianKernel(2 * math.ceil(3 * PSF_SIGMA[1]) + 1, PSF_SIGMA[1], cv2.CV_32F)
        self.k = (kx, ky)
        fixed = Disc(target.cx_px + self.ox, target.cy_px + self.oy, target.r_px)
        moving = neighbour is not None or not tissue_follows
        self._static = None if moving else self._log(self._darkened([fixed]))

    def _coverage(self, d: Disc, shape: tuple[int, int]) -> np.ndarray:
        ys, xs = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float32)
        dist = np.hypot(xs - d.cx_px, ys - d.cy_px)
        return np.clip(d.r_px - dist + 0.5, 0.0, 1.0)

    def _darkened(self, discs: list[Disc]) -> np.ndarray:
        amp = np.ones(self.scat.shape[:2], np.float32)
        for d in discs:
            amp *= 1.0 - (1.0 - self.amplitude) * self._coverage(d, amp.shape)
        return self.scat * amp[..., None]

    def _log(self, scat: np.ndarray) -> np.ndarray:
        f = cv2.sepFilter2D(scat, cv2.CV_32F, self.k[0], self.k[1], borderType=cv2.BORDER_REFLECT)
        env = cv2.magnitude(f[..., 0], f[..., 1])
        per = 20.0 * 255.0 / 45.0
        logs = np.log10(np.maximum(env, 1e-12)) * per
        return logs + (112.0 - per * np.log10(np.median(env)))

    def _crop_shift(self, i: int) -> tuple[int, int]:
        return self.shifts[i] if self.tissue_follows else (0, 0)

    def _field_disc(self, d: Disc, i: int) -> Disc:
        """A disc given in canvas coordinates of frame i, in field coordinates."""
        s = self._crop_shift(i)
        return Disc(d.cx_px - s[0] + self.ox, d.cy_px - s[1] + self.oy, d.r_px)

    def __len__(self) -> int:
        return len(self.shifts)

    def truth(self, i: int) -> Disc:
        """The target in canvas coordinates in frame i."""
        s = self.shifts[i]
        return Disc(self.target.cx_px + s[0], self.target.cy_px + s[1], self.target.r_px)

    def frame(self, i: int) -> np.ndarray:
        if self._static is not None:
            log = self._static
        else:
            discs = [self._field_disc(self.truth(i), i)]
            nb = self.neighbour(i) if self.neighbour else None
            if nb is not None:
                discs.append(self._field_disc(nb, i))
            log = self._log(self._darkened(discs))
        x0, y0, w, h = BMODE
        sx, sy = self._crop_shift(i)
        fx, fy = x0 - sx + self.ox, y0 - sy + self.oy
        img = log[fy : fy + h, fx : fx + w].copy()
        depth_mm = np.arange(h, dtype=np.float32) * 0.1
        gain_db = -0.12 * depth_mm + 2.5 * np.exp(-0.5 * ((depth_mm - 20.0) / 9.0) ** 2)
        img += (gain_db * 255.0 / 45.0)[:, None]
        img += self.rng.standard_normal(img.shape, dtype=np.float32) * 1.5 + 0.5
        canvas = np.zeros(CANVAS, np.uint8)
        canvas[y0 : y0 + h, x0 : x0 + w] = np.clip(img, 0, 255).astype(np.uint8)
        return canvas


def step_path(
    start: tuple[float, float], direction: tuple[float, float], speed_px: float, frames: int
) -> list[tuple[int, int]]:
    """Whole-pixel offsets of a sudden move: at rest, then ``speed_px`` a frame from the
    second frame on for ``frames`` frames, then at rest again (a sudden stop)."""
    dx, dy = direction
    out = [(int(round(start[0])), int(round(start[1])))] * 2
    for i in range(1, frames + 1):
        s = speed_px * i
        out.append((int(round(start[0] + dx * s)), int(round(start[1] + dy * s))))
    return out + [out[-1]] * 4
