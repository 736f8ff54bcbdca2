"""Focus breathing from frames: ECC magnification of images magnified by known factors (noise-free and noisy), the
linear-actuator fit and the thin-lens distance."""

from __future__ import annotations

import numpy as np
import pytest

from slamscale.breathing import fit_linear_actuator_breathing, focus_distance_in_focal_lengths, measure_breathing
from slamscale.errors import InvalidInputError
from slamscale.focus import Roi
from slamscale.sim.cameras import nokia_n900
from slamscale.sim.defocus import SensorNoise, render_planar_target
from slamscale.sim.textures import poster_texture


def _frames(noise: bool):
    """A poster image magnified about (300, 250) by known factors, blurred more as it magnifies (defocus)."""
    import cv2

    base = render_planar_target(nokia_n900(), poster_texture(2), 150.0, 5.3, Roi(1000, 700, 640, 480),
                                noise=SensorNoise(enabled=False)).astype(np.float32)
    scales = np.array([1.0, 1.008, 1.016, 1.024, 1.032])
    rng = np.random.default_rng(1)
    frames = []
    for k, s in enumerate(scales):
        warp = np.array([[s, 0.0, (1 - s) * 300.0], [0.0, s, (1 - s) * 250.0]])
        image = cv2.GaussianBlur(cv2.warpAffine(base, warp, (640, 480), flags=cv2.INTER_CUBIC), (0, 0), 0.5 + 0.6 * k)
        if noise:
            image = image + rng.normal(0.0, 3.0, image.shape)
        frames.append(np.clip(np.rint(image), 0, 255).astype(np.uint8))
    return frames, scales


@pytest.mark.parametrize("noise, tolerance", [(False, 1.5e-4), (True, 3e-4)])
def test_magnification_of_known_warps(noise, tolerance):
    frames, truth = _frames(noise)
    b = measure_breathing(frames, np.arange(len(frames)))
    assert b.ok.all()
    np.testing.assert_allclose(b.magnification, truth, atol=tolerance)
    # the translation of a magnification about (300, 250) is (1 - m) (300, 250)
    np.testing.assert_allclose(b.shift_px[-1], (1 - truth[-1]) * np.array([300.0, 250.0]), atol=0.2)


def test_linear_actuator_fit_recovers_dead_zone_and_slope():
    p = np.arange(0.0, 260.0, 5.0)
    m = 1.0 + 2e-4 * np.maximum(0.0, p - 37.0)
    fit = fit_linear_actuator_breathing(p, m)
    assert fit.dead_zone_end == pytest.approx(37.0, abs=0.25) and fit.slope_per_unit == pytest.approx(2e-4, rel=1e-2)
    assert fit.max_abs_residual < 1e-4
    with pytest.raises(InvalidInputError):
        fit_linear_actuator_breathing(p[:2], m[:2])


def test_focus_distance_from_magnification():
    # u = f m / (m - 1): 1 % magnification = 101 focal lengths; no magnification = infinity
    np.testing.assert_allclose(focus_distance_in_focal_lengths([1.01, 1.0, 0.99]), [101.0, np.inf, np.inf])


def test_bad_inputs():
    frame = np.zeros((40, 40), np.uint8)
    with pytest.raises(InvalidInputError, match="one lens position"):
        measure_breathing([frame, frame], [0.0])
    with pytest.raises(InvalidInputError, match="one size"):
        measure_breathing([frame, np.zeros((30, 40), np.uint8)], [0.0, 1.0])
    with pytest.raises(InvalidInputError, match="power of two"):
        measure_breathing([frame, frame], [0.0, 1.0], downsample=3)
