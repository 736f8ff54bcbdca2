"""Whole simulated sessions (AF hunt, lock, refocus, written format) and focus synthesis for real keyframes."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from conftest import shared_path
from slamscale.camera_api import AfState, FocusUnit
from slamscale.errors import InvalidInputError
from slamscale.focus import Roi
from slamscale.sequences.session import read_session
from slamscale.sim.actuator import ActuatorImperfections, ActuatorUnit
from slamscale.sim.cameras import nokia_n900
from slamscale.calibration import LinearDioptreModel, ThinLensActuatorModel
from slamscale.dff_experiment.unit_calibration import UnitCalibrationConfig, calibrate_unit, use_position_sigma
from slamscale.errors import CalibrationError, DataFormatError
from slamscale.sequences.session import SessionWriter
from slamscale.sim.actuator import make_units
from slamscale.sim.defocus import SensorNoise
from slamscale.session_sim import FocusCalibration, SessionSimConfig, af_window, module_camera, simulate_session
from slamscale.sim.keyframe_focus import KeyframeFocusStatus, synthesize_focus_at_keyframe
from slamscale.trajectory import Trajectory

IDEAL = SessionSimConfig(realistic_actuator=False, focus_calibration=FocusCalibration.PUBLISHED)
PUBLISHED = SessionSimConfig(focus_calibration=FocusCalibration.PUBLISHED)
QUICK_UNIT_CAL = SessionSimConfig(calibration_distances_mm=(90.0, 250.0), calibration_repetitions=1,
                                  calibration_roi_px=(192, 144))


def _static_then_step(distances_m: list[float], seconds_each: float, fps: float = 30.0) -> Trajectory:
    """Camera looking straight down at the box-free centre of the table, at each height in turn."""
    mats, n = [], int(round(seconds_each * fps))
    for h in distances_m:
        wfc = np.eye(4)
        wfc[:3, :3] = np.diag([1.0, -1.0, -1.0])
        wfc[:3, 3] = (0.0, 0.0, h)
        mats += [wfc] * n
    return Trajectory.from_matrices(np.arange(len(mats)) / fps, np.stack(mats))


def test_n900_camera_is_640x480():
    camera, pitch_mm = module_camera(nokia_n900())
    assert (camera.width_px, camera.height_px) == (640, 480)
    assert pitch_mm == pytest.approx(nokia_n900().sensor.width_mm / 640)
    assert camera.fx_px == pytest.approx(5.2 / pitch_mm)


def test_af_window_is_the_native_pitch_crop_behind_the_roi():
    module = nokia_n900()
    camera, pitch_mm = module_camera(module)
    roi, win, native_pitch_mm = af_window(module, camera, 0.25)
    assert roi.as_tuple() == (240, 180, 160, 120)
    scale = module.sensor.width_px / 640
    assert native_pitch_mm == pytest.approx(module.sensor.pixel_pitch_mm) == pytest.approx(pitch_mm / scale)
    assert (win.width_px, win.height_px) == (round(160 * scale), round(120 * scale))
    assert win.fx_px == pytest.approx(camera.fx_px * scale) and win.fy_px == pytest.approx(camera.fy_px * scale)
    # the ray through the frame's centre lands on the window's centre; the ROI's edges on the window's edges
    ray = camera.unproject(np.array([[camera.cx_px, camera.cy_px]]), 0.3)
    np.testing.assert_allclose(win.project(ray)[0], [(win.width_px - 1) / 2, (win.height_px - 1) / 2], atol=1e-9)
    corner = camera.unproject(np.array([[roi.x - 0.5, roi.y - 0.5]]), 0.3)
    np.testing.assert_allclose(win.project(corner)[0], [-0.5, -0.5], atol=0.3)  # sizes rounded to whole pixels
    far = camera.unproject(np.array([[roi.x + roi.width - 0.5, roi.y + roi.height - 0.5]]), 0.3)
    np.testing.assert_allclose(win.project(far)[0], [win.width_px - 0.5, win.height_px - 0.5], atol=0.3)


def test_published_calibration_is_the_fcam_map():
    model = nokia_n900().published_calibration()
    assert model == LinearDioptreModel.fcam_n900()
    assert model.dioptres(227.0 + 100.0) == pytest.approx(3.15)


def test_session_reads_back_with_ground_truth(tmp_path):
    out = tmp_path / "s"
    summary = simulate_session(out, trajectory="orbit", duration_s=2.0, seed=2, config=QUICK_UNIT_CAL)
    assert summary.n_frames == 61
    seq = read_session(out)
    assert len(seq) == 61
    np.testing.assert_allclose(seq.timestamps_s, np.arange(61) / 30.0, atol=1e-12)
    gt = seq.groundtruth
    assert gt is not None and len(gt) == 61
    depth = seq.depth_m(30)
    assert depth.shape == (480, 640) and 0.08 < np.median(depth) < 0.5
    # the ground truth pose and depth agree: the table point seen at the centre pixel lies on z = 0
    wfc = seq.groundtruth_world_from_cam(30)
    ray = wfc[:3, :3] @ np.array([(320 - seq.camera.cx_px) / seq.camera.fx_px,
                                  (240 - seq.camera.cy_px) / seq.camera.fy_px, 1.0])
    point = wfc[:3, 3] + depth[240, 320] * ray
    assert abs(point[2]) < 1e-3 or point[2] > 0.04  # the table, or the top of a box
    states = [seq.focus(i).af_state for i in range(len(seq))]
    assert states[0] is AfState.SCANNING and AfState.LOCKED in states
    assert seq.focus(0).unit is FocusUnit.MOTOR_COUNT
    assert summary.n_scanning_frames == states.count(AfState.SCANNING)
    assert seq.lens is not None and seq.lens.focal_length_mm == pytest.approx(5.2)
    # AF statistics: a figure of merit every frame, the window, the unit's calibration and the focus truth
    foms = [seq.focus_fom(i) for i in range(len(seq))]
    assert all(f is not None and f > 0 for f in foms)
    assert seq.focus_setup.af_roi == summary.af_roi and seq.focus_setup.af_roi.as_tuple() == (240, 180, 160, 120)
    assert isinstance(seq.focus_setup.calibration, ThinLensActuatorModel) and summary.focus_calibration is FocusCalibration.PER_UNIT
    # the calibration measured the unit's hysteresis (3 units) and gravity sag (5 units per sin(pitch)); the sigma
    # is the model's residual after compensating them (the compensation's own sigma is added per reading)
    assert seq.focus_setup.calibration_sigma == pytest.approx(summary.focus_calibration_sigma)
    assert 0.0 < seq.focus_setup.calibration_sigma < 2.0
    comp = seq.focus_setup.compensation
    assert abs(comp.hysteresis_units - 3.0) < 1.0 and abs(comp.gravity_units_per_sin_pitch - 5.0) < 1.5
    # the IMU pitch: the ground truth's optical-axis elevation within a few 0.5-degree sigmas
    true_pitch = np.degrees(np.arcsin(seq.groundtruth_world_from_cam(30)[2, 2]))
    assert seq.pitch_deg(30) == pytest.approx(true_pitch, abs=2.5) and true_pitch < -30.0
    truth = seq.focus_truth
    assert truth.lock_frames == summary.lock_frames and truth.lock_positions == summary.lock_positions
    np.testing.assert_allclose(truth.lock_true_focus_distance_mm, summary.lock_true_focus_distance_mm)
    np.testing.assert_allclose(truth.lock_centre_distance_mm, summary.lock_centre_distance_mm)
    assert len(truth.frame_true_focus_distance_mm) == len(truth.frame_centre_distance_mm) == 61
    k = summary.lock_frames[0]
    assert truth.frame_true_focus_distance_mm[k] == pytest.approx(summary.lock_true_focus_distance_mm[0])
    assert seq.focus(k).value == summary.lock_positions[0] and seq.focus(k).af_state is AfState.LOCKED
    # the centre distance agrees with the recorded depth map's median in the AF window
    np.testing.assert_allclose(np.median(seq.focus_setup.af_roi.crop(seq.depth_m(30))) * 1000.0,
                               truth.frame_centre_distance_mm[30], rtol=0.01)


def test_af_locks_near_the_centre_depth(tmp_path):
    traj = _static_then_step([0.2], 1.5)
    summary = simulate_session(tmp_path / "s", trajectory=traj, seed=3, config=IDEAL)
    assert summary.n_hunts == 1 and len(summary.lock_positions) == 1
    u = summary.lock_true_focus_distance_mm[0]
    assert summary.lock_centre_distance_mm[0] == pytest.approx(200.0, abs=0.5)
    # AF statistics at the native pitch: within the module's DoF (2 native pixels: 184-219 mm), not just the
    # 640-px frame's (~170-242 mm)
    near, far = nokia_n900().depth_of_field_mm(200.0)
    assert near <= u <= far, (u, near, far)


def test_refocus_when_the_distance_changes(tmp_path):
    traj = _static_then_step([0.2, 0.12], 1.5)
    summary = simulate_session(tmp_path / "s", trajectory=traj, seed=4, config=IDEAL)
    assert summary.n_hunts == 2 and len(summary.lock_positions) == 2
    assert summary.lock_frames[1] > 45  # after the step at frame 45
    u2 = summary.lock_true_focus_distance_mm[1]
    near, far = nokia_n900().depth_of_field_mm(120.0)
    assert near <= u2 <= far, (u2, near, far)
    assert summary.lock_positions[1] > summary.lock_positions[0]  # closer focus = larger VCM code
    seq = read_session(tmp_path / "s")
    states = [seq.focus(i).af_state for i in range(len(seq))]
    assert AfState.SCANNING in states[46:]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_af_lock_within_the_module_dof_on_a_planar_session(tmp_path, seed):
    """Fronto-parallel table at ~0.2 m, the realistic actuator, the camera swaying during the hunt."""
    summary = simulate_session(tmp_path / "s", trajectory="planar", duration_s=1.0, seed=seed, config=PUBLISHED)
    assert len(summary.lock_true_focus_distance_mm) >= 1
    for u, centre in zip(summary.lock_true_focus_distance_mm, summary.lock_centre_distance_mm):
        assert 190.0 < centre < 215.0
        near, far = nokia_n900().depth_of_field_mm(centre)
        assert near <= u <= far, (u, centre, near, far)


def test_session_rejects_bad_input(tmp_path):
    with pytest.raises(InvalidInputError, match="camera module"):
        simulate_session(tmp_path / "a", trajectory="orbit", duration_s=0.2, module="nikon")
    (tmp_path / "exists").mkdir()
    with pytest.raises(InvalidInputError, match="already exists"):
        simulate_session(tmp_path / "exists", trajectory="orbit", duration_s=0.2)
    with pytest.raises(InvalidInputError, match="roi_fraction"):
        SessionSimConfig(roi_fraction=0.0)
    with pytest.raises(InvalidInputError, match="focus_calibration"):
        SessionSimConfig(focus_calibration="per-unit")  # a string is not the enum


# --- the session's calibration ------------------------------------------------------------------------------


def test_published_and_per_unit_sessions_differ_only_in_the_calibration(tmp_path):
    traj = _static_then_step([0.2], 0.4)
    a = simulate_session(tmp_path / "a", trajectory=traj, seed=5, config=PUBLISHED)
    b = simulate_session(tmp_path / "b", trajectory=traj, seed=5, config=QUICK_UNIT_CAL)
    assert (tmp_path / "a" / "frames.csv").read_text() == (tmp_path / "b" / "frames.csv").read_text()
    assert a.lock_positions == b.lock_positions
    pub, unit = read_session(tmp_path / "a"), read_session(tmp_path / "b")
    assert pub.focus_setup.calibration == LinearDioptreModel.fcam_n900() and pub.focus_setup.calibration_sigma is None
    # with the measured compensation (default) the sigma is the residual after it; the frames do not change
    assert 0.0 < unit.focus_setup.calibration_sigma < 2.0 and unit.focus_setup.compensation is not None
    assert pub.focus_setup.compensation is None
    import dataclasses
    simulate_session(tmp_path / "c", trajectory=traj, seed=5,
                     config=dataclasses.replace(QUICK_UNIT_CAL, actuator_compensation=False))
    assert (tmp_path / "a" / "frames.csv").read_text() == (tmp_path / "c" / "frames.csv").read_text()
    upward = read_session(tmp_path / "c")
    assert upward.focus_setup.compensation is None
    # upward-only calibration, looking straight down (pitch -90): gravity adds its full 5 units to the 2 x 3
    # hysteresis bound
    assert upward.focus_setup.calibration_sigma == pytest.approx(math.hypot(6.0, 5.0), abs=0.5)


def _unit_truth_error(model, unit, distances_mm, f_mm=5.2):
    """Relative distance error of ``model`` at the commanded positions that truly focus ``distances_mm`` when
    approached from below at pitch 0 (the calibration's own conditions)."""
    errs = []
    for u in distances_mm:
        p = unit.static_position_for_distance_mm(u, f_mm) + unit.imperfections.hysteresis_units
        errs.append(model.object_distance_mm(p) / u - 1.0)
    return np.array(errs)


def test_calibrate_unit_noise_free_ideal_unit_reads_the_thin_lens():
    module = nokia_n900()
    unit = _ideal_unit()
    model, fit = calibrate_unit(module, unit, np.random.default_rng(0), distances_mm=(90.0, 150.0, 300.0),
                                repetitions=1, roi_size_px=(192, 144), noise=SensorNoise(enabled=False))
    assert isinstance(model, ThinLensActuatorModel) and fit.rms_position_residual < 0.5
    assert model.position_range[1] == pytest.approx(module.actuator.af_range[1])  # widened to the AF range
    assert np.max(np.abs(_unit_truth_error(model, unit, (80.0, 120.0, 200.0, 400.0)))) < 0.01


def test_calibrate_unit_realistic_unit_beats_the_published_map():
    module = nokia_n900()
    unit = make_units(module.actuator, 1, np.random.default_rng(11))[0]
    model, fit = calibrate_unit(module, unit, np.random.default_rng(1), distances_mm=(80.0, 150.0, 300.0),
                                repetitions=1, roi_size_px=(192, 144))
    grid = (100.0, 150.0, 200.0, 300.0)
    ours = np.max(np.abs(_unit_truth_error(model, unit, grid)))
    published = np.max(np.abs(_unit_truth_error(LinearDioptreModel.fcam_n900(), unit, grid)))
    assert ours < 0.03 and ours < published, (ours, published)
    assert fit.n_outliers <= 1 and np.isfinite(fit.rms_position_residual)


def test_calibrate_unit_rejects_bad_input():
    module, unit = nokia_n900(), _ideal_unit()
    with pytest.raises(InvalidInputError, match="distances_mm"):
        calibrate_unit(module, unit, np.random.default_rng(0), distances_mm=(100.0,))
    with pytest.raises(InvalidInputError, match="distances_mm"):
        UnitCalibrationConfig(distances_mm=(30.0, 100.0))
    with pytest.raises(InvalidInputError, match="focus measure"):
        UnitCalibrationConfig(focus_measure="sharpness")
    with pytest.raises(InvalidInputError, match="unit"):
        calibrate_unit(module, module.actuator, np.random.default_rng(0))
    assert issubclass(CalibrationError, Exception)


def test_use_position_sigma_terms():
    assert use_position_sigma(0.3, 3.0, 5.0, 30.0) == pytest.approx(math.sqrt(0.09 + 36.0 + 6.25))
    assert use_position_sigma(0.3, 3.0, 5.0, 30.0, direction_differs=False) == pytest.approx(math.sqrt(0.09 + 6.25))
    assert use_position_sigma(0.4, 0.0, 0.0, 80.0) == pytest.approx(0.4)
    for bad in ((-1.0, 3.0, 5.0, 0.0), (0.3, math.nan, 5.0, 0.0), (0.3, 3.0, 5.0, 95.0)):
        with pytest.raises(InvalidInputError):
            use_position_sigma(*bad)


def _tiny_session(path, **kw):
    camera, _ = module_camera(nokia_n900())
    with SessionWriter(path, camera, None, "motor_count", **kw) as writer:
        writer.add_frame(0.0, np.zeros((camera.height_px, camera.width_px), np.uint8))
    return path


def test_session_json_focus_calibration_sigma_round_trip_and_malformed(tmp_path):
    model = LinearDioptreModel.fcam_n900()
    seq = read_session(_tiny_session(tmp_path / "a", focus_calibration=model, focus_calibration_sigma=4.5))
    assert seq.focus_setup.calibration == model and seq.focus_setup.calibration_sigma == 4.5
    assert read_session(_tiny_session(tmp_path / "b", focus_calibration=model)).focus_setup.calibration_sigma is None
    with pytest.raises(InvalidInputError, match="needs a focus_calibration"):
        _tiny_session(tmp_path / "c", focus_calibration_sigma=1.0)
    with pytest.raises(InvalidInputError, match="focus_calibration_sigma"):
        _tiny_session(tmp_path / "d", focus_calibration=model, focus_calibration_sigma=-1.0)
    meta_path = tmp_path / "a" / "session.json"
    meta = json.loads(meta_path.read_text())
    for bad in ("4.5", -0.1, None, True):
        if bad is None:
            meta.pop("focus_calibration_sigma")
            meta["focus_calibration_sigma"] = 1.0
            meta.pop("focus_calibration")
        else:
            meta["focus_calibration_sigma"] = bad
        meta_path.write_text(json.dumps(meta))
        with pytest.raises(DataFormatError, match="focus_calibration_sigma"):
            read_session(tmp_path / "a")


# --- focus for real keyframes ----------------------------------------------------------------------------


def _ideal_unit():
    return ActuatorUnit(nokia_n900().actuator, imperfections=ActuatorImperfections(
        quantisation=False, hysteresis_units=0.0, gravity_offset_units=0.0, settling_jitter_units=0.0,
        gain_spread=0.0, offset_spread_units=0.0, nonlinearity=0.0, nonlinearity_spread=0.0))


def test_keyframe_focus_noise_free_is_the_thin_lens_position(rng):
    depth = np.full((120, 160), 0.25)
    depth[:10] = 0.0  # invalid readings are ignored
    roi = Roi(40, 30, 80, 60)
    out = synthesize_focus_at_keyframe(depth, roi, "n900", rng, unit=_ideal_unit(), lock_noise_units=0.0)
    assert out.status is KeyframeFocusStatus.OK
    assert out.true_distance_mm == pytest.approx(250.0)
    assert out.lens_position == pytest.approx(nokia_n900().position_for_distance_mm(250.0), abs=1e-9)
    assert out.reading.af_state is AfState.LOCKED and out.reading.value == out.lens_position
    noisy = [synthesize_focus_at_keyframe(depth, roi, "n900", np.random.default_rng(i)).lens_position
             for i in range(20)]
    assert np.std(noisy) > 0.5 and abs(np.mean(noisy) - out.lens_position) < 25  # unit spread, hysteresis


def test_keyframe_focus_without_depth_is_a_status(rng):
    out = synthesize_focus_at_keyframe(np.zeros((50, 50)), Roi(10, 10, 20, 20), "n900", rng)
    assert out.status is KeyframeFocusStatus.NO_VALID_DEPTH and math.isnan(out.lens_position)
    with pytest.raises(InvalidInputError):
        synthesize_focus_at_keyframe(np.zeros((50, 50)), Roi(40, 40, 20, 20), "n900", rng)
    with pytest.raises(InvalidInputError, match="image"):
        synthesize_focus_at_keyframe(np.full((50, 50), 0.3), Roi(10, 10, 20, 20), "n900", rng,
                                     sweep_positions=[300, 310])


def test_keyframe_sweep_on_a_real_tum_frame_peaks_at_the_lock(rng):
    folder = shared_path("tum_fr1_xyz_37")
    image = cv2.imread(str(sorted((folder / "rgb").iterdir())[10]), cv2.IMREAD_GRAYSCALE)
    real_depth = cv2.imread(str(sorted((folder / "depth").iterdir())[10]), cv2.IMREAD_UNCHANGED) / 5000.0
    roi = Roi.centered(image.shape, 0.2)
    unit = _ideal_unit()
    # (a) the real image on a fronto-parallel depth of 250 mm: the sweep's plateau is centred on the lock.
    # At 640 px the N900 blur grows ~1.1 px per dioptre, and blur under 1 px leaves the image unchanged, so the
    # focus curve is flat over about +-1 D: the plateau's centre, not its argmax, is the estimate.
    flat = np.full(real_depth.shape, 0.25)
    lock = synthesize_focus_at_keyframe(flat, roi, "n900", rng, unit=unit, lock_noise_units=0.0)
    positions = np.arange(lock.lens_position - 64, lock.lens_position + 65, 8.0)
    sweep = synthesize_focus_at_keyframe(flat, roi, "n900", rng, unit=unit, image=image, sweep_positions=positions)
    values = sweep.sweep_focus_values
    top = sweep.sweep_positions[values >= values.max() * (1 - 1e-4)]
    assert abs(0.5 * (top.min() + top.max()) - lock.lens_position) <= 4.0
    assert values[0] < 0.9 * values.max() and values[-1] < 0.9 * values.max()
    # (b) the real depth map (desk at ~1 m, near the infinity end): the lock lies on the sweep's plateau
    lock = synthesize_focus_at_keyframe(real_depth, roi, "n900", rng, unit=unit, lock_noise_units=0.0)
    assert lock.status is KeyframeFocusStatus.OK and 800 < lock.true_distance_mm < 1400
    positions = np.array([lock.lens_position, lock.lens_position + 64.0])
    sweep = synthesize_focus_at_keyframe(real_depth, roi, "n900", rng, unit=unit, image=image,
                                         sweep_positions=positions)
    assert sweep.sweep_focus_values[1] < 0.9 * sweep.sweep_focus_values[0]
