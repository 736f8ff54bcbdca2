"""Reading a focus sweep from a folder: image files plus ``sweep.csv`` with the columns ``image,lens_position``
(optionally ``timestamp_s``). Every problem is a DataFormatError naming the file and line."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from slamscale.errors import DataFormatError

SWEEP_INDEX = "sweep.csv"


@dataclass(frozen=True)
class SweepRecording:
    """A focus sweep loaded from disk. frames: grey images (H, W), all the same size."""

    frames: tuple[np.ndarray, ...]
    lens_positions: np.ndarray  # (N,) float64
    timestamps_s: np.ndarray | None  # (N,) float64
    image_paths: tuple[Path, ...]


def read_sweep_dir(sweep_dir: str | Path) -> SweepRecording:
    """Load ``sweep_dir/sweep.csv`` and its images (grey). Raises DataFormatError for any malformed part."""
    root = Path(sweep_dir)
    if not root.is_dir():
        raise DataFormatError("sweep folder not found (expected a folder with sweep.csv and images)", root)
    index = root / SWEEP_INDEX
    if not index.is_file():
        raise DataFormatError(f"no {SWEEP_INDEX} (columns image,lens_position)", root)
    try:
        text = index.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"cannot read: {exc}", index) from None
    rows = list(csv.reader(text.splitlines()))
    if not rows:
        raise DataFormatError("empty file: expected a header image,lens_position", index, 1)
    header = [h.strip() for h in rows[0]]
    for col in ("image", "lens_position"):
        if col not in header:
            raise DataFormatError(f"missing column {col!r} in header {header}", index, 1)
    i_img, i_pos = header.index("image"), header.index("lens_position")
    i_t = header.index("timestamp_s") if "timestamp_s" in header else None
    paths, positions, times = [], [], []
    for line_no, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise DataFormatError(f"expected {len(header)} columns, got {len(row)}", index, line_no)
        try:
            pos = float(row[i_pos])
        except ValueError:
            raise DataFormatError(f"lens_position is not a number: {row[i_pos]!r}", index, line_no) from None
        if not math.isfinite(pos):
            raise DataFormatError(f"lens_position is not finite: {row[i_pos]!r}", index, line_no)
        if i_t is not None:
            try:
                t = float(row[i_t])
            except ValueError:
                raise DataFormatError(f"timestamp_s is not a number: {row[i_t]!r}", index, line_no) from None
            if not math.isfinite(t):
                raise DataFormatError(f"timestamp_s is not finite: {row[i_t]!r}", index, line_no)
            times.append(t)
        paths.append((root / row[i_img].strip(), line_no))
        positions.append(pos)
    if not paths:
        raise DataFormatError("the sweep has no frames", index)
    frames = []
    shape = None
    for path, line_no in paths:
        if not path.is_file():
            raise DataFormatError(f"image file not found: {path.name}", index, line_no)
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None or image.size == 0:
            raise DataFormatError(f"unreadable image file: {path.name}", index, line_no)
        if shape is None:
            shape = image.shape
        elif image.shape != shape:
            raise DataFormatError(
                f"image {path.name} is {image.shape[1]}x{image.shape[0]}, the sweep's first is {shape[1]}x{shape[0]}:"
                " all frames of a sweep must have one size", index, line_no)
        frames.append(image)
    return SweepRecording(
        frames=tuple(frames),
        lens_positions=np.asarray(positions, dtype=np.float64),
        timestamps_s=np.asarray(times, dtype=np.float64) if i_t is not None else None,
        image_paths=tuple(p for p, _ in paths),
    )


def write_sweep_dir(sweep_dir: str | Path, frames, lens_positions, timestamps_s=None) -> Path:
    """Write a sweep folder (PNG frames + sweep.csv) that :func:`read_sweep_dir` reads back."""
    from slamscale.io_utils import write_text_atomic

    root = Path(sweep_dir)
    root.mkdir(parents=True, exist_ok=True)
    lines = ["image,lens_position" + (",timestamp_s" if timestamps_s is not None else "")]
    for i, (frame, pos) in enumerate(zip(frames, lens_positions)):
        name = f"frame_{i:04d}.png"
        if not cv2.imwrite(str(root / name), np.asarray(frame)):
            raise DataFormatError("cannot write image", root / name)
        line = f"{name},{float(pos)!r}"
        if timestamps_s is not None:
            line += f",{float(timestamps_s[i])!r}"
        lines.append(line)
    write_text_atomic(root / SWEEP_INDEX, "\n".join(lines) + "\n")
    return root
