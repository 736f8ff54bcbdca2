"""The results table of a batch: one row per (sequence, configuration), in Parquet with a CSV copy beside it.

Both files are rewritten whole after every finished task (temporary file + rename), so each always holds a complete
table; ``results.parquet`` is the record a re-run reads, ``results.csv`` the same rows for a spreadsheet (written
second: after an interruption between the two it may lack the last row, which the next save restores).
A row is keyed by (sequence_hash, config_hash). Columns, in order:

- identity: sequence (label), sequence_path, sequence_hash, config (name), config_hash
- outcome: status ("ok" | "never_initialised" | "failed"), error (one line, failed rows only)
- metrics (null when not measured): metric (the map became metric), frames, tracked_frames,
  initialised_at_frame, keyframes, map_points, dff_used, scale_error (Sim(3) scale - 1, metric maps only),
  ate_se3_mm (metric maps only), ate_sim3_mm, drift_percent_per_m (scale drift over windows of a quarter of the
  path), distance_m (ground-truth path length over the tracked frames)
- run: run_time_s (the task's run time), worker, report (the report folder, relative to the results folder),
  finished_utc (ISO 8601)
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterable

from slamscale.errors import DataFormatError
from slamscale.io_utils import atomic_path

__all__ = ["COLUMNS", "CSV_NAME", "METRIC_COLUMNS", "PARQUET_NAME", "ResultsTable", "read_rows"]

PARQUET_NAME = "results.parquet"
CSV_NAME = "results.csv"

_IDENTITY = (("sequence", "string"), ("sequence_path", "string"), ("sequence_hash", "string"),
             ("config", "string"), ("config_hash", "string"))
_OUTCOME = (("status", "string"), ("error", "string"))
_METRICS = (("metric", "bool"), ("frames", "int64"), ("tracked_frames", "int64"), ("initialised_at_frame", "int64"),
            ("keyframes", "int64"), ("map_points", "int64"), ("dff_used", "int64"), ("scale_error", "float64"),
            ("ate_se3_mm", "float64"), ("ate_sim3_mm", "float64"), ("drift_percent_per_m", "float64"),
            ("distance_m", "float64"))
_RUN = (("run_time_s", "float64"), ("worker", "string"), ("report", "string"), ("finished_utc", "string"))
COLUMNS: tuple[tuple[str, str], ...] = _IDENTITY + _OUTCOME + _METRICS + _RUN
METRIC_COLUMNS = frozenset(name for name, _ in _METRICS)
_PY_TYPES = {"string": (str,), "bool": (bool,), "int64": (int,), "float64": (float, int)}

Key = tuple[str, str]


def _schema():
    import pyarrow as pa

    types = {"string": pa.string(), "bool": pa.bool_(), "int64": pa.int64(), "float64": pa.float64()}
    return pa.schema([(name, types[kind]) for name, kind in COLUMNS])


def _clean(row: dict[str, Any]) -> dict[str, Any]:
    """``row`` with every column (missing ones null), numpy scalars as Python values and NaN as null."""
    unknown = sorted(set(row) - {name for name, _ in COLUMNS})
    if unknown:
        raise ValueError(f"unknown result column(s) {unknown}")
    out = {}
    for name, kind in COLUMNS:
        value = row.get(name)
        if value is not None and hasattr(value, "item") and not isinstance(value, (str, bytes)):
            value = value.item()  # numpy scalar
        if isinstance(value, float) and not math.isfinite(value):
            value = None
        if value is not None and (not isinstance(value, _PY_TYPES[kind])
                                  or (kind != "bool" and isinstance(value, bool))):
            raise ValueError(f"result column {name} must be {kind}, got {value!r}")
        out[name] = float(value) if kind == "float64" and value is not None else value
    return out


def read_rows(folder: str | Path) -> list[dict[str, Any]]:
    """The rows of ``folder/results.parquet`` ([] when there is none yet)."""
    path = Path(folder) / PARQUET_NAME
    if not path.exists():
        return []
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise DataFormatError(f"unreadable results table: {exc}", path) from None
    expected = [name for name, _ in COLUMNS]
    if table.schema.names != expected:
        raise DataFormatError(f"the results table has the columns {table.schema.names}, this slamscale writes "
                              f"{expected}: use a new results folder", path)
    return table.to_pylist()


class ResultsTable:
    """The rows of a results folder, in memory; ``put`` then ``save`` to record a finished task."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self._rows: dict[Key, dict[str, Any]] = {}
        for row in read_rows(self.folder):
            self._rows[self.key(row)] = row

    @staticmethod
    def key(row: dict[str, Any]) -> Key:
        return row["sequence_hash"], row["config_hash"]

    def __len__(self) -> int:
        return len(self._rows)

    def get(self, key: Key) -> dict[str, Any] | None:
        return self._rows.get(key)

    def rows(self) -> list[dict[str, Any]]:
        return list(self._rows.values())

    def put(self, row: dict[str, Any], replaces: Iterable[Key] = ()) -> None:
        """Add or replace the row of ``row``'s key; the rows of ``replaces`` (stale results of the same entry) go."""
        row = _clean(row)
        for key in replaces:
            self._rows.pop(key, None)
        self._rows[self.key(row)] = row

    def save(self) -> None:
        import pyarrow as pa
        import pyarrow.csv as pacsv
        import pyarrow.parquet as pq

        table = pa.Table.from_pylist(self.rows(), schema=_schema())
        with atomic_path(self.folder / PARQUET_NAME) as tmp:
            pq.write_table(table, tmp)
        with atomic_path(self.folder / CSV_NAME) as tmp:
            pacsv.write_csv(table, tmp)
