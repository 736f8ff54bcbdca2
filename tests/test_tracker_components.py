"""Tracker building blocks on synthetic data: features, KLT, PnP, keyframe policy, map."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slamscale.errors import InvalidInputError
from tracker.features import FeatureConfig, detect_features
from tracker.keyframes import KeyframeConfig, KeyframeReason, decide_keyframe
from tracker.klt import KltConfig, track
from tracker.map import TrackerMap
from tracker.pnp import PnpConfig, PoseStatus, estimate_pose, pose_from_rvec

K = np.array([[520.0, 0.0, 320.0], [0.0, 520.0, 240.0], [0.0, 0.0, 1.0]])


def _texture(rng, h=480, w=640):
    img = cv2.GaussianBlur(rng.integers(0, 256, (h // 4, w // 4)).astype(np.uint8), (3, 3), 0)
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)


# ---- features -------------------------------------------------------------------------------------------------
def test_features_cover_the_grid(rng):
    img = _texture(rng)
    cfg = FeatureConfig()
    pts = detect_features(img, cfg)
    assert 0.8 * cfg.max_features <= len(pts) <= cfg.max_features
    cells = set(zip((pts[:, 0] // (640 / cfg.grid_cols)).astype(int), (pts[:, 1] // (480 / cfg.grid_rows)).astype(int)))
    assert len(cells) >= 0.9 * cfg.grid_cols * cfg.grid_rows  # sub-pixel refinement may push a few across a line
    assert np.all((pts >= cfg.border_px - 3) & (pts <= np.array([639, 479]) - cfg.border_px + 3))


def test_features_avoid_existing_tracks_and_blank_images(rng):
    img = _texture(rng)
    first = detect_features(img)
    more = detect_features(img, existing_px=first)
    d = np.linalg.norm(more[:, None] - first[None], axis=2).min(axis=1) if len(more) else np.array([99.0])
    assert np.all(d >= FeatureConfig().min_distance_px - 1.5)
    assert len(detect_features(np.full((480, 640), 128, np.uint8))) == 0
    with pytest.raises(InvalidInputError):
        detect_features(img.astype(np.float32))


# ---- KLT ------------------------------------------------------------------------------------------------------
def test_klt_tracks_a_known_shift_and_rejects_lost_points(rng):
    img = _texture(rng)
    M = np.array([[1.0, 0.0, 3.25], [0.0, 1.0, -2.5]])
    nxt = cv2.warpAffine(img, M, (640, 480), flags=cv2.INTER_CUBIC)
    pts = detect_features(img)
    r = track(img, nxt, pts, KltConfig())
    inside = (pts[:, 0] > 30) & (pts[:, 0] < 600) & (pts[:, 1] > 30) & (pts[:, 1] < 450)
    assert r.ok[inside].mean() > 0.95
    err = np.linalg.norm(r.points_px[r.ok & inside] - (pts[r.ok & inside] + [3.25, -2.5]), axis=1)
    assert np.median(err) < 0.05
    # a frame of unrelated texture: the forward-backward check rejects most tracks (PnP RANSAC handles the rest)
    r2 = track(img, _texture(np.random.default_rng(99)), pts, KltConfig())
    assert r2.ok.mean() < 0.25
    assert track(img, nxt, np.zeros((0, 2))).ok.shape == (0,)


# ---- PnP ------------------------------------------------------------------------------------------------------
def _pnp_scene(rng, n=200):
    T = pose_from_rvec(np.array([0.05, -0.1, 0.02]), np.array([0.1, -0.05, 0.3]))
    uv = rng.uniform([10, 10], [630, 470], (n, 2))
    z = rng.uniform(1.0, 4.0, n)
    pc = np.column_stack([(uv - K[:2, 2]) / K[0, 0] * z[:, None], z])
    X = (pc - T[:3, 3]) @ T[:3, :3]
    return T, X, uv


@pytest.mark.parametrize("noise_px, tol_t, tol_r", [(0.0, 1e-7, 1e-8), (0.5, 5e-3, 2e-3)])
def test_pnp_recovers_pose_with_outliers(rng, noise_px, tol_t, tol_r):
    T, X, uv = _pnp_scene(rng)
    obs = uv + rng.normal(0, noise_px, uv.shape) if noise_px else uv.copy()
    bad = rng.choice(len(uv), 40, replace=False)
    obs[bad] += rng.uniform(20, 60, (40, 2)) * rng.choice([-1, 1], (40, 2))
    est = estimate_pose(X, obs, K, PnpConfig())
    assert est.status is PoseStatus.OK
    assert not est.inliers[bad].any() and est.n_inliers >= 150
    assert np.abs(est.cam_from_world[:3, 3] - T[:3, 3]).max() < tol_t
    assert np.abs(est.cam_from_world[:3, :3] - T[:3, :3]).max() < tol_r


def test_pnp_convention_and_failure_statuses(rng):
    T, X, uv = _pnp_scene(rng)
    est = estimate_pose(X, uv, K)
    # the world_from_cam inverse is not the answer (convention check)
    assert np.abs(np.linalg.inv(est.cam_from_world)[:3, 3] - T[:3, 3]).max() > 0.05
    assert estimate_pose(X[:5], uv[:5], K).status is PoseStatus.TOO_FEW_POINTS
    shuffled = uv[rng.permutation(len(uv))]
    assert estimate_pose(X, shuffled, K).status is not PoseStatus.OK
    with pytest.raises(InvalidInputError):
        estimate_pose(X, uv[:-1], K)
    with pytest.raises(InvalidInputError):
        estimate_pose(np.full_like(X, np.nan), uv, K)


# ---- keyframe policy ------------------------------------------------------------------------------------------
def test_keyframe_policy():
    cfg = KeyframeConfig()
    assert decide_keyframe(200, 200, 10.0, 5.0, 1, cfg).reason is KeyframeReason.TOO_SOON
    assert decide_keyframe(50, 200, 0.0, 0.0, 5, cfg).reason is KeyframeReason.FEW_POINTS
    assert decide_keyframe(130, 200, 0.0, 0.0, 5, cfg).reason is KeyframeReason.TRACKED_RATIO
    assert decide_keyframe(190, 200, 3.5, 0.0, 5, cfg).reason is KeyframeReason.PARALLAX
    assert decide_keyframe(190, 200, 0.5, 1.5, 5, cfg).reason is KeyframeReason.INTERVAL
    d = decide_keyframe(190, 200, 0.5, 0.1, 5, cfg)
    assert not d.create and d.reason is KeyframeReason.NONE
    with pytest.raises(InvalidInputError):
        KeyframeConfig(min_tracked_ratio=0.0)


# ---- map ------------------------------------------------------------------------------------------------------
def test_tracker_map_points_cull_and_updates():
    m = TrackerMap(keep_images=1)
    k0 = m.add_keyframe(0, 0.0, np.eye(4), np.zeros((4, 4), np.uint8))
    k1 = m.add_keyframe(3, 0.1, np.eye(4), np.zeros((4, 4), np.uint8))
    assert [k.keyframe_id for k in m.recent_keyframes()] == [k1]  # only the newest keeps its image
    ids = m.new_ids(3)
    assert ids.tolist() == [0, 1, 2] and m.new_ids(1).tolist() == [3]  # ids are never reused
    m.set_points(ids[:2], np.array([[0, 0, 1.0], [0, 1, 1.0]]))
    assert m.is_point(ids).tolist() == [True, True, False] and m.n_points == 2
    assert np.isnan(m.positions(ids[2:])).all()
    # point 1 is a PnP outlier 4 times out of 5: culled once seen 4 times, and never comes back
    for inlier in (True, False, False, False):
        culled = m.record_visibility(ids[:2], np.array([True, inlier]), 0.6, 4)
    assert culled.tolist() == [1] and m.is_dead(ids).tolist() == [False, True, False] and m.n_points == 1
    m.set_points([1], np.zeros((1, 3)))
    assert not m.is_point([1])[0]
    new_pose = np.eye(4)
    new_pose[0, 3] = 0.5
    m.set_poses([k1, 99], np.stack([new_pose, np.eye(4)]))  # an unknown keyframe (another map) is ignored
    assert m.pose(k1)[0, 3] == 0.5 and np.isnan(m.poses([99])).all()
    pids, pos = m.points_array()
    assert pids.tolist() == [0] and pos.shape == (1, 3)
    assert k0 == 0 and m.keyframe_time(k1) == (3, 0.1)


def test_tracker_map_remembers_which_ids_were_points():
    m = TrackerMap()
    ids = m.new_ids(3)
    m.set_points(ids[:2], np.zeros((2, 3)))
    m.kill(ids[:1])
    assert m.was_point(ids).tolist() == [True, True, False]  # a culled point was one; a candidate never was
    assert not m.is_point(ids[:1]).any()
