"""Shared pieces of the recording writers (exporters): PNG writing, ground-truth poses per frame."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from slamscale.errors import SlamScaleError

__all__ = ["poses_at_frames", "write_png"]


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
