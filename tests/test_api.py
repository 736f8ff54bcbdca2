"""The plug-in API: a host's keyframes -> ScaleEstimate, GTSAM factors, and a metric pycolmap Reconstruction.

These double as the README's API examples (the same calls, on a synthetic host map)."""

from __future__ import annotations

import numpy as np
import pytest

from slamscale.api import FocusedKeyframe, dff_factors, estimate_metric_scale, metric_reconstruction
from slamscale.camera import PinholeCamera
from slamscale.camera_api import AfState, CalibrationLevel, FocusReading
from slamscale.calibration import LinearDioptreModel
from slamscale.focus import Roi
from slamscale.lens import ThinLens
from slamscale.scale import ScaleStatus

CAMERA = PinholeCamera(640, 480, 600.0, 600.0, 319.5, 239.5)
LENS = ThinLens(5.2, 2.8)
ROI = Roi(240, 180, 160, 120)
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


# --- the API contract: expected failures are statuses, one bad keyframe does not lose the batch ------------------
def _dioptres(value: float) -> FocusReading:
    return FocusReading.from_camera2(value, CalibrationLevel.CALIBRATED)


@pytest.mark.parametrize("bad_reading, status", [
    (_dioptres(0.0), "reading_rejected"),  # focus at infinity: no distance
    (_dioptres(250.0), "reading_rejected"),  # 4 mm: beyond any lens's near focus (outside the physical range)
    (FocusReading.from_v4l2_focus_absolute(5000), "reading_rejected"),  # outside the N900 calibration
    (FocusReading.from_v4l2_focus_absolute(227), "reading_rejected"),  # the N900's infinity position
    (_dioptres(0.2), "beyond_hyperfocal"),  # 5 m: the depth of field reaches infinity
])
def test_a_batch_with_a_rejected_keyframe_still_uses_the_good_ones(bad_reading, status):
    rng = np.random.default_rng(5)
    true_scale = 0.8
    points = _host_map(rng, true_scale)
    good = [FocusedKeyframe(k, np.eye(4), points, _reading_at(200.0)) for k in range(3)]
    bad = FocusedKeyframe(42, np.eye(4), points, bad_reading)
    model = None if bad_reading.has_physical_unit else N900
    if model is None:  # the good ones in the same unit as the bad one
        good = [FocusedKeyframe(k, np.eye(4), points, _dioptres(5.0)) for k in range(3)]
    est = estimate_metric_scale(good + [bad], camera=CAMERA, lens=LENS, roi_px=ROI, model=model, position_sigma=None)
    assert est.status is ScaleStatus.OK, est.reason
    assert est.scale == pytest.approx(true_scale, rel=0.01)  # 5 D is 200 mm too
    assert est.observations_used == (0, 1, 2)
    assert 42 in est.observations_rejected and est.rejection_reasons[42].startswith(status + ":")


def test_every_keyframe_rejected_is_a_status_with_every_reason():
    rng = np.random.default_rng(6)
    points = _host_map(rng, 1.0)
    kfs = [FocusedKeyframe(k, np.eye(4), points, _dioptres(0.0)) for k in (3, 4)]
    est = estimate_metric_scale(kfs, camera=CAMERA, lens=LENS, roi_px=ROI)
    assert est.status is ScaleStatus.NO_OBSERVATIONS and "keyframe 3" in est.reason and "keyframe 4" in est.reason
    assert set(est.rejection_reasons) == {3, 4} and np.isnan(est.scale)
    empty = estimate_metric_scale([FocusedKeyframe(0, np.eye(4), {}, _dioptres(5.0))], camera=CAMERA, lens=LENS,
                                  roi_px=ROI)
    assert empty.status is ScaleStatus.TOO_FEW_POINTS and empty.rejection_reasons[0].startswith("no_points_in_roi")
    assert estimate_metric_scale([], camera=CAMERA, lens=LENS, roi_px=ROI).status is ScaleStatus.NO_OBSERVATIONS


def test_select_for_keyframe_statuses():
    from slamscale.api import select_for_keyframe
    from slamscale.focused_plane import FocusedPlaneStatus

    rng = np.random.default_rng(7)
    points = _host_map(rng, 1.0)
    ok = select_for_keyframe(FocusedKeyframe(0, np.eye(4), points, _dioptres(5.0)), camera=CAMERA, lens=LENS,
                             roi_px=ROI)
    assert ok.status is FocusedPlaneStatus.OK and ok.observation.distance_mm == pytest.approx(200.0)
    far = select_for_keyframe(FocusedKeyframe(0, np.eye(4), points, _dioptres(0.0)), camera=CAMERA, lens=LENS,
                              roi_px=ROI)
    assert far.status is FocusedPlaneStatus.READING_REJECTED and "infinity" in far.reason
    few = select_for_keyframe(FocusedKeyframe(0, np.eye(4), dict(list(points.items())[:2]), _dioptres(5.0)),
                              camera=CAMERA, lens=LENS, roi_px=ROI)
    assert few.status in (FocusedPlaneStatus.NO_POINTS_IN_ROI, FocusedPlaneStatus.TOO_FEW_POINTS) and few.reason


def test_dff_factors_of_a_rejected_keyframe_are_none():
    rng = np.random.default_rng(8)
    kf = FocusedKeyframe(0, np.eye(4), _host_map(rng, 1.0), _dioptres(0.0))
    assert dff_factors(kf, camera=CAMERA, lens=LENS, roi_px=ROI, pose_key=int, point_key=int) == []


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(roi_px=(240, 180, 160, 120)), "InvalidInputError", "Roi"),  # one ROI type
    (dict(camera=None), "InvalidInputError", "camera"),
    (dict(model=None, reading=FocusReading.from_v4l2_focus_absolute(300)), "CalibrationError", "calibration model"),
])
def test_caller_errors_raise(kwargs, error, match):
    import slamscale.errors as errors

    rng = np.random.default_rng(9)
    reading = kwargs.pop("reading", _dioptres(5.0))
    call = dict(camera=CAMERA, lens=LENS, roi_px=ROI, model=None)
    call.update(kwargs)
    with pytest.raises(getattr(errors, error), match=match):
        estimate_metric_scale([FocusedKeyframe(0, np.eye(4), _host_map(rng, 1.0), reading)], **call)


def test_keyframes_with_their_own_camera_and_window():
    rng = np.random.default_rng(10)
    true_scale = 0.5
    points = _host_map(rng, true_scale)
    half = PinholeCamera(320, 240, 300.0, 300.0, 159.5, 119.5)  # the same view at half resolution
    kfs = [FocusedKeyframe(0, np.eye(4), points, _reading_at(200.0)),
           FocusedKeyframe(1, np.eye(4), points, _reading_at(200.0), camera=half, roi_px=Roi(120, 90, 80, 60))]
    est = estimate_metric_scale(kfs, camera=CAMERA, lens=LENS, roi_px=ROI, model=N900)
    assert est.status is ScaleStatus.OK and est.observations_used == (0, 1)
    assert est.scale == pytest.approx(true_scale, rel=0.01)
    # the keyframe's own window in its own camera: the same centre quarter of the view, so about the same points
    one = estimate_metric_scale(kfs[:1], camera=CAMERA, lens=LENS, roi_px=ROI, model=N900)
    assert abs(est.n_points - 2 * one.n_points) <= 0.1 * est.n_points
