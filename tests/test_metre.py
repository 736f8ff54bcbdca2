"""Metre: distances between two pixels on a metric map, and following the pair with pyramidal LK."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from slamscale.metre import MeasureStatus, follow_pair, measure_distance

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
