"""Camera module presets: published constants, the simulator's thin-lens truth vs the published dioptre maps."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from slamscale.errors import InvalidInputError
from slamscale.sim.cameras import CAMERA_MODULES, ActuatorSpec, nokia_n900, rpi_camera_module_3
from tests.conftest import shared_path


def test_n900_optics_match_the_paper():
    m = nokia_n900()
    assert m.lens.focal_length_mm == 5.2 and m.lens.f_number == 2.8
    assert (m.sensor.width_px, m.sensor.height_px) == (2576, 1936)
    assert m.lens.horizontal_fov_deg(m.sensor) == pytest.approx(56.0, abs=1e-9)
    assert m.actuator.position_unit == "ticks"


def test_n900_matches_shared_fcam_json():
    data = json.loads(shared_path("af_calibrations", "fcam_n900.json").read_text())
    m = nokia_n900()
    a = m.actuator
    assert m.lens.focal_length_mm == pytest.approx(data["focal_length_mm"])
    assert m.lens.f_number == pytest.approx(data["f_number"])
    assert a.gain_dioptres_per_unit == pytest.approx(1.0 / data["ticks_per_diopter"], rel=1e-4)
    assert abs(a.position_at_zero_dioptres - data["ticks_at_infinity"]) <= 0.5
    assert a.dioptres_max == data["near_focus_diopters"] and a.dioptres_min == data["far_focus_diopters"]
    assert "0.0315" in data["model"] and "227" in data["model"]


def test_rpi_cm3_matches_shared_libcamera_json():
    data = json.loads(shared_path("af_calibrations", "libcamera_rpi_af_maps.json").read_text())
    entry = data["entries"]["src/ipa/rpi/vc4/data/imx708.json"]
    (d0, c0), (d1, c1) = entry["map_dioptres_to_lens_driver_code"]
    a = rpi_camera_module_3().actuator
    assert a.published_position(d0) == pytest.approx(c0, abs=1e-9)
    assert a.published_position(d1) == pytest.approx(c1, abs=1e-9)
    assert a.dioptres_max == d1
    m = rpi_camera_module_3()
    assert m.sensor.pixel_pitch_um == 1.4 and (m.sensor.width_px, m.sensor.height_px) == (4608, 2592)
    assert m.lens.focal_length_mm == 4.74 and m.lens.f_number == 1.8


@pytest.mark.parametrize("factory", list(CAMERA_MODULES.values()))
def test_truth_matches_published_map_to_first_order(factory):
    m = factory()
    f = m.focal_length_mm
    lo, hi = m.actuator.af_range
    p = np.linspace(lo + 1, hi, 50)
    v = m.image_distance_mm_at(p)
    # first order: v - f = f^2 D / 1000, exactly, by construction of the gain
    np.testing.assert_allclose(1000.0 * (v - f) / f**2, m.actuator.published_dioptres(p), rtol=1e-12)
    # the exact thin lens differs from the published 1000 / D by f / (u - f)
    u_true = np.array([m.in_focus_distance_mm_at(x) for x in p])
    u_pub = 1000.0 / m.actuator.published_dioptres(p)
    np.testing.assert_allclose(u_true / u_pub - 1.0, f / (u_true - f), rtol=1e-6)


def test_n900_first_order_error_is_8_percent_at_70_mm():
    m = nokia_n900()
    for u, expect in ((70.0, 0.080), (500.0, 0.0105)):
        p = m.position_for_distance_mm(u)
        u_pub = 1000.0 / m.actuator.published_dioptres(p)
        assert (u - u_pub) / u_pub == pytest.approx(expect, abs=0.001)


def test_position_round_trip_and_infinity():
    m = nokia_n900()
    for u in (60.0, 70.0, 300.0, 5000.0):
        assert m.in_focus_distance_mm_at(m.position_for_distance_mm(u)) == pytest.approx(u, rel=1e-12)
    assert m.position_for_distance_mm(math.inf) == pytest.approx(m.actuator.position_at_infinity)
    assert math.isinf(m.in_focus_distance_mm_at(m.actuator.position_at_infinity - 5))
    lo, hi = m.actuator.af_range
    assert lo == 227.0 and hi == pytest.approx(227 + 20 / 0.0315)
    near, far = m.depth_of_field_mm(300.0)
    assert near < 300.0 < far


def test_bad_inputs_raise():
    m = nokia_n900()
    with pytest.raises(InvalidInputError):
        m.position_for_distance_mm(5.2)
    with pytest.raises(InvalidInputError):
        m.position_for_distance_mm(3.0)
    with pytest.raises(InvalidInputError, match="position_unit"):
        ActuatorSpec("x", "mm", 0, 1023, 1e-3, 0, 0.03, 0)
    with pytest.raises(InvalidInputError, match="position_max"):
        ActuatorSpec("x", "code", 10, 5, 1e-3, 0, 0.03, 0)
    with pytest.raises(InvalidInputError):
        ActuatorSpec("x", "code", 0, 1023, -1e-3, 0, 0.03, 0)
