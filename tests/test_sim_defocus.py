"""Planar-target defocus rendering: blur size, sharpness peak, focus breathing, noise, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import cv2

from slamscale.errors import InvalidInputError
from slamscale.focus import Roi
from slamscale.sim.autofocus import laplacian_variance
from slamscale.sim.cameras import nokia_n900, rpi_camera_module_3
from slamscale.sim.defocus import (
    SensorNoise,
    blur_diameter_px,
    default_roi,
    defocus_kernel,
    render_planar_irradiance,
    render_planar_target,
)
from slamscale.sim.textures import PosterTexture, poster_texture


@pytest.fixture(scope="module")
def n900():
    return nokia_n900()


@pytest.fixture(scope="module")
def tex():
    return poster_texture(0)


def test_blur_diameter_grows_linearly_with_sensor_offset(n900):
    u = 200.0
    v_o = n900.lens.image_distance_mm(u)
    g = n900.actuator.gain_mm_per_unit
    c1 = blur_diameter_px(n900, u, v_o + g)
    assert blur_diameter_px(n900, u, v_o) == 0.0
    for k in (-20, -5, 3, 10, 40):
        assert blur_diameter_px(n900, u, v_o + k * g) == pytest.approx(abs(k) * c1, rel=1e-9)
    # consistent with the thin-lens helper and the formula c = A |v_s - v_o| / v_o
    c_mm = n900.lens.blur_diameter_at_sensor_mm(v_o + 10 * g, u)
    assert 10 * c1 == pytest.approx(c_mm / n900.sensor.pixel_pitch_mm, rel=1e-9)
    assert c1 * n900.sensor.pixel_pitch_mm == pytest.approx(n900.lens.aperture_diameter_mm * g / v_o, rel=1e-9)


def test_kernel_is_a_normalised_disc_with_the_right_second_moment():
    for d, s in ((0.0, 0.6), (3.0, 0.0), (12.0, 0.4), (40.0, 0.3)):
        k = defocus_kernel(d, s).astype(np.float64)
        assert k.sum() == pytest.approx(1.0, abs=1e-5)
        n = k.shape[0]
        yy, xx = np.mgrid[:n, :n] - n // 2
        m2 = float((k * (xx**2 + yy**2)).sum())
        # disc of radius R: E[r^2] = R^2 / 2 ; Gaussian adds 2 sigma^2 ; pixel integration adds up to 1/6
        lower = (d / 2) ** 2 / 2 + 2 * s * s
        assert lower * 0.99 - 0.01 <= m2 <= lower * 1.01 + 1 / 6 + 0.01
    with pytest.raises(InvalidInputError):
        defocus_kernel(-1.0, 0.3)


@pytest.mark.parametrize("u", [70.0, 150.0, 300.0, 500.0])
def test_in_focus_render_is_sharpest(n900, tex, u):
    p = n900.position_for_distance_mm(u)
    sharp = {}
    for dp in (-4, 0, 4):
        img = render_planar_target(n900, tex, u, n900.image_distance_mm_at(p + dp), noise=SensorNoise(enabled=False))
        sharp[dp] = laplacian_variance(img)
    assert sharp[0] > 1.05 * sharp[-4] and sharp[0] > 1.05 * sharp[4]


def test_breathing_poster_scales_with_v_over_u(n900, tex):
    """ECC-estimated scale between two in-focus renders equals the ratio of magnifications v/u."""
    term = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-7)
    cases = [(150.0, n900.lens.image_distance_mm(150.0), 170.0, n900.lens.image_distance_mm(170.0))]
    v = n900.lens.image_distance_mm(100.0)
    cases.append((100.0, v, 100.0, v * 1.01))  # same distance, sensor 1 % further: 1 % larger
    for u1, v1, u2, v2 in cases:
        a = render_planar_irradiance(n900, tex, u1, v1)
        b = render_planar_irradiance(n900, tex, u2, v2)
        _, warp = cv2.findTransformECC(a, b, np.eye(2, 3, dtype=np.float32), cv2.MOTION_AFFINE, term, None, 5)
        scale = float(np.sqrt(abs(np.linalg.det(warp[:, :2]))))
        predicted = (v2 / u2) / (v1 / u1)
        assert scale == pytest.approx(predicted, abs=1e-3)
        assert abs(scale - 1.0) > 5e-3  # the test can fail: the change is well above the tolerance


def test_noise_free_is_deterministic_and_noise_has_the_right_size(n900, tex):
    u = 200.0
    v = n900.lens.image_distance_mm(u)
    off = SensorNoise(enabled=False)
    a = render_planar_target(n900, tex, u, v, noise=off)
    b = render_planar_target(n900, tex, u, v, noise=off)
    assert a.dtype == np.uint8 and a.shape == (480, 640)
    np.testing.assert_array_equal(a, b)
    noise = SensorNoise()
    n1 = render_planar_target(n900, tex, u, v, rng=np.random.default_rng(1), noise=noise).astype(float)
    n2 = render_planar_target(n900, tex, u, v, rng=np.random.default_rng(2), noise=noise).astype(float)
    # predicted std of the 8-bit value at the mean signal (shot + read noise, linear)
    irr = render_planar_irradiance(n900, tex, u, v)
    e = irr * noise.exposure_scale * noise.full_well_electrons
    pred = np.sqrt(np.mean(e + noise.read_noise_electrons**2)) * 255.0 / noise.full_well_electrons
    assert np.std(n1 - n2) / np.sqrt(2) == pytest.approx(pred, rel=0.1)
    assert abs(np.mean(n1) - np.mean(a)) < 0.3


def test_roi_default_and_custom(n900, tex):
    assert default_roi(n900) == Roi((2576 - 640) // 2, (1936 - 480) // 2, 640, 480)
    v = n900.lens.image_distance_mm(300.0)
    img = render_planar_irradiance(n900, tex, 300.0, v, roi=Roi(0, 0, 320, 200))
    assert img.shape == (200, 320) and img.dtype == np.float32
    cm3 = rpi_camera_module_3()
    img = render_planar_target(cm3, tex, 200.0, cm3.lens.image_distance_mm(200.0), noise=SensorNoise(enabled=False))
    assert img.shape == (480, 640)


def test_small_poster_shows_grey_wall_outside():
    m = nokia_n900()
    small = PosterTexture(seed=3, width_mm=20.0, height_mm=20.0)
    img = render_planar_irradiance(m, small, 500.0, m.lens.image_distance_mm(500.0), roi=Roi(0, 0, 64, 64))
    np.testing.assert_allclose(img, 0.5, atol=2 / 255)


def test_bad_inputs_raise(n900, tex):
    v = n900.lens.image_distance_mm(300.0)
    with pytest.raises(InvalidInputError, match="focal length"):
        render_planar_irradiance(n900, tex, 5.2, v)
    with pytest.raises(InvalidInputError):
        render_planar_irradiance(n900, tex, -100.0, v)
    with pytest.raises(InvalidInputError, match="roi"):
        render_planar_irradiance(n900, tex, 300.0, v, roi=Roi(2500, 0, 640, 480))
    with pytest.raises(InvalidInputError, match="roi"):
        render_planar_irradiance(n900, tex, 300.0, v, roi=(0, 0, 10, 10))  # a tuple is not a Roi
    with pytest.raises(InvalidInputError, match="roi"):
        render_planar_irradiance(n900, tex, 300.0, v, roi="centre")
    with pytest.raises(InvalidInputError):
        render_planar_irradiance(n900, tex, 300.0, 5200.0)  # metres vs mm mix-up
    with pytest.raises(InvalidInputError, match="rng"):
        render_planar_target(n900, tex, 300.0, v)
    with pytest.raises(InvalidInputError):
        SensorNoise(bit_depth=7)
