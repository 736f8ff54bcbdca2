"""Calibration samples from focus sweeps taken at known distances: each sweep's sub-step peak is one sample.

The input is a CSV with the columns ``distance_mm,sweep_dir`` (``#`` comments and blank lines skipped), one row per
sweep folder (:mod:`slamscale.sweep_io`; a relative ``sweep_dir`` is relative to the CSV's folder): the camera
looked at a flat textured target ``distance_mm`` from the lens (its front, for a phone) while the sweep was taken
(``slamscale sweep``). Each sweep's focus curve over ``roi`` (default the whole frame) gives a peak
(:func:`slamscale.sweep.analyse_sweep`); a sweep without a usable peak (flat, peak at an end of the range, two
peaks) is rejected with its reason and left out of the samples, so one bad sweep never ends a calibration.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slamscale.errors import DataFormatError
from slamscale.focus import DEFAULT_FOCUS_MEASURE, Roi
from slamscale.sweep import PeakFitConfig, SweepPeak, analyse_sweep
from slamscale.sweep_io import read_sweep_dir

__all__ = ["SWEEP_SAMPLE_COLUMNS", "SweepSample", "accepted_samples", "is_sweep_samples_csv", "samples_from_sweeps"]

SWEEP_SAMPLE_COLUMNS = ("distance_mm", "sweep_dir")


@dataclass(frozen=True)
class SweepSample:
    """One sweep: its known distance, folder and peak (``peak.ok`` False: rejected, ``peak.reason`` says why)."""

    distance_mm: float
    sweep_dir: Path
    peak: SweepPeak


def _rows(path: Path) -> list[tuple[int, list[str]]]:
    try:
        with path.open(newline="") as fh:
            return [(n, [c.strip() for c in row]) for n, row in enumerate(csv.reader(fh), start=1)
                    if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")]
    except OSError as exc:
        raise DataFormatError(f"cannot read: {exc.strerror}", path) from None
    except (csv.Error, UnicodeDecodeError) as exc:
        raise DataFormatError(f"not a readable CSV: {exc}", path) from None


def is_sweep_samples_csv(path: str | Path) -> bool:
    """True when the CSV's header names ``sweep_dir`` (sweeps at known distances), False for lens-position samples."""
    rows = _rows(Path(path))
    return bool(rows) and "sweep_dir" in rows[0][1]


def samples_from_sweeps(path: str | Path, *, roi: Roi | None = None, method: str = DEFAULT_FOCUS_MEASURE,
                        config: PeakFitConfig = PeakFitConfig()) -> list[SweepSample]:
    """Every sweep of the CSV ``path`` with its peak (see the module docstring). DataFormatError naming the file and
    line for a malformed CSV (missing column, non-number, distance <= 0, missing sweep folder) or sweep folder."""
    path = Path(path)
    rows = _rows(path)
    if not rows:
        raise DataFormatError(f"empty file: expected a header {','.join(SWEEP_SAMPLE_COLUMNS)} and sweep rows", path)
    header_line, header = rows[0]
    missing = [c for c in SWEEP_SAMPLE_COLUMNS if c not in header]
    if missing:
        raise DataFormatError(f"header {header} lacks column(s) {missing}; expected {','.join(SWEEP_SAMPLE_COLUMNS)}",
                              path, header_line)
    i_d, i_s = header.index("distance_mm"), header.index("sweep_dir")
    if len(rows) == 1:
        raise DataFormatError("no sweep rows after the header", path, header_line)
    samples = []
    for line, row in rows[1:]:
        if len(row) <= max(i_d, i_s):
            raise DataFormatError(f"expected {len(header)} fields, got {len(row)}", path, line)
        try:
            distance = float(row[i_d])
        except ValueError:
            raise DataFormatError(f"distance_mm is not a number: {row[i_d]!r}", path, line) from None
        if not math.isfinite(distance) or distance <= 0:
            raise DataFormatError(f"distance_mm must be a finite number > 0, got {row[i_d]!r}", path, line)
        folder = Path(row[i_s])
        folder = folder if folder.is_absolute() else path.parent / folder
        if not folder.is_dir():
            raise DataFormatError(f"sweep folder {row[i_s]!r} not found (relative to {path.parent})", path, line)
        recording = read_sweep_dir(folder)
        peak = analyse_sweep(list(recording.frames), recording.lens_positions, timestamps_s=recording.timestamps_s,
                             roi=roi, method=method, config=config)
        samples.append(SweepSample(distance, folder, peak))
    return samples


def accepted_samples(samples: list[SweepSample]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(distances_mm (K,), peak positions (K,), peak sigmas (K,)) of the sweeps whose peak was accepted."""
    ok = [s for s in samples if s.peak.ok]
    return (np.array([s.distance_mm for s in ok]), np.array([s.peak.peak_position for s in ok]),
            np.array([s.peak.peak_sigma for s in ok]))
