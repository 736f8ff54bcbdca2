"""Tests for slamscale.factors: conventions, analytic Jacobians vs numerical, scale recovery, robustness."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

from slamscale.errors import InvalidInputError
from slamscale.factors import (
    DffMetricObservation,
    RobustKernel,
    cam_from_world_from_pose3,
    factors_for_observation,
    focused_depth_error,
    focused_depth_factor,
    metres_from_mm,
    metric_distance_between_pixels_m,
    pose3_from_cam_from_world,
    two_point_distance_error,
    two_point_distance_factor,
    two_point_factors_for_observation,
)
from slamscale.sim.geometric import rotation_from_axis_angle


def _random_pose(rng) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(rotation_from_axis_angle(rng.normal(0, 1.0, 3))), rng.normal(0, 2.0, 3))


def _cam_from_world(rng) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rotation_from_axis_angle(rng.normal(0, 0.5, 3))
    t[:3, 3] = rng.normal(0, 1.0, 3)
    return t


def test_pose_conversion_round_trip_and_direction(rng):
    cfw = _cam_from_world(rng)
    pose = pose3_from_cam_from_world(cfw)
    np.testing.assert_allclose(cam_from_world_from_pose3(pose), cfw, atol=1e-12)
    point = rng.normal(0, 1, 3)
    depth_cv = (cfw[:3, :3] @ point + cfw[:3, 3])[2]
    assert focused_depth_error(pose, point, 1.0)[0] + 1.0 == pytest.approx(depth_cv, abs=1e-12)
    # convention test: feeding cam_from_world straight into a Pose3 (i.e. swapping directions) gives another depth
    swapped = gtsam.Pose3(cfw)
    assert abs(focused_depth_error(swapped, point, 1.0)[0] + 1.0 - depth_cv) > 1e-3


def test_pose_conversion_rejects_non_rigid():
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(InvalidInputError, match="rigid"):
        pose3_from_cam_from_world(bad)
    with pytest.raises(InvalidInputError, match="shape"):
        pose3_from_cam_from_world(np.eye(3))


def test_metres_from_mm():
    assert metres_from_mm(250.0) == pytest.approx(0.25)


@pytest.mark.parametrize("seed", range(5))
def test_depth_jacobians_match_numerical(seed):
    rng = np.random.default_rng(seed)
    pose = _random_pose(rng)
    point = rng.normal(0, 2.0, 3)
    h = [None, None]
    focused_depth_error(pose, point, 0.3, h)
    f = lambda x, p: focused_depth_error(x, p, 0.3)  # noqa: E731
    np.testing.assert_allclose(h[0], numericalDerivative21(f, pose, point), atol=1e-7)
    np.testing.assert_allclose(h[1], numericalDerivative22(f, pose, point), atol=1e-7)


@pytest.mark.parametrize("seed", range(5))
def test_two_point_jacobians_match_numerical(seed):
    rng = np.random.default_rng(100 + seed)
    a, b = rng.normal(0, 1, 3), rng.normal(0, 1, 3)
    h = [None, None]
    two_point_distance_error(a, b, 0.1, h)
    f = lambda x, y: two_point_distance_error(x, y, 0.1)  # noqa: E731
    np.testing.assert_allclose(h[0], numericalDerivative21(f, a, b), atol=1e-7)
    np.testing.assert_allclose(h[1], numericalDerivative22(f, a, b), atol=1e-7)


def test_custom_factor_linearises_with_analytic_jacobians(rng):
    pose, point = _random_pose(rng), rng.normal(0, 2, 3)
    factor = focused_depth_factor(1, 2, 0.4, 0.01, robust=False)
    values = gtsam.Values()
    values.insert(1, pose)
    values.insert(2, point)
    a, b = factor.linearize(values).jacobian()
    f = lambda x, p: focused_depth_error(x, p, 0.4)  # noqa: E731
    numeric = np.hstack([numericalDerivative21(f, pose, point), numericalDerivative22(f, pose, point)]) / 0.01
    np.testing.assert_allclose(a, numeric, atol=1e-5)
    np.testing.assert_allclose(b, -focused_depth_error(pose, point, 0.4) / 0.01, atol=1e-9)


def test_metric_distance_between_pixels_matches_geometry():
    fx = 500.0
    u_mm = 250.0
    pa_cam, pb_cam = np.array([0.01, -0.02, 0.25]), np.array([-0.03, 0.015, 0.25])
    px = lambda p: (fx * p[0] / p[2] + 320, fx * p[1] / p[2] + 240)  # noqa: E731
    d = metric_distance_between_pixels_m(px(pa_cam), px(pb_cam), u_mm, fx)
    assert d == pytest.approx(np.linalg.norm(pa_cam - pb_cam), rel=1e-12)
    # eq. (2) with the field of view: s = u tan(fov/2) / h'  (h' half the image height in px)
    height_px = 480
    fov = 2 * np.arctan(height_px / 2 / fx)
    s_mm_per_px = u_mm * np.tan(fov / 2) / (height_px / 2)
    assert metric_distance_between_pixels_m((0, 0), (0, 100), u_mm, fx) == pytest.approx(s_mm_per_px * 100 / 1000)
    with pytest.raises(InvalidInputError):
        metric_distance_between_pixels_m((0, 0), (0, 1), 250.0, (500.0, -1.0))


def test_factor_inputs_are_checked():
    with pytest.raises(InvalidInputError, match="depth_m"):
        focused_depth_factor(1, 2, -0.3, 0.01)
    with pytest.raises(InvalidInputError, match="sigma"):
        focused_depth_factor(1, 2, 0.3, float("nan"))
    with pytest.raises(InvalidInputError, match="kernel"):
        two_point_distance_factor(1, 2, 0.3, 0.01, kernel="tukeyish")
    with pytest.raises(InvalidInputError, match="DffMetricObservation"):
        factors_for_observation("not an observation", int, int)


def test_factors_for_observation_one_per_point_with_combined_sigma():
    obs = DffMetricObservation(keyframe_id=3, point_ids=(5, 7, 9), distance_mm=250.0, sigma_mm=3.0,
                               depth_of_field_mm=(240.0, 260.0))
    factors = factors_for_observation(obs, lambda k: gtsam.symbol("x", k), lambda p: gtsam.symbol("l", p),
                                      robust=False)
    assert len(factors) == 3
    assert [gtsam.Symbol(f.keys()[1]).index() for f in factors] == [5, 7, 9]
    sigma_m = np.hypot(np.sqrt(3) * 3.0, 20.0 / np.sqrt(12.0)) / 1000
    assert factors[0].noiseModel().sigmas()[0] == pytest.approx(sigma_m)


def _scale_scene(rng, n_points=30):
    """Two metric cameras (world_from_cam), points at ~0.25 m; returns (poses, points)."""
    poses = [gtsam.Pose3(), gtsam.Pose3(gtsam.Rot3(rotation_from_axis_angle([0, -0.2, 0])), np.array([0.08, 0.0, 0.01]))]
    points = np.column_stack([rng.uniform(-0.08, 0.08, n_points), rng.uniform(-0.06, 0.06, n_points),
                              rng.uniform(0.22, 0.3, n_points)])
    return poses, points


def _solve_with_dff(rng, depth_errors_m, robust=True, kernel=RobustKernel.HUBER, map_scale=0.37):
    """Projection factors (noise-free) + a first-pose prior + depth factors in camera 0; initial map at map_scale.
    Returns the recovered scale (estimate / truth)."""
    poses, points = _scale_scene(rng)
    cal = gtsam.Cal3_S2(500, 500, 0, 320, 240)
    pix = gtsam.noiseModel.Isotropic.Sigma(2, 0.5)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(gtsam.symbol("x", 0), poses[0], gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    values = gtsam.Values()
    for k, pose in enumerate(poses):
        cam = gtsam.PinholeCameraCal3_S2(pose, cal)
        values.insert(gtsam.symbol("x", k), gtsam.Pose3(pose.rotation(), pose.translation() * map_scale))
        for j, p in enumerate(points):
            graph.add(gtsam.GenericProjectionFactorCal3_S2(cam.project(p), pix, gtsam.symbol("x", k),
                                                           gtsam.symbol("l", j), cal))
    for j, p in enumerate(points):
        values.insert(gtsam.symbol("l", j), p * map_scale * (1 + rng.normal(0, 0.01)))
    for j, err in enumerate(depth_errors_m):
        graph.add(focused_depth_factor(gtsam.symbol("x", 0), gtsam.symbol("l", j), points[j][2] + err, 0.002,
                                       robust=robust, kernel=kernel))
    params = gtsam.LevenbergMarquardtParams()
    params.setlambdaUpperBound(1e12)  # the default (1e5) gives up on the 0.37 -> 1 scale move with an outlier
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    est = np.array([result.atPoint3(gtsam.symbol("l", j)) for j in range(len(points))])
    return float(np.sum(est * points) / np.sum(points * points))


def test_depth_factors_recover_known_scale_noise_free(rng):
    assert _solve_with_dff(rng, [0.0] * 5) == pytest.approx(1.0, abs=1e-5)


def test_one_wrong_autofocus_reading_is_down_weighted():
    errors = [0.0] * 7 + [0.08]  # one reading 8 cm (about 30 %) wrong among eight
    plain = _solve_with_dff(np.random.default_rng(7), errors, robust=False)
    huber = _solve_with_dff(np.random.default_rng(7), errors, robust=True, kernel=RobustKernel.HUBER)
    cauchy = _solve_with_dff(np.random.default_rng(7), errors, robust=True, kernel=RobustKernel.CAUCHY)
    assert abs(plain - 1) > 0.02  # the outlier does hurt a least-squares fit (measured 2.9 %)
    assert abs(huber - 1) < 0.005  # measured 0.13 %
    assert abs(cauchy - 1) < abs(huber - 1)


def test_two_point_factors_recover_scale(rng):
    poses, points = _scale_scene(rng)
    plane = points.copy()
    plane[:, 2] = 0.25
    px = plane[:, :2] / 0.25 * 500 + [320, 240]
    obs = DffMetricObservation(keyframe_id=0, point_ids=(0, 1, 2, 3), distance_mm=250.0, sigma_mm=1.0,
                               pixels_px=tuple(map(tuple, px[:4])), focal_length_px=(500.0, 500.0))
    factors = two_point_factors_for_observation(obs, lambda p: p, pixel_sigma_px=0.1)
    assert len(factors) == 3
    truth, shrunk = gtsam.Values(), gtsam.Values()
    for j in range(4):
        truth.insert(j, plane[j])
        shrunk.insert(j, plane[j] * 0.37)
    for i, f in enumerate(factors):
        d = np.linalg.norm(plane[i] - plane[i + 1])
        assert f.unwhitenedError(truth)[0] == pytest.approx(0.0, abs=1e-12)
        assert f.unwhitenedError(shrunk)[0] == pytest.approx((0.37 - 1.0) * d, rel=1e-9)
    with pytest.raises(InvalidInputError, match="pixels_px"):
        two_point_factors_for_observation(DffMetricObservation(0, (1, 2), 250.0, 1.0), lambda p: p)
