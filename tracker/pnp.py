"""Camera pose from 2D-3D matches: cv2.solvePnPRansac, then a motion-only refinement (cv2.solvePnPRefineLM).

Shapes: points_world (N, 3), points_px (N, 2) undistorted, K (3, 3); poses are (4, 4) cam_from_world.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np

from slamscale.validate import finite_array
from slamscale.errors import InvalidInputError
from tracker.triangulation import reprojection_px


class PoseStatus(Enum):
    OK = "ok"
    TOO_FEW_POINTS = "too_few_points"
    NO_SOLUTION = "no_solution"
    TOO_FEW_INLIERS = "too_few_inliers"


@dataclass(frozen=True)
class PnpConfig:
    """Robust pose estimation."""

    ransac_reprojection_px: float = 2.5
    ransac_iterations: int = 100
    ransac_confidence: float = 0.999
    min_points: int = 12
    min_inliers: int = 20
    refine_passes: int = 2  # LM refinement, re-selecting inliers after each pass
    refine_iterations: int = 20

    def __post_init__(self) -> None:
        if int(self.min_points) < 6 or int(self.min_inliers) < 6:
            raise InvalidInputError(f"PnpConfig: min_points and min_inliers must be >= 6, got {self}")


@dataclass(frozen=True)
class PoseEstimate:
    """cam_from_world (4, 4) or None; inliers (N,) bool; rmse_px over the inliers."""

    status: PoseStatus
    reason: str
    cam_from_world: np.ndarray | None = None
    inliers: np.ndarray | None = None
    n_inliers: int = 0
    rmse_px: float = float("nan")


def pose_from_rvec(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """OpenCV (rvec, tvec) -> (4, 4) cam_from_world."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).ravel()
    return T


def rvec_from_pose(cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) cam_from_world -> OpenCV (rvec (3, 1), tvec (3, 1))."""
    return cv2.Rodrigues(np.ascontiguousarray(cam_from_world[:3, :3]))[0], cam_from_world[:3, 3].reshape(3, 1).copy()


def estimate_pose(points_world: np.ndarray, points_px: np.ndarray, K: np.ndarray,
                  config: PnpConfig = PnpConfig(), prior_cam_from_world: np.ndarray | None = None) -> PoseEstimate:
    """Robust pose of a camera seeing (N, 3) world points at (N, 2) pixels; the prior (4, 4) seeds the search."""
    X = finite_array("points_world", points_world, (None, 3))
    x = finite_array("points_px", points_px, (None, 2))
    if len(X) != len(x):
        raise InvalidInputError(f"points_world ({len(X)}) and points_px ({len(x)}) must have the same length")
    n = len(X)
    if n < config.min_points:
        return PoseEstimate(PoseStatus.TOO_FEW_POINTS, f"{n} 2D-3D matches, need >= {config.min_points}")
    dist = np.zeros(5)
    use_guess = prior_cam_from_world is not None
    rvec, tvec = rvec_from_pose(prior_cam_from_world) if use_guess else (np.zeros((3, 1)), np.zeros((3, 1)))
    try:
        ok, rvec, tvec, idx = cv2.solvePnPRansac(
            X, x, K, dist, rvec, tvec, useExtrinsicGuess=use_guess, iterationsCount=config.ransac_iterations,
            reprojectionError=config.ransac_reprojection_px, confidence=config.ransac_confidence,
            flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error as exc:
        return PoseEstimate(PoseStatus.NO_SOLUTION, f"solvePnPRansac failed: {exc}")
    if not ok or idx is None or len(idx) < config.min_inliers:
        k = 0 if idx is None else len(idx)
        return PoseEstimate(PoseStatus.TOO_FEW_INLIERS, f"RANSAC found {k} inliers of {n}, need >= {config.min_inliers}")
    inl = np.zeros(n, dtype=bool)
    inl[idx.ravel()] = True
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, config.refine_iterations, 1e-10)
    for _ in range(max(1, config.refine_passes)):
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], x[inl], K, dist, rvec.copy(), tvec.copy(), crit)
        err, _ = reprojection_px(K, pose_from_rvec(rvec, tvec), X, x)
        new_inl = err <= config.ransac_reprojection_px
        if new_inl.sum() < config.min_inliers:
            break
        if np.array_equal(new_inl, inl):
            break
        inl = new_inl
    T = pose_from_rvec(rvec, tvec)
    err, _ = reprojection_px(K, T, X, x)
    inl = err <= config.ransac_reprojection_px
    k = int(inl.sum())
    if k < config.min_inliers:
        return PoseEstimate(PoseStatus.TOO_FEW_INLIERS, f"{k} inliers after refinement, need >= {config.min_inliers}")
    return PoseEstimate(PoseStatus.OK, f"{k} inliers of {n}", T, inl, k, float(np.sqrt(np.mean(err[inl] ** 2))))
