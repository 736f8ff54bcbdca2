"""Tests for slamscale.camera_api: one FocusReading type from four APIs, and the one sigma policy."""

from __future__ import annotations

import math

import pytest

from slamscale.camera_api import (
    DEFAULT_SIGMA_POLICY, AfState, CalibrationLevel, FocusReading, FocusSource, FocusUnit, SigmaPolicy,
)
from slamscale.errors import InvalidInputError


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


def test_the_dioptre_sigma_per_calibration_level():
    policy = SigmaPolicy()
    assert policy.dioptre_sigma(CalibrationLevel.CALIBRATED, 4.0) == pytest.approx(0.03 * 4.0)  # 3 % of the reading
    assert policy.dioptre_sigma(CalibrationLevel.APPROXIMATE, 4.0) == pytest.approx(0.4)  # 10 %
    assert policy.dioptre_sigma(CalibrationLevel.CALIBRATED, 0.1) == pytest.approx(0.02)  # the floor near infinity
    assert policy.dioptre_sigma(CalibrationLevel.APPROXIMATE, 0.0) == pytest.approx(0.1)
    assert policy.dioptre_sigma(CalibrationLevel.UNCALIBRATED, 4.0) is None  # no physical unit, no dioptre sigma
    assert SigmaPolicy(calibrated_fraction=0.01).dioptre_sigma(2, 4.0) == pytest.approx(0.04)


def test_the_position_sigma_of_every_kind_of_reading():
    policy = DEFAULT_SIGMA_POLICY
    # a driver-unit AF lock read through a calibration: the lock's and the calibration's sigma in quadrature
    assert policy.position_sigma(FocusReading.from_v4l2_focus_absolute(300)) == pytest.approx(math.hypot(3.0, 2.0))
    assert SigmaPolicy(af_lock_position=0.0, calibration_position=1.5).driver_position == pytest.approx(1.5)
    assert policy.position_sigma(FocusReading.from_avfoundation(0.5)) == pytest.approx(0.01)
    assert policy.position_sigma(FocusReading.from_camera2(4.0, 2)) == pytest.approx(0.12)
    assert policy.position_sigma(FocusReading.from_libcamera(4.0)) == pytest.approx(0.4)
    # uncalibrated dioptres (read through a model) get the approximate rule
    assert policy.position_sigma(FocusReading.from_camera2(4.0, 0)) == pytest.approx(0.4)


@pytest.mark.parametrize("field", ["af_lock_position", "calibrated_floor_d", "normalized_position"])
@pytest.mark.parametrize("value", [-1.0, math.nan, math.inf, True])
def test_a_sigma_policy_refuses_a_bad_sigma(field, value):
    with pytest.raises(InvalidInputError, match=field):
        SigmaPolicy(**{field: value})


def test_the_online_dff_defaults_are_the_policy():
    from slamscale.focus_events import LockObservationConfig

    config = LockObservationConfig()
    assert (config.lock_position_sigma, config.calibration_position_sigma) == (
        DEFAULT_SIGMA_POLICY.af_lock_position, DEFAULT_SIGMA_POLICY.calibration_position)


def test_to_mapping():
    m = FocusReading.from_camera2(2.0, 1, timestamp_s=3.0).to_mapping()
    assert m == {"value": 2.0, "unit": "dioptres", "calibration_level": "APPROXIMATE", "source": "camera2",
                 "timestamp_s": 3.0, "af_state": "inactive"}
