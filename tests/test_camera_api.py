"""Tests for slamscale.camera_api: one FocusReading type from four APIs, distance with an honest sigma."""

from __future__ import annotations

import math

import pytest

from slamscale.camera_api import (
    AfState, CalibrationLevel, FocusReading, FocusSource, FocusUnit, reading_to_distance,
)
from slamscale.errors import CalibrationError, InvalidInputError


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


def test_constructors():
    r = FocusReading.from_v4l2_focus_absolute(300, timestamp_s=1.5, af_state=AfState.LOCKED)
    assert (r.unit, r.calibration_level, r.source, r.value, r.timestamp_s, r.af_state) == (
        FocusUnit.MOTOR_COUNT, CalibrationLevel.UNCALIBRATED, FocusSource.V4L2, 300.0, 1.5, AfState.LOCKED)
    assert FocusReading.from_camera2(4.0, 2).calibration_level is CalibrationLevel.CALIBRATED
    assert FocusReading.from_camera2(4.0, "approximate").calibration_level is CalibrationLevel.APPROXIMATE
    assert FocusReading.from_camera2(4.0, CalibrationLevel.UNCALIBRATED).has_physical_unit is False
    a = FocusReading.from_avfoundation(0.25)
    assert a.unit is FocusUnit.NORMALIZED and a.source is FocusSource.AVFOUNDATION
    lc = FocusReading.from_libcamera(2.0)
    assert lc.unit is FocusUnit.DIOPTRES and lc.calibration_level is CalibrationLevel.APPROXIMATE
    assert lc.has_physical_unit


@pytest.mark.parametrize("make, match", [
    (lambda: FocusReading.from_v4l2_focus_absolute(3.5), "integer"),
    (lambda: FocusReading.from_avfoundation(1.2), r"\[0, 1\]"),
    (lambda: FocusReading.from_camera2(-1.0, 2), ">= 0"),
    (lambda: FocusReading.from_camera2(float("nan"), 2), "finite"),
    (lambda: FocusReading.from_camera2(1.0, 7), "calibration level"),
    (lambda: FocusReading(1.0, "furlongs", CalibrationLevel.UNCALIBRATED, FocusSource.V4L2), "focus unit"),
    (lambda: FocusReading(1.0, FocusUnit.MOTOR_COUNT, CalibrationLevel.CALIBRATED, FocusSource.V4L2), "no physical"),
])
def test_invalid_readings(make, match):
    with pytest.raises(InvalidInputError, match=match):
        make()


def test_calibrated_dioptres_without_model():
    d, sigma = reading_to_distance(FocusReading.from_camera2(4.0, CalibrationLevel.CALIBRATED))
    assert d == pytest.approx(250.0, abs=1e-12)
    assert sigma == pytest.approx(1000 * 0.03 * 4.0 / 16.0, abs=1e-12)  # 3 % of 4 D -> 7.5 mm
    d2, sigma2 = reading_to_distance(FocusReading.from_camera2(4.0, CalibrationLevel.APPROXIMATE))
    assert d2 == d and sigma2 > 3 * sigma
    d3, sigma3 = reading_to_distance(FocusReading.from_camera2(4.0, 2), calibrated_sigma_fraction=0.01)
    assert sigma3 == pytest.approx(2.5, abs=1e-12)
    # the floor dominates near infinity; exactly 0 D is infinity
    _, s_far = reading_to_distance(FocusReading.from_camera2(0.1, 2))
    assert s_far == pytest.approx(1000 * 0.02 / 0.01)
    assert reading_to_distance(FocusReading.from_camera2(0.0, 2)) == (math.inf, math.inf)


@pytest.mark.parametrize("reading", [
    FocusReading.from_v4l2_focus_absolute(300),
    FocusReading.from_avfoundation(0.5),
    FocusReading.from_camera2(3.0, CalibrationLevel.UNCALIBRATED),
])
def test_unitless_needs_model(reading):
    with pytest.raises(CalibrationError, match="calibration model"):
        reading_to_distance(reading)


def test_model_is_used_with_default_and_explicit_sigma():
    model = FakeModel()
    d, sigma = reading_to_distance(FocusReading.from_v4l2_focus_absolute(300), model)
    assert d == pytest.approx(1000 / 3.0)
    assert model.calls == [("u", 300.0), ("sigma", 300.0, 1.0)]
    _, sigma5 = reading_to_distance(FocusReading.from_v4l2_focus_absolute(300), model, position_sigma=5.0)
    assert sigma5 == pytest.approx(5 * sigma)


def test_to_mapping():
    m = FocusReading.from_camera2(2.0, 1, timestamp_s=3.0).to_mapping()
    assert m == {"value": 2.0, "unit": "dioptres", "calibration_level": "APPROXIMATE", "source": "camera2",
                 "timestamp_s": 3.0, "af_state": "inactive"}
