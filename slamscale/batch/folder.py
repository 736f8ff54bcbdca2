"""The results folder of a batch: what it holds, and the claim one run takes on it.

::

    RESULTS_DIR/
      slamscale-batch.json      marks the folder as batch results (a folder without it is never written into)
      results.parquet           the results table (slamscale.batch.table), results.csv beside it
      reports/CONFIG-HASH/SEQUENCE-HASH/   one report folder per task
      summary/                  what ``slamscale batch-report`` writes
      .content-hashes.json      cache of the sequences' file digests
      .lock                     held by the run writing into the folder
"""

from __future__ import annotations

import fcntl
import json
import os
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

from slamscale.errors import InvalidInputError
from slamscale.io_utils import write_json_atomic

__all__ = ["HASH_CACHE_NAME", "MARKER_NAME", "claim_results_folder", "existing_results_folder", "report_path"]

MARKER_NAME = "slamscale-batch.json"
HASH_CACHE_NAME = ".content-hashes.json"
_MARKER = {"kind": "slamscale-batch-results", "format": 1}


def _is_within(path: Path, other: Path) -> bool:
    return path == other or other in path.parents


def _check_marker(folder: Path) -> None:
    try:
        data = json.loads((folder / MARKER_NAME).read_text())
    except (OSError, json.JSONDecodeError):
        data = None
    if not isinstance(data, dict) or data.get("kind") != _MARKER["kind"]:
        raise InvalidInputError(f"{folder} exists and is not a slamscale batch results folder (no {MARKER_NAME}); "
                                "choose a new or empty folder")


def existing_results_folder(path: str | Path) -> Path:
    """``path`` if it is a batch results folder, else InvalidInputError."""
    folder = Path(path)
    if not folder.is_dir():
        raise InvalidInputError(f"{folder}: no such results folder")
    _check_marker(folder)
    return folder


@contextmanager
def claim_results_folder(path: str | Path, inputs: Iterable[Path] = ()) -> Iterator[Path]:
    """Create or reuse the results folder ``path`` for one run, holding its lock. Refuses a file, a folder with other
    content, a folder another run holds, and a folder that is, contains or lies inside one of ``inputs``."""
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise InvalidInputError(f"{folder} is a file, not a results folder")
    resolved = folder.resolve()
    for source in inputs:
        source = Path(source).resolve()
        if _is_within(resolved, source) or _is_within(source, resolved):
            raise InvalidInputError(f"the results folder {folder} and the sequence {source} overlap: an output is "
                                    "never an input")
    if folder.is_dir() and any(folder.iterdir()):
        _check_marker(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / MARKER_NAME).exists():
        write_json_atomic(folder / MARKER_NAME, _MARKER)
    fd = os.open(folder / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InvalidInputError(f"another slamscale batch is writing into {folder}") from None
        yield folder
    finally:
        os.close(fd)  # releases the lock


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=,+-]+", "_", name).strip("._") or "x"


def report_path(sequence: str, sequence_hash: str, config: str, config_hash: str) -> Path:
    """A task's report folder, relative to the results folder."""
    return Path("reports") / f"{_safe(config)}-{config_hash[:8]}" / f"{_safe(sequence)}-{sequence_hash[:8]}"
