"""Two-view triangulation (cv2.triangulatePoints) with cheirality, reprojection and parallax checks.

Shapes: pixels are undistorted (N, 2) float64; poses are (4, 4) cam_from_world; K is (3, 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from slamscale.validate import finite_array
from slamscale.errors import InvalidInputError
from slamscale.geometry import camera_centre, transform_points


@dataclass(frozen=True)
class TriangulationConfig:
    """Acceptance tests for a triangulated point."""

    max_reprojection_px: float = 2.0  # in both views (ORB-SLAM uses chi2 < 4 sigma^2, i.e. 2 px at sigma 1 px)
    min_parallax_deg: float = 0.5  # angle between the two viewing rays for a point to be mapped
    max_depth_ratio: float = 50.0  # depth relative to the baseline: farther points carry no depth information

    def __post_init__(self) -> None:
        if not float(self.max_reprojection_px) > 0:
            raise InvalidInputError(f"max_reprojection_px must be > 0, got {self.max_reprojection_px!r}")


@dataclass(frozen=True)
class Triangulation:
    """points_world (N, 3); valid: finite, in front of both cameras, reprojects within tolerance (N,) bool;
    good: valid and enough parallax (N,) bool; parallax_deg (N,); reprojection_px (N,) the worse of the two views;
    depth_1, depth_2 (N,) z in each camera."""

    points_world: np.ndarray
    valid: np.ndarray
    good: np.ndarray
    parallax_deg: np.ndarray
    reprojection_px: np.ndarray
    depth_1: np.ndarray
    depth_2: np.ndarray


def parallax_deg(points_world: np.ndarray, centre_1: np.ndarray, centre_2: np.ndarray) -> np.ndarray:
    """(N,) angle between the rays from two camera centres (3,) to each point (N, 3)."""
    a = points_world - centre_1
    b = points_world - centre_2
    cos = np.sum(a * b, axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def reprojection_px(K: np.ndarray, cam_from_world: np.ndarray, points_world: np.ndarray,
                    points_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) pixel error of (N, 3) points against (N, 2) observations, and (N,) depths (error inf if depth <= 0)."""
    pc = transform_points(cam_from_world, points_world)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc @ K.T)[:, :2] / z[:, None]
    err = np.linalg.norm(uv - points_px, axis=1)
    err = np.where((z > 0) & np.isfinite(err), err, np.inf)
    return err, z


def triangulate(K: np.ndarray, cam1_from_world: np.ndarray, cam2_from_world: np.ndarray, points1_px: np.ndarray,
                points2_px: np.ndarray, config: TriangulationConfig = TriangulationConfig()) -> Triangulation:
    """Triangulate N correspondences between two posed views and test each point."""
    p1 = finite_array("points1_px", points1_px, (None, 2))
    p2 = finite_array("points2_px", points2_px, (None, 2))
    if p1.shape != p2.shape:
        raise InvalidInputError(f"points1_px {p1.shape} and points2_px {p2.shape} must have the same shape")
    T1 = finite_array("cam1_from_world", cam1_from_world, (4, 4))
    T2 = finite_array("cam2_from_world", cam2_from_world, (4, 4))
    n = p1.shape[0]
    if n == 0:
        e = np.zeros(0)
        return Triangulation(np.zeros((0, 3)), e.astype(bool), e.astype(bool), e, e, e, e)
    X_h = cv2.triangulatePoints(K @ T1[:3], K @ T2[:3], p1.T.copy(), p2.T.copy())
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (X_h[:3] / X_h[3]).T
    finite = np.all(np.isfinite(X), axis=1)
    X = np.where(finite[:, None], X, 0.0)
    e1, z1 = reprojection_px(K, T1, X, p1)
    e2, z2 = reprojection_px(K, T2, X, p2)
    err = np.maximum(e1, e2)
    c1, c2 = camera_centre(T1), camera_centre(T2)
    par = parallax_deg(X, c1, c2)
    baseline = float(np.linalg.norm(c2 - c1))
    near = np.linalg.norm(X - c1, axis=1) <= config.max_depth_ratio * max(baseline, 1e-12)
    valid = finite & (z1 > 0) & (z2 > 0) & (err <= config.max_reprojection_px)
    good = valid & near & (par >= config.min_parallax_deg)
    return Triangulation(X, valid, good, par, err, z1, z2)
