"""Tests for slamscale.focused_plane: which map points lie on the focused plane."""

from __future__ import annotations

import numpy as np
import pytest

from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from slamscale.focused_plane import (
    DffMetricObservation,
    ExclusionReason,
    FocusedPlaneStatus,
    select_focused_points,
)
from slamscale.focus import Roi
from slamscale.lens import ThinLens
from slamscale.scale import estimate_scale
from slamscale.sim.geometric import look_at_cam_from_world

CAMERA = PinholeCamera(640, 480, 500.0, 500.0, 319.5, 239.5)
ROI = Roi(220, 140, 200, 200)
DOF = ThinLens(5.2, 2.8).depth_of_field_mm(250.0, 0.005)


def _scene(rng, map_scale=1.0):
    """Camera at the origin (cam_from_world = I). Returns points (map units) and the id groups by construction."""
    pts, groups = {}, {}
    for i in range(10):  # on the plane at 0.25 m, inside the ROI (|x|,|y| < 0.05 m -> |px| < 100)
        pts[i] = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), 0.25])
    for i in range(10, 14):  # background inside the ROI
        pts[i] = np.array([rng.uniform(-0.04, 0.04) * 2, rng.uniform(-0.04, 0.04) * 2, 0.5])
    for i in range(14, 18):  # on the plane but outside the ROI
        pts[i] = np.array([0.12, rng.uniform(-0.04, 0.04), 0.25])
    pts[18] = np.array([0.0, 0.0, -0.3])  # behind the camera
    groups = {"plane": set(range(10)), "background": set(range(10, 14)), "outside": set(range(14, 18)), "behind": {18}}
    return {k: v * map_scale for k, v in pts.items()}, groups


def _select(points, cam_from_world=np.eye(4), distance_mm=250.0, dof=DOF, **kw):
    return select_focused_points(keyframe_id=4, cam_from_world=cam_from_world, points_world=points, camera=CAMERA,
                                 roi_px=ROI, distance_mm=distance_mm, sigma_mm=3.0, depth_of_field_mm=dof, **kw)


def test_selects_plane_points_and_explains_exclusions(rng):
    points, groups = _scene(rng)
    sel = _select(points)
    assert sel.status is FocusedPlaneStatus.OK
    assert set(sel.observation.point_ids) == groups["plane"]
    assert all(sel.excluded[i] is ExclusionReason.DEPTH_INCONSISTENT for i in groups["background"])
    assert all(sel.excluded[i] is ExclusionReason.OUTSIDE_ROI for i in groups["outside"])
    assert sel.excluded[18] is ExclusionReason.BEHIND_CAMERA
    assert sel.median_depth_map == pytest.approx(0.25)
    assert sel.observation.keyframe_id == 4 and sel.observation.depth_of_field_mm == pytest.approx(DOF)
    px = np.array(sel.observation.pixels_px)
    assert np.all((px >= [220, 140]) & (px <= [420, 340]))


def test_selection_is_scale_free_and_feeds_the_closed_form(rng):
    points, groups = _scene(rng, map_scale=2.7)  # map units = 2.7 * metres
    sel = _select(points)
    assert set(sel.observation.point_ids) == groups["plane"]
    est = estimate_scale([sel.to_scale_observation()])
    assert est.ok and est.scale == pytest.approx(1 / 2.7, rel=1e-9)


def test_moved_camera_and_swapped_pose_convention(rng):
    points, groups = _scene(rng)
    centre = np.array([0.05, -0.02, -0.1])
    cam_from_world = look_at_cam_from_world(centre, np.array([0.0, 0.0, 0.25]))
    dist = float(np.linalg.norm(np.array([0, 0, 0.25]) - centre)) * 1000
    dof = ThinLens(5.2, 2.8).depth_of_field_mm(dist, 0.005)
    sel = _select(points, cam_from_world, dist, dof)
    assert sel.ok and set(sel.observation.point_ids) <= groups["plane"] and len(sel.observation.point_ids) >= 6
    swapped = _select(points, np.linalg.inv(cam_from_world), dist, dof)  # world_from_cam passed by mistake
    assert not swapped.ok or set(swapped.observation.point_ids) != set(sel.observation.point_ids)


def test_too_few_points_and_empty_roi(rng):
    points, _ = _scene(rng)
    sel = _select({0: points[0], 10: points[10]})
    assert sel.status is FocusedPlaneStatus.TOO_FEW_POINTS and "need at least 2" in sel.reason
    assert sel.observation is None
    with pytest.raises(InvalidInputError, match="no observation"):
        sel.to_scale_observation()
    assert _select({14: points[14], 18: points[18]}).status is FocusedPlaneStatus.NO_POINTS_IN_ROI
    assert _select({}).status is FocusedPlaneStatus.NO_POINTS_IN_ROI


def test_a_reading_beyond_the_hyperfocal_distance_is_a_rejection_not_an_error(rng):
    from slamscale.lens import ThinLens

    points, _ = _scene(rng)
    lens = ThinLens(5.2, 2.8)
    far_mm = 1.5 * lens.hyperfocal_distance_mm(0.01)
    dof = lens.depth_of_field_mm(far_mm, 0.01)
    assert dof[1] == float("inf")
    sel = _select(points, distance_mm=far_mm, dof=dof)
    assert sel.status is FocusedPlaneStatus.BEYOND_HYPERFOCAL and "hyperfocal" in sel.reason
    assert sel.observation is None


def test_malformed_input(rng):
    points, _ = _scene(rng)
    with pytest.raises(InvalidInputError, match="depth_of_field_mm"):
        _select(points, dof=(300.0, 400.0))  # the focused distance (250 mm) lies outside its own depth of field
    with pytest.raises(InvalidInputError, match="roi_px"):
        select_focused_points(keyframe_id=0, cam_from_world=np.eye(4), points_world=points, camera=CAMERA,
                              roi_px=(0, 0, -5, 10), distance_mm=250, sigma_mm=3, depth_of_field_mm=DOF)
    with pytest.raises(InvalidInputError, match="cam_from_world"):
        _select(points, cam_from_world=np.eye(3))
    with pytest.raises(InvalidInputError, match="points_world"):
        _select({1: np.array([0.0, np.nan, 0.25])})


def test_observation_validation_and_point_sigma():
    o = DffMetricObservation(1, (3, 4), 250.0, 3.0, depth_of_field_mm=(240.0, 260.0), focal_length_px=500.0)
    assert o.point_sigma_mm == pytest.approx(np.hypot(3.0, 20.0 / np.sqrt(12)))
    assert o.focal_length_px == (500.0, 500.0)
    assert DffMetricObservation(1, (3, 4), 250.0, 3.0).point_sigma_mm == pytest.approx(3.0)
    with pytest.raises(InvalidInputError, match="unique"):
        DffMetricObservation(1, (3, 3), 250.0, 3.0)
    with pytest.raises(InvalidInputError, match="at least one"):
        DffMetricObservation(1, (), 250.0, 3.0)
    with pytest.raises(InvalidInputError, match="depth_of_field_mm"):
        DffMetricObservation(1, (3, 4), 250.0, 3.0, depth_of_field_mm=(260.0, 300.0))
    with pytest.raises(InvalidInputError, match="pixels_px"):
        DffMetricObservation(1, (3, 4), 250.0, 3.0, pixels_px=((1.0, 2.0),))
    with pytest.raises(InvalidInputError, match="sigma_mm"):
        DffMetricObservation(1, (3, 4), 250.0, 0.0)


def test_on_a_metric_map_the_plane_is_found_by_absolute_depth():
    """The AF window holds a near object (0.15 m, most of the points) and the background (0.30 m); the lens focused
    on the background. The scale-free test takes the window's median (the object) for the focused plane; on a
    metric map the absolute test ties the reading to the background points."""
    cam = PinholeCamera(640, 480, 500.0, 500.0, 319.5, 239.5)
    rng = np.random.default_rng(2)
    px = np.column_stack([rng.uniform(250, 390, 60), rng.uniform(190, 290, 60)])
    depth = np.where(np.arange(60) < 40, 0.15, 0.30)
    points = {i: p for i, p in enumerate(cam.unproject(px, depth))}
    lens = ThinLens(5.2, 2.8)
    kw = dict(keyframe_id=0, cam_from_world=np.eye(4), points_world=points, camera=cam, roi_px=Roi(240, 180, 160, 120),
              distance_mm=300.0, sigma_mm=3.0, depth_of_field_mm=lens.depth_of_field_mm(300.0, 0.005))
    relative = select_focused_points(**kw)
    assert relative.ok and set(relative.observation.point_ids) == set(range(40))  # the median's plane
    absolute = select_focused_points(**kw, metres_per_map_unit=1.0)
    assert absolute.ok and set(absolute.observation.point_ids) == set(range(40, 60))
    # a map whose scale is 15 % off still ties the reading to the background, by its own depths: the reading can
    # then correct the map's scale (it is not limited to confirming it)
    off = select_focused_points(**kw, metres_per_map_unit=0.85)
    assert off.ok and set(off.observation.point_ids) == set(range(40, 60))
    # a map off by a factor 2 has nothing near the reading: nothing to tie it to
    far_off = select_focused_points(**kw, metres_per_map_unit=0.5)
    assert not far_off.ok and far_off.status is FocusedPlaneStatus.TOO_FEW_POINTS
