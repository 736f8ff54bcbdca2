"""Camera2 helpers shared by the phone-recorder readers: AF states from lens motion, pitch from the accelerometer,
distortion order, and the FocusSetup of physical dioptres."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slamscale.calibration import LinearDioptreModel
from slamscale.camera_api import AfState, CalibrationLevel
from slamscale.errors import InvalidInputError, OutOfRangeError
from slamscale.sequences.base import FocusSetup
from slamscale.sequences.camera2 import (SidecarFocus, android_distortion_to_opencv, camera2_focus_setup,
                                         opencv_distortion_to_android)


def test_af_states_inferred_from_lens_motion():
    from slamscale.sequences.camera2 import infer_af_states

    s, lk, ina = AfState.SCANNING, AfState.LOCKED, AfState.INACTIVE
    # still; a hunt from frame 1 (the frame before the lens moves) with one repeated sample, arriving at 5.0 on
    # frame 6, locked after two still frames; a refocus measured from frame 9 on, locked on frame 12
    values = [1.0, 1.0, 2.0, 3.0, 3.0, 4.0, 5.0, 5.0, 5.0, 5.0, 6.0, 6.0, 6.0]
    assert infer_af_states(values) == [ina, s, s, s, s, s, s, s, lk, s, s, s, lk]
    assert infer_af_states([None, 1.0, None, 2.0, 2.0, 2.0]) == [None, s, None, s, s, lk]
    assert infer_af_states([3.0] * 4) == [ina] * 4


def test_pitch_from_the_accelerometer():
    from slamscale.sequences.camera2 import pitch_deg_from_accelerometer

    g = 9.81
    # flat on a table, screen up: the rear camera looks down; upright: level; tilted back 30 deg: looks up 30 deg
    a = np.array([[0, 0, g], [0, g, 0], [0, g * math.cos(math.radians(30)), -g * math.sin(math.radians(30))]])
    np.testing.assert_allclose(pitch_deg_from_accelerometer(a), [-90.0, 0.0, 30.0], atol=1e-9)


def test_distortion_orders():
    opencv = (0.1, -0.2, 0.001, -0.002, 0.05)  # k1, k2, p1, p2, k3
    android = opencv_distortion_to_android(opencv)
    assert android == [0.1, -0.2, 0.05, 0.001, -0.002]  # k1, k2, k3, p1, p2
    assert android_distortion_to_opencv(android) == opencv
    assert android_distortion_to_opencv([]) == () and opencv_distortion_to_android(()) == []
    with pytest.raises(ValueError):
        android_distortion_to_opencv([0.1, 0.2])


@pytest.mark.parametrize("level, floor, fraction", [(CalibrationLevel.CALIBRATED, 0.02, 0.03),
                                                    (CalibrationLevel.APPROXIMATE, 0.1, 0.10)])
def test_physical_dioptres_sigma_per_reading(level, floor, fraction):
    setup = camera2_focus_setup(level, SidecarFocus(), "test")
    assert setup.calibration.object_distance_mm(5.0) == pytest.approx(200.0)
    assert setup.position_sigma_for(0.2) == pytest.approx(floor)  # near infinity: the floor
    assert setup.position_sigma_for(8.0) == pytest.approx(fraction * 8.0)


def test_focus_setup_level_needs_physical_dioptres():
    model = LinearDioptreModel.physical_dioptres()
    with pytest.raises(InvalidInputError, match="CALIBRATED or"):
        FocusSetup(calibration=model, calibration_level=CalibrationLevel.UNCALIBRATED)
    with pytest.raises(InvalidInputError, match="needs the physical-dioptre calibration"):
        FocusSetup(calibration_level=CalibrationLevel.APPROXIMATE)
    with pytest.raises(InvalidInputError, match="needs the physical-dioptre calibration"):
        FocusSetup(calibration=model, calibration_sigma=0.1, calibration_level=CalibrationLevel.APPROXIMATE)
    assert FocusSetup(calibration=model, calibration_sigma=0.3).position_sigma_for(5.0) == 0.3
    with pytest.raises(OutOfRangeError):
        model.object_distance_mm(120.0)  # beyond 100 D: refused, not read
