"""The plug-in API: a host's keyframes -> ScaleEstimate, GTSAM factors, and a metric pycolmap Reconstruction.

These double as the README's API examples (the same calls, on a synthetic host map)."""

from __future__ import annotations

import numpy as np
import pytest

from slamscale.api import FocusedKeyframe, dff_factors, estimate_metric_scale, metric_reconstruction
from slamscale.camera import PinholeCamera
from slamscale.camera_api import AfState, CalibrationLevel, FocusReading
from slamscale.calibration import LinearDioptreModel
from slamscale.lens import ThinLens
from slamscale.scale import ScaleStatus

CAMERA = PinholeCamera(640, 480, 600.0, 600.0, 319.5, 239.5)
LENS = ThinLens(5.2, 2.8)
ROI = (240.0, 180.0, 160.0, 120.0)
N900 = LinearDioptreModel.fcam_n900()


def _host_map(rng, true_scale: float, plane_depth_m: float = 0.2, n: int = 400):
    """A host map in its own units (metres / true_scale): a table plane at plane_depth_m in front of keyframe 0."""
    px = np.column_stack([rng.uniform(0, 639, n), rng.uniform(0, 479, n)])
    points_metric = CAMERA.unproject(px, plane_depth_m)
    return {i: p / true_scale for i, p in enumerate(points_metric)}


def _reading_at(distance_mm: float) -> FocusReading:
    return FocusReading.from_v4l2_focus_absolute(int(round(N900.lens_position(distance_mm))), af_state=AfState.LOCKED)


def test_estimate_metric_scale_for_a_host_map():
    rng = np.random.default_rng(0)
    true_scale = 0.37  # metres per host map unit
    points = _host_map(rng, true_scale)
    kf = FocusedKeyframe(0, np.eye(4), points, _reading_at(200.0))
    est = estimate_metric_scale([kf], camera=CAMERA, lens=LENS, roi_px=ROI, model=N900, position_sigma=0.5)
    assert est.status is ScaleStatus.OK
    assert est.scale == pytest.approx(true_scale, rel=0.01)  # the reading is quantised to a whole tick (~0.6 %)
    assert 0 < est.relative_sigma < 0.05
    assert len(est.point_ids_used) >= 3
    # convention: metric = scale * map units; the inverse would be off by a factor ~7
    assert abs(est.scale - 1 / true_scale) > 1.0


def test_a_wrong_reading_among_several_is_rejected():
    rng = np.random.default_rng(1)
    true_scale = 2.5
    points = _host_map(rng, true_scale)
    good = [FocusedKeyframe(k, np.eye(4), points, _reading_at(200.0)) for k in range(3)]
    bad = FocusedKeyframe(9, np.eye(4), points, _reading_at(320.0))
    est = estimate_metric_scale(good + [bad], camera=CAMERA, lens=LENS, roi_px=ROI, model=N900,
                                position_sigma=0.5)
    assert est.status is ScaleStatus.OK
    assert est.scale == pytest.approx(true_scale, rel=0.01)
    assert 9 in est.observations_rejected


def test_no_points_in_the_window_is_a_status():
    points = {0: np.array([5.0, 5.0, 1.0])}
    est = estimate_metric_scale([FocusedKeyframe(0, np.eye(4), points, _reading_at(200.0))], camera=CAMERA,
                                lens=LENS, roi_px=ROI, model=N900)
    assert est.status is not ScaleStatus.OK and est.reason


def test_unitless_reading_without_model_is_a_clear_error():
    from slamscale.errors import CalibrationError

    kf = FocusedKeyframe(0, np.eye(4), {}, _reading_at(200.0))
    with pytest.raises(CalibrationError):
        estimate_metric_scale([kf], camera=CAMERA, lens=LENS, roi_px=ROI)


def test_calibrated_camera2_dioptres_need_no_model():
    rng = np.random.default_rng(2)
    points = _host_map(rng, 1.0)
    reading = FocusReading.from_camera2(5.0, CalibrationLevel.CALIBRATED)
    est = estimate_metric_scale([FocusedKeyframe(0, np.eye(4), points, reading)], camera=CAMERA, lens=LENS,
                                roi_px=ROI)
    assert est.status is ScaleStatus.OK and est.scale == pytest.approx(1.0, rel=1e-6)


def test_dff_factors_pull_a_gtsam_graph_to_metric_scale():
    import gtsam

    from slamscale.factors import pose3_from_cam_from_world

    rng = np.random.default_rng(3)
    true_scale = 0.5
    points = _host_map(rng, true_scale, n=200)
    kf = FocusedKeyframe(0, np.eye(4), points, _reading_at(200.0))
    X = lambda k: gtsam.symbol("x", k)  # noqa: E731
    L = lambda p: gtsam.symbol("l", p)  # noqa: E731
    factors = dff_factors(kf, camera=CAMERA, lens=LENS, roi_px=ROI, pose_key=X, point_key=L, model=N900,
                          position_sigma=0.5)
    assert len(factors) >= 3
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(X(0), pose3_from_cam_from_world(np.eye(4)), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    values.insert(X(0), pose3_from_cam_from_world(np.eye(4)))
    for f in factors:
        graph.add(f)
    for key in {k for f in factors for k in f.keys() if k != X(0)}:
        pid = gtsam.Symbol(key).index()
        values.insert(key, gtsam.Point3(*points[pid]))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    z = np.median([result.atPoint3(k)[2] for k in values.keys() if k != X(0)])
    assert z == pytest.approx(0.2, rel=0.01)


def test_metric_pycolmap_reconstruction():
    pycolmap = pytest.importorskip("pycolmap")
    rng = np.random.default_rng(4)
    true_scale = 0.25
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=640, height=480,
                                                    params=[600.0, 600.0, 319.5, 239.5], camera_id=1))
    points = _host_map(rng, true_scale, n=150)
    ids = {}
    for pid, p in points.items():
        ids[pid] = rec.add_point3D(p, pycolmap.Track(), np.zeros(3, dtype=np.uint8))
    image = pycolmap.Image(name="focused.png", keypoints=CAMERA.project(np.stack([points[p] for p in points])),
                           camera_id=1, image_id=1)
    rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
    for idx, pid in enumerate(points):
        rec.add_observation(ids[pid], pycolmap.TrackElement(1, idx))
    metric, est = metric_reconstruction(rec, {"focused.png": _reading_at(200.0)}, lens=LENS, model=N900,
                                        position_sigma=0.5)
    assert est.status is ScaleStatus.OK
    assert est.scale == pytest.approx(true_scale, rel=0.01)
    z = np.median([p.xyz[2] for p in metric.points3D.values()])
    assert z == pytest.approx(0.2, rel=0.01)
    # the input is left as it was
    assert np.median([p.xyz[2] for p in rec.points3D.values()]) == pytest.approx(0.2 / true_scale, rel=1e-9)
