"""Thin-lens optics (eq. 1), depth of field, hyperfocal distance, blur circle and focus breathing."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from slamscale.errors import InvalidInputError
from slamscale.lens import (
    Sensor,
    ThinLens,
    dioptres_from_distance_mm,
    distance_mm_from_dioptres,
    sensor_for_fov,
)

N900 = ThinLens(5.2, 2.8)


@given(st.floats(min_value=5.3, max_value=1e6))
def test_thin_lens_round_trip(u):
    v = N900.image_distance_mm(u)
    assert 1 / N900.focal_length_mm == pytest.approx(1 / u + 1 / v, rel=1e-12)
    assert N900.object_distance_mm(v) == pytest.approx(u, rel=1e-9)


def test_infinity_and_invalid_distances():
    assert N900.image_distance_mm(math.inf) == 5.2
    assert N900.object_distance_mm(5.2) == math.inf
    for bad in (0.0, -10.0, 5.2, float("nan")):
        with pytest.raises(InvalidInputError):
            N900.image_distance_mm(bad)
    with pytest.raises(InvalidInputError):
        N900.object_distance_mm(5.0)
    with pytest.raises(InvalidInputError):
        ThinLens(0.0, 2.8)


def test_lens_extension_is_exact_thin_lens_not_first_order():
    # v - f = f^2 / (u - f); the first-order (linear in dioptres) value f^2 / u is 8 % short at 70 mm
    u = 70.0
    exact = N900.lens_extension_mm(u)
    assert exact == pytest.approx(5.2**2 / (u - 5.2), rel=1e-12)
    assert exact / (5.2**2 / u) - 1 == pytest.approx(5.2 / (u - 5.2), rel=1e-12)


def test_hyperfocal_and_depth_of_field():
    c = 0.0043
    h = N900.hyperfocal_distance_mm(c)
    assert h == pytest.approx(5.2**2 / (2.8 * c) + 5.2, rel=1e-12)
    near, far = N900.depth_of_field_mm(h, c)
    assert far == math.inf and near == pytest.approx(h / 2, rel=0.01)
    near, far = N900.depth_of_field_mm(300.0, c)
    assert near < 300.0 < far
    # the blur circle at the DoF limits equals the circle of confusion (thin lens, sensor at v(300))
    assert N900.blur_diameter_mm(300.0, near) == pytest.approx(c, rel=1e-6)
    assert N900.blur_diameter_mm(300.0, far) == pytest.approx(c, rel=1e-6)
    assert N900.blur_diameter_mm(300.0, 300.0) == 0.0


def test_blur_grows_with_sensor_displacement():
    v_o = N900.image_distance_mm(200.0)
    a = N900.blur_diameter_at_sensor_mm(v_o + 0.01, 200.0)
    b = N900.blur_diameter_at_sensor_mm(v_o + 0.02, 200.0)
    assert b == pytest.approx(2 * a, rel=1e-9)
    assert a == pytest.approx(N900.aperture_diameter_mm * 0.01 / v_o, rel=1e-12)


def test_focus_breathing_field_of_view():
    sensor = sensor_for_fov(2576, 1936, 5.2, 56.0)
    assert N900.horizontal_fov_deg(sensor) == pytest.approx(56.0, abs=1e-9)
    fov_70 = N900.horizontal_fov_deg(sensor, 70.0)
    assert fov_70 < 56.0
    v = N900.image_distance_mm(70.0)
    assert math.tan(math.radians(fov_70) / 2) == pytest.approx(sensor.width_mm / (2 * v), rel=1e-12)
    assert N900.focal_length_px(sensor, 70.0) / N900.focal_length_px(sensor) == pytest.approx(
        N900.breathing_ratio(70.0), rel=1e-12)
    assert N900.magnification(70.0) == pytest.approx(v / 70.0)
    assert N900.vertical_fov_deg(sensor) < N900.horizontal_fov_deg(sensor)


def test_dioptre_conversions():
    assert dioptres_from_distance_mm(250.0) == pytest.approx(4.0)
    assert distance_mm_from_dioptres(4.0) == pytest.approx(250.0)
    assert distance_mm_from_dioptres(0.0) == math.inf


def test_sensor_validation():
    with pytest.raises(InvalidInputError):
        Sensor(0, 10, 1.0)
    with pytest.raises(InvalidInputError):
        Sensor(10, 10, -1.0)
    with pytest.raises(InvalidInputError):
        sensor_for_fov(100, 100, 5.0, 190.0)
