"""Corner detection spread over a grid, on an image pyramid (Shi-Tomasi via cv2.goodFeaturesToTrack).

Each grid cell gets an equal share of the feature budget, so features cover the whole image instead of piling up on
the most textured object. A cell that level 0 cannot fill (blur, weak texture) is topped up with corners found on
coarser pyramid levels, which survive blur better. Existing tracks are masked out so that re-detection on a
keyframe only fills the gaps.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from slamscale.errors import InvalidInputError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FeatureConfig:
    """Grid-spread corner detection."""

    max_features: int = 400
    grid_cols: int = 8
    grid_rows: int = 6
    quality_level: float = 0.01  # relative to the strongest corner of the cell (OpenCV's meaning)
    min_distance_px: float = 12.0  # between corners, and from existing tracks
    block_size: int = 5
    n_levels: int = 2  # pyramid levels searched (1 = full resolution only)
    border_px: int = 12  # no corners this close to the image border (KLT needs a full window)
    min_cell_std: float = 3.0  # grey-level standard deviation below which a cell is treated as textureless

    def __post_init__(self) -> None:
        for name in ("max_features", "grid_cols", "grid_rows", "n_levels", "block_size"):
            if int(getattr(self, name)) < 1:
                raise InvalidInputError(f"FeatureConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if not 0.0 < float(self.quality_level) < 1.0:
            raise InvalidInputError(f"FeatureConfig.quality_level must be in (0, 1), got {self.quality_level!r}")


def box_around(px: np.ndarray, reach_px: int, size: tuple[int, int]) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1): the whole-pixel box ``image[y0:y1, x0:x1]`` that holds every one of the (N >= 1, 2) pixels
    with ``reach_px`` around it, clipped to an image of ``size`` (width, height); for work that needs only the
    neighbourhood of some points (its cost grows with the image it is given)."""
    px = np.asarray(px, np.float64).reshape(-1, 2)
    x0, y0 = np.maximum(np.floor(px.min(axis=0)).astype(int) - int(reach_px), 0)
    x1, y1 = np.minimum(np.ceil(px.max(axis=0)).astype(int) + int(reach_px) + 1, size)
    return int(x0), int(y0), int(x1), int(y1)


def exclusion_mask(shape: tuple[int, int], existing_px: np.ndarray, radius_px: float, border_px: int) -> np.ndarray:
    mask = np.zeros(shape, dtype=np.uint8)
    h, w = shape
    if h > 2 * border_px and w > 2 * border_px:
        mask[border_px : h - border_px, border_px : w - border_px] = 255
    r = max(1, int(round(radius_px)))
    _blank_discs(mask, np.asarray(existing_px, dtype=np.float64).reshape(-1, 2), r)
    return mask


def _blank_discs(mask: np.ndarray, centres_px: np.ndarray, radius_px: int) -> None:
    """Zero a filled disc of ``radius_px`` around each (rounded, half to even) centre, in place."""
    for x, y in np.rint(centres_px).astype(np.int64).tolist():
        cv2.circle(mask, (x, y), radius_px, 0, -1)


def detect_features(image: np.ndarray, config: FeatureConfig = FeatureConfig(),
                    existing_px: np.ndarray | None = None) -> np.ndarray:
    """Detect up to ``config.max_features`` corners minus the existing ones.

    image: (H, W) uint8 grey. existing_px: (M, 2) pixels already tracked (masked out). Returns (N, 2) float64
    pixel coordinates (full-resolution frame), N may be 0.
    """
    if not isinstance(image, np.ndarray) or image.ndim != 2 or image.dtype != np.uint8:
        raise InvalidInputError("image must be a (H, W) uint8 grey array; convert with cv2.cvtColor first")
    existing = np.zeros((0, 2)) if existing_px is None else np.asarray(existing_px, dtype=np.float64).reshape(-1, 2)
    h, w = image.shape
    mask = exclusion_mask((h, w), existing, config.min_distance_px, config.border_px)
    n_cells = config.grid_cols * config.grid_rows
    quota = max(1, int(np.ceil(config.max_features / n_cells)))
    xs = np.linspace(0, w, config.grid_cols + 1).astype(int)
    ys = np.linspace(0, h, config.grid_rows + 1).astype(int)
    # count existing tracks per cell, so that each cell is only topped up to its quota
    cx = np.clip(np.searchsorted(xs, existing[:, 0], side="right") - 1, 0, config.grid_cols - 1)
    cy = np.clip(np.searchsorted(ys, existing[:, 1], side="right") - 1, 0, config.grid_rows - 1)
    have = np.zeros((config.grid_rows, config.grid_cols), dtype=int)
    np.add.at(have, (cy, cx), 1)

    levels = [image]
    for _ in range(1, config.n_levels):
        levels.append(cv2.pyrDown(levels[-1]))
    found: list[np.ndarray] = []
    for r in range(config.grid_rows):
        for c in range(config.grid_cols):
            want = quota - have[r, c]
            if want <= 0:
                continue
            x0, x1, y0, y1 = xs[c], xs[c + 1], ys[r], ys[r + 1]
            cell_mask = mask[y0:y1, x0:x1].copy()
            if float(cv2.meanStdDev(image[y0:y1, x0:x1])[1][0, 0]) < config.min_cell_std:
                continue
            for level, img in enumerate(levels):
                if want <= 0:
                    break
                s = 2**level
                sub = img[y0 // s : y1 // s, x0 // s : x1 // s]
                sub_mask = cell_mask[::s, ::s][: sub.shape[0], : sub.shape[1]]
                if sub.shape[0] < 3 or sub.shape[1] < 3 or not sub_mask.any():
                    continue
                corners = cv2.goodFeaturesToTrack(sub, want, config.quality_level,
                                                  max(1.0, config.min_distance_px / s), mask=sub_mask,
                                                  blockSize=config.block_size)
                if corners is None:
                    continue
                pts = corners.reshape(-1, 2).astype(np.float64) * s + (s - 1) * 0.5 + np.array([x0, y0])
                found.append(pts)
                want -= len(pts)
                # keep coarser levels away from corners found on finer ones
                _blank_discs(cell_mask, pts - (x0, y0), max(1, int(round(config.min_distance_px))))
    if not found:
        return np.zeros((0, 2))
    pts = np.vstack(found)
    if config.n_levels > 1 and len(pts):
        pts = cv2.cornerSubPix(image, pts.astype(np.float32).reshape(-1, 1, 2), (3, 3), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 10, 0.05)).reshape(-1, 2)
    pts = np.asarray(pts, dtype=np.float64)
    lim = config.border_px - 3  # sub-pixel refinement (3 px window) may move a corner slightly towards the border
    inside = np.all((pts >= lim) & (pts <= np.array([w - 1, h - 1]) - lim), axis=1)
    return pts[inside][: config.max_features]
