"""Rigid-transform helpers, written once: point transforms, camera centres, inverses and rescaling.

Transforms are (4, 4) float64 homogeneous rigid transforms named by direction (``cam_from_world``: world points ->
camera frame, OpenCV / pycolmap). Stacks of them are (N, 4, 4).
"""

from __future__ import annotations

import numpy as np

__all__ = ["camera_centre", "camera_centres", "invert_rigid", "orthonormalised", "scale_translation", "transform_points",
           "transform_points_each"]


def transform_points(b_from_a: np.ndarray, points_a: np.ndarray) -> np.ndarray:
    """(N, 3) points of frame a -> frame b, with b_from_a (4, 4)."""
    return np.asarray(points_a, dtype=np.float64).reshape(-1, 3) @ b_from_a[:3, :3].T + b_from_a[:3, 3]


def transform_points_each(b_from_a: np.ndarray, points_a: np.ndarray) -> np.ndarray:
    """(N, 3) points of frame a -> frame b: with one (4, 4) b_from_a for all (``transform_points``), or each point
    with its own of a stack (N, 4, 4)."""
    T = np.asarray(b_from_a, dtype=np.float64)
    if T.ndim == 2:
        return transform_points(T, points_a)
    X = np.asarray(points_a, dtype=np.float64).reshape(-1, 3)
    return np.einsum("nij,nj->ni", T[:, :3, :3], X) + T[:, :3, 3]


def camera_centre(cam_from_world: np.ndarray) -> np.ndarray:
    """(3,) position of the camera centre in the world frame."""
    return -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]


def camera_centres(cam_from_world: np.ndarray) -> np.ndarray:
    """(N, 3) camera centres of a stack of (N, 4, 4) cam_from_world."""
    T = np.asarray(cam_from_world, dtype=np.float64).reshape(-1, 4, 4)
    return -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])


def invert_rigid(b_from_a: np.ndarray) -> np.ndarray:
    """a_from_b of a rigid (4, 4) or a stack (N, 4, 4), without a general matrix inverse."""
    T = np.asarray(b_from_a, dtype=np.float64)
    out = np.zeros_like(T)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def scale_translation(transform: np.ndarray, scale: float) -> np.ndarray:
    """A copy of (4, 4) or (N, 4, 4) ``transform`` with its translation multiplied by ``scale`` (a change of unit)."""
    out = np.array(transform, dtype=np.float64, copy=True)
    out[..., :3, 3] *= scale
    return out


def orthonormalised(transform: np.ndarray) -> np.ndarray:
    """A copy of (4, 4) or (N, 4, 4) ``transform`` whose rotation is projected onto SO(3) (nearest rotation, SVD).

    Poses composed again and again with rotations that are orthonormal only to rounding (R^T as the inverse of a
    slightly non-orthonormal R) drift away from SO(3); project them back wherever they are composed."""
    out = np.array(transform, dtype=np.float64, copy=True)
    u, _, vt = np.linalg.svd(out[..., :3, :3])
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, 2] *= d[..., None]
    out[..., :3, :3] = u @ vt
    return out
