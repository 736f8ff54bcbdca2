"""Test helpers for the TUM fr1/xyz excerpt: camera.yaml, undistorted grey frames, ground truth, Sim(3) ATE.

Deliberately independent of slamscale.sequences (written concurrently); the benchmark imports these too.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from slamscale.camera import PinholeCamera


def read_camera_yaml(path: Path) -> PinholeCamera:
    """The few keys of camera.yaml we need (flat `key: value` lines, `distortion: [..]`)."""
    vals: dict[str, str] = {}
    for line in Path(path).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if ":" in line:
            k, v = line.split(":", 1)
            vals[k.strip()] = v.strip()
    dist = tuple(float(x) for x in vals["distortion"].strip("[]").split(","))
    return PinholeCamera(int(vals["width"]), int(vals["height"]), float(vals["fx"]), float(vals["fy"]),
                         float(vals["cx"]), float(vals["cy"]), dist)


def read_rgb_list(folder: Path) -> list[tuple[float, Path]]:
    out = []
    for line in (Path(folder) / "rgb.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            t, name = line.split()[:2]
            out.append((float(t), Path(folder) / name))
    return out


def load_frames(folder: Path) -> tuple[PinholeCamera, list[tuple[float, np.ndarray]]]:
    """(undistorted camera, [(timestamp_s, (480, 640) uint8 undistorted grey)])."""
    cam = read_camera_yaml(Path(folder) / "camera.yaml")
    frames = []
    for t, path in read_rgb_list(folder):
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        frames.append((t, cv2.undistort(grey, cam.K, cam.dist_coeffs)))
    return cam.without_distortion(), frames


def read_groundtruth(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """timestamps (M,), world_from_cam positions (M, 3) in metres."""
    rows = [list(map(float, l.split())) for l in (Path(folder) / "groundtruth.txt").read_text().splitlines()
            if l.strip() and not l.startswith("#")]
    a = np.array(rows)
    return a[:, 0], a[:, 1:4]


def associate(t_query: np.ndarray, t_ref: np.ndarray, max_dt_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i into t_query, j into t_ref) of nearest-neighbour pairs within max_dt_s."""
    j = np.clip(np.searchsorted(t_ref, t_query), 1, len(t_ref) - 1)
    j = np.where(np.abs(t_ref[j - 1] - t_query) < np.abs(t_ref[j] - t_query), j - 1, j)
    ok = np.abs(t_ref[j] - t_query) <= max_dt_s
    return np.flatnonzero(ok), j[ok]


def umeyama_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """s, R, t minimising |dst - (s R src + t)|^2 for (N, 3) point sets (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / np.mean(np.sum(a**2, axis=1)))
    return s, R, mu_d - s * R @ mu_s


def ate_rmse_sim3(positions_est: np.ndarray, positions_gt: np.ndarray) -> tuple[float, float]:
    """(RMSE of the Sim(3)-aligned positions in gt units, the scale s)."""
    s, R, t = umeyama_sim3(positions_est, positions_gt)
    aligned = positions_est @ R.T * s + t
    return float(np.sqrt(np.mean(np.sum((aligned - positions_gt) ** 2, axis=1)))), s


def camera_positions(cam_from_world: np.ndarray) -> np.ndarray:
    """(N, 4, 4) cam_from_world -> (N, 3) camera centres in the world."""
    R = cam_from_world[:, :3, :3]
    t = cam_from_world[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t)
