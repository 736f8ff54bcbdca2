"""Calibration files: a model as JSON ({"model": kind, ...}, strict keys, atomic write) and sample CSVs."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from slamscale.calibration._base import LensPositionModel
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.io_utils import write_json_atomic

SAMPLE_COLUMNS = ("distance_mm", "lens_position")


def save_calibration(model: LensPositionModel, path: str | Path) -> None:
    """Write ``model.to_dict()`` as JSON to ``path``, whole or not at all."""
    if not isinstance(model, LensPositionModel):
        raise InvalidInputError(f"save_calibration needs a LensPositionModel, got {type(model).__name__}")
    write_json_atomic(path, model.to_dict())


def load_calibration(path: str | Path) -> LensPositionModel:
    """Read a calibration written by save_calibration; DataFormatError naming the file on any problem."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataFormatError(f"cannot read calibration: {exc.strerror}", path) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataFormatError(f"not valid JSON: {exc.msg}", path, exc.lineno) from None
    try:
        return LensPositionModel.from_dict(data)
    except DataFormatError as exc:
        raise DataFormatError(str(exc), path) from None


def read_samples_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read calibration samples: a CSV with a header naming ``distance_mm`` and ``lens_position`` (other columns
    are ignored; blank lines and lines starting with '#' are skipped). Returns (distances_mm (N,), positions (N,)).

    DataFormatError naming the file and line for: an empty file, a missing header or column, no data rows, a row
    with too few fields, a non-number, NaN/inf, or a distance <= 0.
    """
    distances, positions, _ = _read(Path(path), None)
    return distances, positions


def read_unit_samples_csv(path: str | Path, unit_column: str = "unit") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """As read_samples_csv, plus the text column ``unit_column`` naming each sample's camera unit (for the
    one-step model: feed the result to per_unit_reference_positions). Returns (distances_mm, positions, unit_ids)."""
    return _read(Path(path), unit_column)


def _read(path: Path, unit_column: str | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    try:
        with path.open(newline="") as fh:
            rows = [(n, row) for n, row in enumerate(csv.reader(fh), start=1)
                    if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")]
    except OSError as exc:
        raise DataFormatError(f"cannot read samples: {exc.strerror}", path) from None
    except (csv.Error, UnicodeDecodeError) as exc:
        raise DataFormatError(f"not a readable CSV: {exc}", path) from None
    if not rows:
        raise DataFormatError("empty file: expected a header 'distance_mm,lens_position' and sample rows", path)
    header_line, header = rows[0]
    names = [c.strip() for c in header]
    wanted = SAMPLE_COLUMNS + ((unit_column,) if unit_column else ())
    missing = [c for c in wanted if c not in names]
    if missing:
        raise DataFormatError(f"header {names} lacks column(s) {missing}; expected {','.join(wanted)}",
                              path, header_line)
    idx = [names.index(c) for c in wanted]
    if len(rows) == 1:
        raise DataFormatError("no sample rows after the header", path, header_line)
    values = np.empty((len(rows) - 1, 2))
    units = np.empty(len(rows) - 1, dtype=object)
    for k, (line, row) in enumerate(rows[1:]):
        if len(row) <= max(idx):
            raise DataFormatError(f"expected {len(names)} fields, got {len(row)}: {row}", path, line)
        for j, (col, i) in enumerate(zip(SAMPLE_COLUMNS, idx[:2])):
            text = row[i].strip()
            try:
                x = float(text)
            except ValueError:
                raise DataFormatError(f"{col} is not a number: {text!r}", path, line) from None
            if not math.isfinite(x):
                raise DataFormatError(f"{col} must be finite, got {text!r}", path, line)
            values[k, j] = x
        if values[k, 0] <= 0.0:
            raise DataFormatError(f"distance_mm must be > 0, got {float(values[k, 0])!r}", path, line)
        if unit_column:
            units[k] = row[idx[2]].strip()
            if not units[k]:
                raise DataFormatError(f"{unit_column} is empty", path, line)
    return values[:, 0].copy(), values[:, 1].copy(), units
