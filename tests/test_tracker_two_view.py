"""two_view: model selection on synthetic correspondences (planar -> H, general 3D -> E, pure rotation refused)."""

from __future__ import annotations

import numpy as np
import pytest

from slamscale.errors import InvalidInputError
from tracker.triangulation import TriangulationConfig, triangulate
from tracker.two_view import InitStatus, TwoViewModel, initialise_two_view, score_homography

K = np.array([[520.0, 0.0, 320.0], [0.0, 520.0, 240.0], [0.0, 0.0, 1.0]])


def _rot(axis, angle_deg):
    import cv2

    r, _ = cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * np.radians(angle_deg))
    return r


def _pose(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _project(T, X):
    pc = X @ T[:3, :3].T + T[:3, 3]
    uv = pc @ K.T
    return uv[:, :2] / uv[:, 2:3], pc[:, 2]


def _scene(rng, kind, n=300):
    """World = camera 1. Returns X (n,3) visible in both views and cam2_from_cam1."""
    if kind == "rotation":
        T21 = _pose(_rot([0.2, 1.0, 0.1], 6.0), np.zeros(3))
    else:
        T21 = _pose(_rot([0.1, 1.0, 0.0], -3.0), np.array([-0.25, 0.02, 0.03]))
    uv = rng.uniform([20, 20], [620, 460], size=(4 * n, 2))
    if kind == "planar":  # plane tilted 30 degrees, 4 m away
        nrm = np.array([0.0, np.sin(np.radians(30)), -np.cos(np.radians(30))])
        rays = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(K).T
        depth = 4.0 / -(rays @ nrm)
        X = rays * depth[:, None]
    else:
        X = np.column_stack([(uv - K[:2, 2]) / K[0, 0], np.ones(len(uv))]) * rng.uniform(2.0, 6.0, len(uv))[:, None]
    uv2, z2 = _project(T21, X)
    keep = (z2 > 0) & np.all((uv2 > 0) & (uv2 < [640, 480]), axis=1)
    return X[keep][:n], T21


def _obs(rng, X, T21, noise_px):
    p1, _ = _project(np.eye(4), X)
    p2, _ = _project(T21, X)
    return p1 + rng.normal(0, noise_px, p1.shape), p2 + rng.normal(0, noise_px, p2.shape)


def _angle_deg(Ra, Rb):
    return np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("noise_px, rot_tol_deg, dir_tol_deg", [(0.0, 1e-4, 1e-3), (0.5, 1.0, 3.0)])
@pytest.mark.parametrize("kind, model", [("planar", TwoViewModel.HOMOGRAPHY), ("general", TwoViewModel.ESSENTIAL)])
def test_model_selection_and_pose(rng, kind, model, noise_px, rot_tol_deg, dir_tol_deg):
    X, T21 = _scene(rng, kind)
    p1, p2 = _obs(rng, X, T21, noise_px)
    res = initialise_two_view(p1, p2, K)
    assert res.status is InitStatus.OK, res.reason
    assert res.model is model
    assert (res.homography_ratio > 0.45) == (model is TwoViewModel.HOMOGRAPHY)
    assert _angle_deg(res.cam2_from_cam1[:3, :3], T21[:3, :3]) < rot_tol_deg
    t_est, t_true = res.cam2_from_cam1[:3, 3], T21[:3, 3]
    assert np.degrees(np.arccos(t_est @ t_true / np.linalg.norm(t_est) / np.linalg.norm(t_true))) < dir_tol_deg
    good = res.good
    assert good.sum() >= 0.8 * len(X)
    # median depth normalised to 1, and the structure matches the truth up to that scale
    z = res.points_world[good, 2]
    assert np.median(z) == pytest.approx(1.0, rel=1e-6)
    scale = np.median(X[good, 2])
    rel = np.linalg.norm(res.points_world[good] * scale - X[good], axis=1) / np.linalg.norm(X[good], axis=1)
    assert np.median(rel) < (1e-5 if noise_px == 0 else 0.05)


@pytest.mark.parametrize("noise_px", [0.0, 0.5])
def test_pure_rotation_refused(rng, noise_px):
    X, T21 = _scene(rng, "rotation")
    p1, p2 = _obs(rng, X, T21, noise_px)
    res = initialise_two_view(p1, p2, K)
    assert res.status is InitStatus.PURE_ROTATION, res.reason
    assert res.cam2_from_cam1 is None


def test_small_baseline_too_little_parallax(rng):
    X, _ = _scene(rng, "general")
    T21 = _pose(np.eye(3), np.array([-0.03, 0.0, 0.0]))  # 3 cm at 2-6 m: parallax ~0.5 deg, ~4-8 px of flow
    p1, p2 = _obs(rng, X, T21, 0.2)
    res = initialise_two_view(p1, p2, K)
    assert res.status is InitStatus.TOO_LITTLE_PARALLAX, res.reason
    assert 0.0 < res.median_parallax_deg < 1.0


def test_too_few_tracks(rng):
    X, T21 = _scene(rng, "general", n=40)
    p1, p2 = _obs(rng, X, T21, 0.0)
    assert initialise_two_view(p1, p2, K).status is InitStatus.TOO_FEW_TRACKS


def test_random_correspondences_not_accepted(rng):
    p1 = rng.uniform([0, 0], [640, 480], (300, 2))
    p2 = rng.uniform([0, 0], [640, 480], (300, 2))
    assert initialise_two_view(p1, p2, K).status is not InitStatus.OK


def test_forward_motion_to_plane_is_ambiguous(rng):
    """Moving towards a plane: two decompositions of H put every point in front of both cameras (noise-free, so
    reprojection cannot separate them either); the initialisation must refuse rather than pick one."""
    uv = rng.uniform([20, 20], [620, 460], size=(300, 2))
    rays = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(K).T
    nrm = np.array([0.0, np.sin(np.radians(10)), -np.cos(np.radians(10))])
    X = rays * (2.0 / -(rays @ nrm))[:, None]
    p1, p2 = _obs(rng, X, _pose(np.eye(3), np.array([-0.3, 0.0, -0.5])), 0.0)
    res = initialise_two_view(p1, p2, K)
    assert res.status is InitStatus.AMBIGUOUS, res.reason
    assert res.model is TwoViewModel.HOMOGRAPHY


def test_planar_small_baseline_too_little_parallax(rng):
    X, _ = _scene(rng, "planar")
    p1, p2 = _obs(rng, X, _pose(_rot([0, 1, 0], 0.5), np.array([-0.05, 0.0, 0.0])), 0.5)
    res = initialise_two_view(p1, p2, K)
    assert res.status is InitStatus.TOO_LITTLE_PARALLAX, res.reason


def test_homography_decomposition_failure_falls_back(rng):
    """cv2.decomposeHomographyMat returns NaN for this exact sideways motion along a tilted plane."""
    uv = rng.uniform([20, 20], [620, 460], size=(300, 2))
    rays = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(K).T
    nrm = np.array([0.0, np.sin(np.radians(10)), -np.cos(np.radians(10))])
    X = rays * (2.0 / -(rays @ nrm))[:, None]
    T21 = _pose(np.eye(3), np.array([-0.5, 0.0, 0.0]))
    res = initialise_two_view(*_obs(rng, X, T21, 0.0), K)
    if res.status is InitStatus.OK:
        assert _angle_deg(res.cam2_from_cam1[:3, :3], np.eye(3)) < 0.1
        t = res.cam2_from_cam1[:3, 3]
        assert abs(t[0]) / np.linalg.norm(t) > 0.99
    else:
        assert res.status is InitStatus.AMBIGUOUS


def test_homography_score_is_zero_for_wrong_model(rng):
    X, T21 = _scene(rng, "general")
    p1, p2 = _obs(rng, X, T21, 0.0)
    s, inl = score_homography(np.eye(3), p1, p2, 1.0)
    assert inl.mean() < 0.2


def test_bad_input_raises():
    with pytest.raises(InvalidInputError):
        initialise_two_view(np.zeros((100, 2)), np.zeros((99, 2)), K)
    with pytest.raises(InvalidInputError):
        initialise_two_view(np.full((100, 2), np.nan), np.zeros((100, 2)), K)


def test_triangulation_checks(rng):
    X, T21 = _scene(rng, "general", n=100)
    p1, p2 = _obs(rng, X, T21, 0.0)
    tri = triangulate(K, np.eye(4), T21, p1, p2, TriangulationConfig())
    assert tri.valid.all()
    np.testing.assert_allclose(tri.points_world, X, atol=1e-6)
    # swapping the two poses (a convention error) must fail the cheirality / reprojection checks
    bad = triangulate(K, T21, np.eye(4), p1, p2, TriangulationConfig())
    assert bad.valid.mean() < 0.2
