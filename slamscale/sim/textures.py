"""A procedural textured poster (like the paper's A3 colour poster), resolution independent, seeded.

The poster is a *vector* picture in millimetres (A3 = 420 x 297 mm by default): a smooth multi-scale luminance
background, four layers of sharp-edged grey blobs (ellipses and rotated rectangles, radii from 70 mm down to
0.4 mm, drawn big to small like a dead-leaves chart), and text-like blocks of short dark strokes. Because it is
vector, it can be rasterised at any sampling: a fixed raster could not hold the detail a phone camera resolves at
close focus (the N900 samples ~37 px/mm at 70 mm: an A3 raster at that density would be 15 500 x 11 000 px).
Luminance only (grey levels in [0, 1]); colour is irrelevant to a contrast focus measure on the luma channel.

``render_region`` rasterises a rectangle of the poster (anti-aliased polygons on an 8-bit canvas, returned as
float32); ``image`` is a whole-poster float32 raster at a chosen ``px_per_mm`` (cached per texture).
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from slamscale.validate import positive_float
from slamscale.errors import InvalidInputError

__all__ = ["PosterTexture", "poster_texture", "A3_SIZE_MM"]

A3_SIZE_MM = (420.0, 297.0)
_SHIFT = 4  # cv2 fixed-point fraction bits for polygon vertices
_LEVELS = np.linspace(0.06, 0.94, 16)
_OUTSIDE_LEVEL = 0.5  # grey wall around the poster


def _ellipses(rng, n, r_lo, r_hi, width_mm, height_mm, n_vertices):
    """(n, k, 2) polygon vertices (mm) of random ellipses with log-uniform radii."""
    r = np.exp(rng.uniform(math.log(r_lo), math.log(r_hi), n))
    aspect = rng.uniform(0.35, 1.0, n)
    theta = rng.uniform(0, math.pi, n)
    cx = rng.uniform(-0.05 * width_mm, 1.05 * width_mm, n)
    cy = rng.uniform(-0.05 * height_mm, 1.05 * height_mm, n)
    t = np.linspace(0, 2 * math.pi, n_vertices, endpoint=False)
    ex = r[:, None] * np.cos(t)[None]
    ey = (r * aspect)[:, None] * np.sin(t)[None]
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    return np.stack([cx[:, None] + c * ex - s * ey, cy[:, None] + s * ex + c * ey], axis=-1)


def _rectangles(rng, n, s_lo, s_hi, width_mm, height_mm):
    w = rng.uniform(s_lo, s_hi, n)
    h = w * rng.uniform(0.3, 1.0, n)
    theta = rng.uniform(0, math.pi, n)
    cx = rng.uniform(0, width_mm, n)
    cy = rng.uniform(0, height_mm, n)
    corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    ex = corners[None, :, 0] * w[:, None]
    ey = corners[None, :, 1] * h[:, None]
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    return np.stack([cx[:, None] + c * ex - s * ey, cy[:, None] + s * ex + c * ey], axis=-1)


def _text_strokes(rng, width_mm, height_mm, n_blocks):
    """Quads (m, 4, 2) in mm: lines of 'words' of 'characters', each character 2-3 short strokes."""
    quads = []
    for _ in range(n_blocks):
        line_h = float(rng.uniform(2.0, 7.0))
        bw = min(float(rng.uniform(30, 110)), 0.9 * width_mm)
        bh = min(float(rng.uniform(12, 50)), 0.9 * height_mm)
        bx, by = float(rng.uniform(0, width_mm - bw)), float(rng.uniform(0, height_mm - bh))
        char_w, thick = 0.6 * line_h, float(rng.uniform(0.09, 0.16)) * line_h
        y = by
        while y + line_h <= by + bh:
            x = bx
            while x + char_w <= bx + bw:
                if rng.random() < 0.18:  # word gap
                    x += char_w
                    continue
                for _ in range(int(rng.integers(2, 4))):
                    p0 = np.array([x, y]) + rng.uniform(0, 1, 2) * [char_w, 0.8 * line_h]
                    p1 = np.array([x, y]) + rng.uniform(0, 1, 2) * [char_w, 0.8 * line_h]
                    d = p1 - p0
                    length = float(np.hypot(*d))
                    if length < 0.2 * line_h:
                        continue
                    nrm = np.array([-d[1], d[0]]) / length * (thick / 2)
                    quads.append([p0 + nrm, p1 + nrm, p1 - nrm, p0 - nrm])
                x += char_w * 1.1
            y += line_h * 1.3
    return np.asarray(quads, dtype=np.float64).reshape(-1, 4, 2)


class PosterTexture:
    """A seeded vector poster of physical size ``width_mm`` x ``height_mm``. Use :func:`poster_texture` (cached)."""

    def __init__(self, seed: int = 0, width_mm: float = A3_SIZE_MM[0], height_mm: float = A3_SIZE_MM[1]) -> None:
        self.seed = int(seed)
        self.width_mm = positive_float("width_mm", width_mm)
        self.height_mm = positive_float("height_mm", height_mm)
        rng = np.random.default_rng(self.seed)
        w, h = self.width_mm, self.height_mm
        area = w * h
        # smooth background, 2 px/mm, multi-scale noise in [0.25, 0.75]
        self._bg_px_per_mm = 2.0
        bw, bh = max(2, int(round(w * 2))), max(2, int(round(h * 2)))
        bg = np.zeros((bh, bw), np.float32)
        for sigma_mm, amp in ((40.0, 1.0), (12.0, 0.6), (4.0, 0.3)):
            layer = cv2.GaussianBlur(rng.standard_normal((bh, bw)).astype(np.float32), (0, 0), sigma_mm * 2)
            bg += amp * layer / (layer.std() + 1e-9)
        self._bg = (0.5 + 0.25 * bg / (np.abs(bg).max() + 1e-9)).astype(np.float32)
        # sharp-edged layers, big to small; each layer is a list of (level, polygons (n, k, 2) mm, bbox (n, 4))
        specs = [(20.0, 70.0, 1.2, 48), (6.0, 20.0, 0.8, 32), (2.0, 6.0, 0.6, 24), (0.4, 2.0, 0.4, 16)]
        self._layers = []
        for r_lo, r_hi, coverage, k in specs:
            r_mean2 = (r_hi * r_hi - r_lo * r_lo) / (2 * math.log(r_hi / r_lo)) * 0.675  # E[r^2] x mean aspect
            n = max(4, int(coverage * area / (math.pi * r_mean2)))
            polys = [_ellipses(rng, n, r_lo, r_hi, w, h, k)]
            if r_lo == 6.0:
                polys.append(_rectangles(rng, max(2, n // 5), 2 * r_lo, 2 * r_hi, w, h))
            self._layers.append(self._group(rng, polys))
        text = _text_strokes(rng, w, h, n_blocks=max(1, int(round(25 * area / (420.0 * 297.0)))))
        ink = np.where(rng.random(len(text)) < 0.8, 0, len(_LEVELS) - 1)
        self._layers.append(self._group(rng, [text], levels=ink))
        self._images: dict[float, np.ndarray] = {}
        self.view_cache: dict = {}  # used by slamscale.sim.defocus for per-distance resampling

    @staticmethod
    def _group(rng, polys_list, levels=None):
        groups = []
        for polys in polys_list:
            lv = rng.integers(0, len(_LEVELS), len(polys)) if levels is None else levels
            for level in np.unique(lv):
                sel = polys[lv == level].astype(np.float32)
                bbox = np.concatenate([sel.min(axis=1), sel.max(axis=1)], axis=1)
                groups.append((int(round(255 * _LEVELS[level])), sel, bbox))
        return groups

    @property
    def n_primitives(self) -> int:
        return sum(len(g[1]) for layer in self._layers for g in layer)

    def render_region(self, x0_mm: float, y0_mm: float, px_per_mm: float, width_px: int, height_px: int) -> np.ndarray:
        """Rasterise the poster rectangle whose top-left corner is (x0_mm, y0_mm), sampled at ``px_per_mm``.

        Pixel (r, c) covers poster [x0 + c/ppm, x0 + (c+1)/ppm) x [y0 + r/ppm, ...). Returns (height_px, width_px)
        float32 in [0, 1]; outside the poster the value is a uniform grey 0.5.
        """
        ppm = positive_float("px_per_mm", px_per_mm)
        if int(width_px) <= 0 or int(height_px) <= 0:
            raise InvalidInputError(f"region size must be positive, got {width_px}x{height_px}")
        width_px, height_px = int(width_px), int(height_px)
        # background: dst pixel centre (c + 0.5) <-> mm x0 + (c + 0.5)/ppm <-> bg px (mm * bppm - 0.5)
        b = self._bg_px_per_mm
        scale = ppm / b
        m = np.array([[scale, 0, scale * 0.5 - ppm * x0_mm - 0.5], [0, scale, scale * 0.5 - ppm * y0_mm - 0.5]])
        bg = cv2.warpAffine(self._bg, m, (width_px, height_px), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=_OUTSIDE_LEVEL)
        canvas = np.clip(bg * 255.0 + 0.5, 0, 255).astype(np.uint8)
        x1, y1 = x0_mm + width_px / ppm, y0_mm + height_px / ppm
        # clip drawing to the poster so shapes do not spill onto the wall
        px0, py0 = max(0, int(math.floor((0 - x0_mm) * ppm))), max(0, int(math.floor((0 - y0_mm) * ppm)))
        px1 = min(width_px, int(math.ceil((self.width_mm - x0_mm) * ppm)))
        py1 = min(height_px, int(math.ceil((self.height_mm - y0_mm) * ppm)))
        if px1 > px0 and py1 > py0:
            sub = canvas[py0:py1, px0:px1]
            ox, oy = x0_mm + px0 / ppm, y0_mm + py0 / ppm
            f = float(1 << _SHIFT)
            for layer in self._layers:
                for level, polys, bbox in layer:
                    hit = (bbox[:, 0] < x1) & (bbox[:, 2] > x0_mm) & (bbox[:, 1] < y1) & (bbox[:, 3] > y0_mm)
                    if not hit.any():
                        continue
                    pts = ((polys[hit] - (ox, oy)) * ppm - 0.5) * f
                    cv2.fillPoly(sub, np.round(pts).astype(np.int32), level, lineType=cv2.LINE_AA, shift=_SHIFT)
        return canvas.astype(np.float32) * np.float32(1.0 / 255.0)

    def image(self, px_per_mm: float = 2.0) -> np.ndarray:
        """The whole poster as a float32 raster (rows = height), cached per ``px_per_mm``."""
        ppm = positive_float("px_per_mm", px_per_mm)
        if ppm not in self._images:
            self._images[ppm] = self.render_region(
                0.0, 0.0, ppm, int(round(self.width_mm * ppm)), int(round(self.height_mm * ppm))
            )
        return self._images[ppm]


@functools.lru_cache(maxsize=4)
def poster_texture(seed: int = 0, width_mm: float = A3_SIZE_MM[0], height_mm: float = A3_SIZE_MM[1]) -> PosterTexture:
    """The cached :class:`PosterTexture` for ``seed`` (default A3)."""
    return PosterTexture(seed, width_mm, height_mm)
