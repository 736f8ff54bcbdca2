"""Metre: distances between two pixels on a metric map, following the pair with pyramidal LK, the workflow on a
recording."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from slamscale.metre import (MeasureStatus, MetreStatus, follow_pair, map_scale_relative_sigma, measure_along,
                             measure_distance)
from slamscale.sequences.base import Sequence
from slamscale.trajectory import Trajectory

CAMERA = PinholeCamera(640, 480, 500.0, 500.0, 319.5, 239.5)


def _plane_points(rng, depth_m: float, n: int = 3000, noise_m: float = 0.0) -> np.ndarray:
    px = np.column_stack([rng.uniform(0, 639, n), rng.uniform(0, 479, n)])
    return CAMERA.unproject(px, depth_m + rng.normal(0.0, noise_m, n))


def test_distance_on_a_fronto_parallel_plane_noise_free():
    rng = np.random.default_rng(0)
    points = _plane_points(rng, 0.25)
    a, b = np.array([200.0, 240.0]), np.array([440.0, 240.0])
    m = measure_distance(CAMERA, np.eye(4), points, a, b)
    assert m.status is MeasureStatus.OK
    # 240 px at 0.25 m with f = 500 px: 0.12 m
    assert m.distance_mm == pytest.approx(120.0, rel=1e-9)
    assert m.sigma_mm == pytest.approx(0.0, abs=1e-9)


def test_distance_uses_the_pose_and_carries_the_scale_sigma():
    rng = np.random.default_rng(1)
    world_from_cam = np.eye(4)
    world_from_cam[:3, 3] = [0.3, -0.1, 2.0]
    cam_from_world = np.linalg.inv(world_from_cam)
    points_cam = _plane_points(rng, 0.4, noise_m=0.002)
    points_world = points_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    m = measure_distance(CAMERA, cam_from_world, points_world, (100.0, 100.0), (500.0, 400.0),
                         scale_relative_sigma=0.02)
    expected = np.linalg.norm(CAMERA.unproject(np.array([[100.0, 100.0]]), 0.4)
                              - CAMERA.unproject(np.array([[500.0, 400.0]]), 0.4)) * 1000
    assert m.distance_mm == pytest.approx(expected, rel=0.01)
    assert m.sigma_mm >= 0.02 * m.distance_mm


def test_no_support_and_outside_image_are_statuses():
    points = CAMERA.unproject(np.array([[10.0, 10.0], [12.0, 11.0]]), 0.3)
    m = measure_distance(CAMERA, np.eye(4), points, (300.0, 200.0), (310.0, 220.0))
    assert m.status is MeasureStatus.NO_MAP_POINTS_NEAR and np.isnan(m.distance_mm)
    m = measure_distance(CAMERA, np.eye(4), points, (-50.0, 200.0), (310.0, 220.0))
    assert m.status is MeasureStatus.OUTSIDE_IMAGE
    with pytest.raises(InvalidInputError):
        measure_distance(CAMERA, np.eye(3), points, (1, 2), (3, 4))


def test_follow_pair_tracks_a_translating_texture():
    rng = np.random.default_rng(2)
    texture = cv2.GaussianBlur((rng.random((300, 400)) * 255).astype(np.float32), (0, 0), 2.0)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    frames = [np.ascontiguousarray(texture[10:250, 10 + 2 * k:330 + 2 * k]) for k in range(6)]
    tracks = follow_pair(frames, (100.0, 100.0), (200.0, 150.0))
    assert tracks.shape == (6, 2, 2)
    # the content moves left by 2 px per frame
    assert np.allclose(tracks[-1, :, 0], [100.0 - 10.0, 200.0 - 10.0], atol=0.2)
    assert np.allclose(tracks[-1, :, 1], [100.0, 150.0], atol=0.2)


# --- the Metre workflow on a recording ------------------------------------------------------------------------------
class _Recording(Sequence):
    """Frames of a camera translating right by 2 mm per frame past a textured plane at 0.25 m (static texture
    shifted by the matching 4 px per frame)."""

    def __init__(self, n: int = 8) -> None:
        super().__init__()
        self.name, self.camera = "plane", CAMERA
        rng = np.random.default_rng(3)
        texture = cv2.GaussianBlur((rng.random((480, 700)) * 255).astype(np.float32), (0, 0), 2.0)
        self._texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        self._n = n

    @property
    def timestamps_s(self) -> np.ndarray:
        return 10.0 + np.arange(self._n) / 30.0

    def _read(self, index: int, grey: bool) -> np.ndarray:
        return np.ascontiguousarray(self._texture[:, 4 * index:4 * index + 640])


def _trajectory(seq, frames) -> Trajectory:
    world_from_cam = np.tile(np.eye(4), (len(frames), 1, 1))
    world_from_cam[:, 0, 3] = 0.002 * np.asarray(frames)
    return Trajectory.from_matrices(seq.timestamps_s[list(frames)], world_from_cam)


def test_measure_along_follows_the_pair_and_the_distance_stays():
    seq = _Recording()
    points = _plane_points(np.random.default_rng(4), 0.25)  # in the first camera = the world
    result = measure_along(seq, _trajectory(seq, range(len(seq))), points, CAMERA, frame_index=1,
                           pixel_a=(200.0, 240.0), pixel_b=(440.0, 240.0), follow=4, scale_relative_sigma=0.01)
    assert result.status is MetreStatus.OK and result.stopped is None and result.followed_frames == 4
    assert [f.frame_index for f in result.frames] == [1, 2, 3, 4, 5]
    np.testing.assert_allclose(result.distances_mm(), 120.0, rtol=0.01)  # 240 px at 0.25 m, f = 500 px
    assert result.frames[-1].pixel_a[0] == pytest.approx(200.0 - 16.0, abs=0.3)  # LK followed the content
    d = result.to_dict()
    assert d["followed_frames"] == 4 and d["measurements"][0]["status"] == "ok" and d["follow_stopped"] is None


def test_measure_along_stops_where_the_camera_was_lost_or_the_sequence_ends():
    seq = _Recording()
    points = _plane_points(np.random.default_rng(4), 0.25)
    lost = measure_along(seq, _trajectory(seq, [0, 1, 2, 4]), points, CAMERA, frame_index=1,
                         pixel_a=(200.0, 240.0), pixel_b=(440.0, 240.0), follow=5)
    assert lost.status is MetreStatus.OK and lost.followed_frames == 1 and "lost the camera at frame 3" in lost.stopped
    end = measure_along(seq, _trajectory(seq, range(8)), points, CAMERA, frame_index=5, pixel_a=(200.0, 240.0),
                        pixel_b=(440.0, 240.0), follow=10)
    assert end.followed_frames == 2 and "ends at frame 7" in end.stopped


def test_measure_along_failures_are_statuses_and_caller_errors_raise():
    seq = _Recording()
    points = _plane_points(np.random.default_rng(4), 0.25)
    no_pose = measure_along(seq, _trajectory(seq, [0, 2]), points, CAMERA, frame_index=1, pixel_a=(200.0, 240.0),
                            pixel_b=(440.0, 240.0))
    assert no_pose.status is MetreStatus.NO_POSE and "frame 1" in no_pose.reason and not no_pose.frames
    sparse = measure_along(seq, _trajectory(seq, range(8)), points[:2], CAMERA, frame_index=0,
                           pixel_a=(200.0, 240.0), pixel_b=(440.0, 240.0))
    assert sparse.status is MetreStatus.NOT_MEASURABLE and "map points" in sparse.reason
    with pytest.raises(InvalidInputError, match="frame_index"):
        measure_along(seq, _trajectory(seq, range(8)), points, CAMERA, frame_index=8, pixel_a=(1, 2), pixel_b=(3, 4))
    with pytest.raises(InvalidInputError, match="follow"):
        measure_along(seq, _trajectory(seq, range(8)), points, CAMERA, frame_index=0, pixel_a=(1, 2), pixel_b=(3, 4),
                      follow=-1)


def test_the_map_scale_sigma_is_the_best_observation_s():
    assert map_scale_relative_sigma([0.05, 0.02, float("nan")]) == 0.02
    with pytest.raises(InvalidInputError, match="no metric scale"):
        map_scale_relative_sigma([])
