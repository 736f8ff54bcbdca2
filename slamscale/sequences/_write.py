"""Shared pieces of the recording writers (exporters): a staged output folder, PNG writing, poses per frame."""

from __future__ import annotations

import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from slamscale.errors import InvalidInputError, SlamScaleError

__all__ = ["poses_at_frames", "staged_folder", "write_png"]


@contextmanager
def staged_folder(out_dir: str | Path) -> Iterator[Path]:
    """A hidden temporary folder next to ``out_dir``, renamed to ``out_dir`` when the block succeeds and deleted
    when it fails: an interrupted export leaves nothing that reads as a recording. ``out_dir`` must not exist."""
    out = Path(out_dir)
    if out.exists():
        raise InvalidInputError(f"output folder {out} already exists; choose a new path or remove it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        yield tmp
        tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise SlamScaleError(f"cannot write {path}")


def poses_at_frames(sequence, max_difference_s: float = 1e-3) -> np.ndarray | None:
    """(N, 4, 4) ground-truth world_from_cam at every frame of ``sequence`` (within ``max_difference_s``), or None
    when the sequence has no ground truth or some frame has none that close."""
    if sequence.groundtruth is None:
        return None
    poses = [sequence.groundtruth_world_from_cam(i, max_difference_s) for i in range(len(sequence))]
    if any(p is None for p in poses):
        return None
    return np.stack(poses)
