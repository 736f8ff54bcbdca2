"""DffObservation from AF-lock readings and sweeps; the scale unit of eq. (2) with and without breathing."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from slamscale.calibration import LinearDioptreModel, ThinLensActuatorModel
from slamscale.camera_api import CalibrationLevel, FocusReading, SigmaPolicy
from slamscale.dff import (
    DffSource,
    DffStatus,
    af_lock_position_sigma,
    observation_from_af_lock,
    observation_from_reading,
    observation_from_sweep,
    scale_unit_breathing_error,
    scale_unit_mm_per_px,
)
from slamscale.errors import CalibrationError, InvalidInputError
from slamscale.focus import Roi
from slamscale.lens import ThinLens, sensor_for_fov

N900_LENS = ThinLens(5.2, 2.8)
N900_SENSOR = sensor_for_fov(2576, 1936, 5.2, 56.0)


def _actuator_model() -> ThinLensActuatorModel:
    # v = f + gain (m - offset): 0.852 um per tick, infinity at tick 227 (the N900's FCam calibration, to first order)
    return ThinLensActuatorModel(5.2, 0.0315 * 5.2**2 / 1000.0, 227.0, (227.0, 1000.0))


def test_af_lock_distance_matches_calibration_and_propagates_sigma():
    model = LinearDioptreModel.fcam_n900()
    position = model.lens_position(150.0)
    obs = observation_from_af_lock(position, model, lens_position_sigma=2.0)
    assert obs.status is DffStatus.OK and obs.source is DffSource.AF_LOCK
    assert obs.distance_mm == pytest.approx(150.0, rel=1e-12)
    # u = 1000 / (g (m - m0))  ->  du/dm = -u^2 g / 1000
    assert obs.sigma_mm == pytest.approx(150.0**2 * 0.0315 / 1000.0 * 2.0, rel=1e-9)
    assert obs.relative_sigma == pytest.approx(obs.sigma_mm / 150.0)


def test_af_lock_outside_range_is_rejected_not_raised():
    model = LinearDioptreModel.fcam_n900()
    obs = observation_from_af_lock(5000.0, model, lens_position_sigma=1.0)
    assert obs.status is DffStatus.REJECTED
    assert "range" in obs.reason
    assert math.isnan(obs.distance_mm)
    assert obs.to_dict()["status"] == "rejected" and obs.to_dict()["distance_mm"] is None


def test_af_lock_rejects_nan_position_and_negative_sigma():
    with pytest.raises(InvalidInputError):
        observation_from_af_lock(float("nan"), LinearDioptreModel.fcam_n900(), lens_position_sigma=1.0)
    with pytest.raises(InvalidInputError, match="lens_position_sigma"):
        observation_from_af_lock(300.0, LinearDioptreModel.fcam_n900(), lens_position_sigma=-1.0)


class FakeModel:
    """u = 1000 / (0.03 (p - 200)) mm (a linear-in-dioptres driver); records the calls."""

    def __init__(self):
        self.calls = []

    def object_distance_mm(self, position):
        self.calls.append(("u", position))
        return 1000.0 / (0.03 * (position - 200.0))

    def distance_sigma_mm(self, position, position_sigma):
        self.calls.append(("sigma", position, position_sigma))
        return abs(1000.0 * 0.03 / (0.03 * (position - 200.0)) ** 2) * position_sigma


def test_a_reading_through_a_model_with_the_policy_or_an_explicit_sigma():
    model = FakeModel()
    obs = observation_from_reading(FocusReading.from_v4l2_focus_absolute(300, timestamp_s=2.0), model)
    assert obs.ok and obs.distance_mm == pytest.approx(1000 / 3.0) and obs.timestamp_s == 2.0
    assert model.calls[-1] == ("sigma", 300.0, pytest.approx(math.hypot(3.0, 2.0)))  # the policy's driver sigma
    five = observation_from_reading(FocusReading.from_v4l2_focus_absolute(300), model, position_sigma=5.0)
    assert model.calls[-1] == ("sigma", 300.0, 5.0) and five.lens_position_sigma == 5.0
    tight = observation_from_reading(FocusReading.from_v4l2_focus_absolute(300), model,
                                     sigma_policy=SigmaPolicy(af_lock_position=0.0, calibration_position=1.0))
    assert tight.sigma_mm == pytest.approx(five.sigma_mm / 5.0)
    with pytest.raises(InvalidInputError, match="position_sigma"):
        observation_from_reading(FocusReading.from_v4l2_focus_absolute(300), model, position_sigma=-1.0)


def test_physical_dioptres_need_no_model():
    obs = observation_from_reading(FocusReading.from_camera2(4.0, CalibrationLevel.CALIBRATED))
    assert obs.ok and obs.distance_mm == pytest.approx(250.0, abs=1e-9)
    assert obs.sigma_mm == pytest.approx(1000 * 0.03 * 4.0 / 16.0, abs=1e-9)  # 3 % of 4 D -> 7.5 mm
    approx = observation_from_reading(FocusReading.from_camera2(4.0, CalibrationLevel.APPROXIMATE))
    assert approx.distance_mm == obs.distance_mm and approx.sigma_mm > 3 * obs.sigma_mm
    far = observation_from_reading(FocusReading.from_camera2(0.1, 2))
    assert far.sigma_mm == pytest.approx(1000 * 0.02 / 0.01)  # the floor dominates near infinity


@pytest.mark.parametrize("reading, why", [
    (FocusReading.from_camera2(0.0, 2), "infinity"),  # 0 D
    (FocusReading.from_camera2(250.0, 2), "range"),  # 4 mm: nearer than any lens focuses (beyond 100 D)
])
def test_a_reading_without_a_distance_is_rejected_not_raised(reading, why):
    obs = observation_from_reading(reading, roi=Roi(1, 2, 3, 4))
    assert obs.status is DffStatus.REJECTED and why in obs.reason and math.isnan(obs.distance_mm)
    assert obs.roi == Roi(1, 2, 3, 4) and obs.to_dict()["roi"] == [1, 2, 3, 4]


def test_a_reading_not_beyond_the_focal_length_is_rejected():
    model = LinearDioptreModel(1.0, 0.0, (0.0, 500.0))  # reaches 2 mm
    obs = observation_from_reading(FocusReading.from_camera2(400.0, 0), model, focal_length_mm=5.2)
    assert obs.status is DffStatus.REJECTED and "focal length" in obs.reason


@pytest.mark.parametrize("reading", [
    FocusReading.from_v4l2_focus_absolute(300),
    FocusReading.from_avfoundation(0.5),
    FocusReading.from_camera2(3.0, CalibrationLevel.UNCALIBRATED),
])
def test_a_unitless_reading_needs_a_model(reading):
    with pytest.raises(CalibrationError, match="calibration model"):
        observation_from_reading(reading)


def test_the_roi_is_the_one_roi_type():
    with pytest.raises(InvalidInputError, match="Roi"):
        observation_from_af_lock(300.0, LinearDioptreModel.fcam_n900(), lens_position_sigma=1.0, roi=(1, 2, 3, 4))


def test_af_lock_sigma_combines_quantisation_hysteresis_and_calibration():
    assert af_lock_position_sigma(8.0) == pytest.approx(8.0 / math.sqrt(12.0))
    assert af_lock_position_sigma(8.0, 3.0, 1.0) == pytest.approx(math.sqrt(64 / 12 + 9 + 1))
    with pytest.raises(InvalidInputError):
        af_lock_position_sigma(0.0)


def _blur_sweep(true_position: float, positions: np.ndarray, rng: np.random.Generator, noise: float) -> list:
    texture = cv2.GaussianBlur((rng.random((120, 160)) * 255).astype(np.float32), (0, 0), 0.8)
    frames = []
    for p in positions:
        img = cv2.GaussianBlur(texture, (0, 0), 0.4 + abs(p - true_position) / 5.0)
        img = img + rng.normal(0.0, noise, img.shape)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    return frames


@pytest.mark.parametrize("noise", [0.0, 2.0])
def test_sweep_observation_recovers_distance(noise):
    rng = np.random.default_rng(7)
    model = _actuator_model()
    true_distance = 180.0
    true_position = model.lens_position(true_distance)
    positions = np.round(true_position) + np.arange(-24.0, 25.0, 3.0)
    frames = _blur_sweep(true_position, positions, rng, noise)
    obs = observation_from_sweep(frames, positions, model)
    assert obs.status is DffStatus.OK and obs.source is DffSource.SWEEP
    # a third of a tick at 180 mm is ~0.2 % of depth; the loose tier allows half a tick
    tol_ticks = 0.35 if noise == 0.0 else 0.5
    assert abs(obs.lens_position - true_position) < tol_ticks
    assert abs(obs.distance_mm - true_distance) / true_distance < tol_ticks * 0.0315 * true_distance / 1000 * 1.2
    assert 0 < obs.sigma_mm < 0.02 * true_distance


def test_flat_sweep_is_rejected_with_reason():
    model = _actuator_model()
    frames = [np.zeros((60, 80), np.uint8) for _ in range(9)]
    obs = observation_from_sweep(frames, np.arange(400.0, 409.0), model)
    assert obs.status is DffStatus.REJECTED
    assert obs.reason.startswith("flat")


def test_peak_at_end_of_sweep_is_rejected():
    rng = np.random.default_rng(3)
    model = _actuator_model()
    positions = np.arange(400.0, 430.0, 3.0)
    frames = _blur_sweep(440.0, positions, rng, 0.0)
    obs = observation_from_sweep(frames, positions, model)
    assert obs.status is DffStatus.REJECTED and "edge" in obs.reason


def test_scale_unit_paper_vs_breathing_corrected():
    # eq. (2) with the spec-sheet fov: s = u tan(28 deg) / (2576 / 2)
    u = 150.0
    paper = scale_unit_mm_per_px(u, N900_LENS, N900_SENSOR, breathing_corrected=False)
    assert paper == pytest.approx(u * math.tan(math.radians(28.0)) / 1288.0, rel=1e-12)
    corrected = scale_unit_mm_per_px(u, N900_LENS, N900_SENSOR)
    # thin lens: the focused plane is magnified by v/u, so one pixel covers u * pitch / v
    v = N900_LENS.image_distance_mm(u)
    assert corrected == pytest.approx(u * N900_SENSOR.pixel_pitch_mm / v, rel=1e-12)
    assert paper / corrected - 1.0 == pytest.approx(scale_unit_breathing_error(u, N900_LENS), rel=1e-12)
    assert scale_unit_breathing_error(70.0, N900_LENS) == pytest.approx(5.2 / (70.0 - 5.2))


def test_scale_unit_counts_pixels_of_the_given_image_width():
    full = scale_unit_mm_per_px(200.0, N900_LENS, N900_SENSOR)
    preview = scale_unit_mm_per_px(200.0, N900_LENS, N900_SENSOR, image_width_px=644)
    assert preview == pytest.approx(full * 4.0, rel=1e-12)
    with pytest.raises(InvalidInputError):
        scale_unit_mm_per_px(-1.0, N900_LENS, N900_SENSOR)
