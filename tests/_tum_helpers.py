"""Test helpers for the TUM fr1/xyz excerpt, on top of slamscale.sequences and slamscale.evaluation."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.evaluation import umeyama_alignment
from slamscale.sequences import read_tum_rgbd


def read_camera_yaml(path: Path) -> PinholeCamera:
    """The distorted camera of the folder holding ``path`` (camera.yaml)."""
    return read_tum_rgbd(Path(path).parent).camera


def load_frames(folder: Path) -> tuple[PinholeCamera, list[tuple[float, np.ndarray]]]:
    """(undistorted camera, [(timestamp_s, (480, 640) uint8 undistorted grey)])."""
    seq = read_tum_rgbd(folder)
    frames = [(float(seq.timestamps_s[i]), seq.image(i, grey=True, undistort=True)) for i in range(len(seq))]
    return seq.camera.without_distortion(), frames


def read_groundtruth(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """timestamps (M,), world_from_cam positions (M, 3) in metres."""
    gt = read_tum_rgbd(folder).groundtruth
    return gt.timestamps_s, gt.positions_m


def associate(t_query: np.ndarray, t_ref: np.ndarray, max_dt_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i into t_query, j into t_ref) of nearest-neighbour pairs within max_dt_s."""
    j = np.clip(np.searchsorted(t_ref, t_query), 1, len(t_ref) - 1)
    j = np.where(np.abs(t_ref[j - 1] - t_query) < np.abs(t_ref[j] - t_query), j - 1, j)
    ok = np.abs(t_ref[j] - t_query) <= max_dt_s
    return np.flatnonzero(ok), j[ok]


def ate_rmse_sim3(positions_est: np.ndarray, positions_gt: np.ndarray) -> tuple[float, float]:
    """(RMSE of the Sim(3)-aligned positions in gt units, the scale s)."""
    R, t, s = umeyama_alignment(positions_est, positions_gt, with_scale=True)
    aligned = positions_est @ R.T * s + t
    return float(np.sqrt(np.mean(np.sum((aligned - positions_gt) ** 2, axis=1)))), float(s)


def camera_positions(cam_from_world: np.ndarray) -> np.ndarray:
    """(N, 4, 4) cam_from_world -> (N, 3) camera centres in the world."""
    R = cam_from_world[:, :3, :3]
    t = cam_from_world[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t)
