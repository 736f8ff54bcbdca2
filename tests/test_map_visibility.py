"""The map-visibility measure of benchmarks.map_visibility on a scene whose answer is known."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from benchmarks.map_visibility import visibility


def _scene():
    """A camera looking along +z at a wall 2 m away, moving 0.1 m along x per frame over five frames; in frame 3 an
    object 1 m away hides the wall around (370, 240)."""
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    poses = np.stack([np.eye(4) for _ in range(5)])
    poses[:, 0, 3] = 0.1 * np.arange(5)  # world_from_cam
    depths = [np.full((480, 640), 2.0) for _ in range(5)]
    depths[3][230:251, 360:381] = 1.0
    t = np.arange(5) / 30.0
    seq = SimpleNamespace(groundtruth=SimpleNamespace(world_from_cam=lambda: poses, timestamps_s=t), timestamps_s=t,
                          camera=SimpleNamespace(K=K, width_px=640, height_px=480), depth_m=lambda i: depths[i])
    return seq, K, poses


def test_visibility_counts_the_keyframes_that_could_see_each_point():
    seq, K, poses = _scene()
    X = {1: [0.0, 0.0, 2.0], 2: [0.5, 0.0, 2.0], 3: [-1.1, 0.0, 2.0]}  # 3 leaves the image after frame 1

    def px(pid, f):
        pc = np.linalg.inv(poses[f]) @ np.r_[X[pid], 1.0]
        return (K @ pc[:3])[:2] / pc[2]

    seen_by = {0: [1, 2, 3], 1: [1, 2], 2: [1], 3: [1], 4: [1]}  # keyframe k = frame k
    observed = {k: (k, np.array(ids), np.array([px(i, k) for i in ids])) for k, ids in seen_by.items()}
    r = visibility(seq, observed, {1, 2, 3})
    assert r["points_evaluated"] == 3 and r["keyframes"] == 5
    np.testing.assert_allclose(r["observed_per_point"], (5 + 2 + 1) / 3)
    np.testing.assert_allclose(r["can_see_per_point"], (5 + 4 + 2) / 3)  # 2 hidden in frame 3, 3 out after frame 1
    np.testing.assert_allclose(r["can_see_from_first_observation_per_point"], (5 + 4 + 2) / 3)
    assert r["control_observations_visible"] == 1.0
    np.testing.assert_allclose(r["observed_share_of_visible"], 8 / 11)


def test_a_point_first_observed_later_is_not_counted_in_earlier_keyframes():
    seq, K, poses = _scene()
    pc = np.linalg.inv(poses[2]) @ np.r_[0.0, 0.0, 2.0, 1.0]
    p = (K @ pc[:3])[:2] / pc[2]
    observed = {k: (k, np.array([7]) if k == 2 else np.zeros(0, np.int64), p[None] if k == 2 else np.zeros((0, 2)))
                for k in range(5)}
    r = visibility(seq, observed, {7})
    assert r["can_see_per_point"] == 5 and r["can_see_from_first_observation_per_point"] == 3
    assert r["can_see_within_gates_from_first_observation_per_point"] == 3
