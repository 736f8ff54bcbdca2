"""A focus sweep analysed region by region: a grid of ROIs over the frame, each with its own focus curve and
sub-step peak or rejection (:func:`slamscale.sweep.find_peak`), i.e. a coarse depth-from-focus map."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slamscale.errors import InvalidInputError
from slamscale.focus import DEFAULT_FOCUS_MEASURE, Roi
from slamscale.sweep import PeakFitConfig, SweepPeak, find_peak, focus_curve

__all__ = ["RegionPeak", "grid_rois", "region_peaks"]


@dataclass(frozen=True)
class RegionPeak:
    """The peak (or rejection) of one grid cell: ``row``, ``col`` from the top left, its ``roi`` in pixels."""

    row: int
    col: int
    roi: Roi
    peak: SweepPeak


def grid_rois(image_shape: tuple[int, ...], rows: int, cols: int) -> list[tuple[int, int, Roi]]:
    """(row, col, Roi) of a rows x cols grid covering an image of shape (H, W[, C]) (the last cells absorb the
    remainder pixels)."""
    if isinstance(rows, bool) or isinstance(cols, bool) or int(rows) != rows or int(cols) != cols or rows < 1 \
            or cols < 1:
        raise InvalidInputError(f"rows and cols must be integers >= 1, got {rows!r}, {cols!r}")
    height, width = int(image_shape[0]), int(image_shape[1])
    ys = np.linspace(0, height, int(rows) + 1).astype(int)
    xs = np.linspace(0, width, int(cols) + 1).astype(int)
    return [(r, c, Roi(int(xs[c]), int(ys[r]), int(xs[c + 1] - xs[c]), int(ys[r + 1] - ys[r])))
            for r in range(int(rows)) for c in range(int(cols))]


def region_peaks(frames, lens_positions, rows: int = 4, cols: int = 4, *, method: str = DEFAULT_FOCUS_MEASURE,
                 config: PeakFitConfig = PeakFitConfig()) -> list[RegionPeak]:
    """Every grid cell's peak over the sweep ``frames`` (N images of one size) at ``lens_positions`` (N,)."""
    frames = list(frames)
    if not frames:
        raise InvalidInputError("a sweep needs frames")
    return [RegionPeak(r, c, roi, find_peak(focus_curve(frames, lens_positions, roi=roi, method=method), config))
            for r, c, roi in grid_rois(frames[0].shape, rows, cols)]
