"""Tests for slamscale.focus: operators on synthetic textures and blur stacks, ROI handling, bad input."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from slamscale.errors import InvalidInputError
from slamscale.focus import (
    DEFAULT_FOCUS_MEASURE,
    FOCUS_MEASURES,
    Roi,
    dct_band_ratio,
    focus_measure,
    tenengrad,
    vollath_f4,
    wavelet_ratio,
)

ALL = sorted(FOCUS_MEASURES)
GAIN_INVARIANT = ["normalized_variance", "dct_band_ratio", "wavelet_ratio"]
GAIN_EXPONENT = {  # value(g * I) = g**k value(I) for the others, as the module documents
    "tenengrad": 2, "tenengrad_variance": 2, "brenner": 2, "laplacian_variance": 2, "vollath_f4": 2,
    "sum_modified_laplacian": 1,
}


def texture(seed: int, shape=(96, 129)) -> np.ndarray:
    """A seeded band-limited random texture (uint8): coarse noise upsampled by bicubic interpolation."""
    rng = np.random.default_rng(seed)
    small = (rng.random((shape[0] // 3, shape[1] // 3)) * 255).astype(np.float32)
    big = cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return np.clip(big, 0, 255).astype(np.uint8)


def blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    return image.copy() if sigma_px == 0 else cv2.GaussianBlur(image, (0, 0), sigma_px)


def test_registry_and_default():
    assert len(FOCUS_MEASURES) >= 8
    assert DEFAULT_FOCUS_MEASURE in FOCUS_MEASURES
    img = texture(0)
    for name in ALL:
        assert focus_measure(img, method=name) == FOCUS_MEASURES[name](img)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("name", ALL)
def test_peaks_at_sharp_frame_and_falls_monotonically(name, seed):
    img = texture(seed)
    sharp_index = 4
    sigmas = [0.6 * abs(i - sharp_index) for i in range(10)]
    values = np.array([FOCUS_MEASURES[name](blur(img, s)) for s in sigmas])
    assert int(np.argmax(values)) == sharp_index
    assert np.all(np.diff(values[: sharp_index + 1]) > 0)
    assert np.all(np.diff(values[sharp_index:]) < 0)


@pytest.mark.parametrize("name", ALL)
def test_sharp_beats_blur_under_sensor_noise(name, rng):
    img = texture(2).astype(np.float64)
    noisy = [np.clip(blur(img, s) + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8) for s in (0, 2.0)]
    assert FOCUS_MEASURES[name](noisy[0]) > FOCUS_MEASURES[name](noisy[1])


@pytest.mark.parametrize("name", GAIN_INVARIANT)
def test_contrast_normalised_measures_ignore_brightness_gain(name):
    img = texture(3).astype(np.float32) / 255.0
    base = FOCUS_MEASURES[name](img)
    assert base > 0
    for gain in (0.3, 2.5):
        assert FOCUS_MEASURES[name](img * gain) == pytest.approx(base, rel=1e-5)


@pytest.mark.parametrize("name", sorted(GAIN_EXPONENT))
def test_other_measures_scale_with_gain_as_documented(name):
    img = texture(3).astype(np.float32) / 255.0
    base = FOCUS_MEASURES[name](img)
    assert FOCUS_MEASURES[name](img * 0.5) == pytest.approx(base * 0.5 ** GAIN_EXPONENT[name], rel=1e-4)


@pytest.mark.parametrize("name", ALL)
def test_bit_depth_and_colour_give_the_same_value(name):
    img8 = texture(4)
    ref = FOCUS_MEASURES[name](img8)
    assert FOCUS_MEASURES[name](img8.astype(np.uint16) * 257) == pytest.approx(ref, rel=1e-5)
    assert FOCUS_MEASURES[name](img8.astype(np.float64) / 255.0) == pytest.approx(ref, rel=1e-5)
    assert FOCUS_MEASURES[name](np.dstack([img8] * 3)) == pytest.approx(ref, rel=1e-6)
    assert FOCUS_MEASURES[name](img8[:, :, None]) == ref


@pytest.mark.parametrize("name", ALL)
def test_constant_and_black_frames_give_zero(name):
    for frame in (np.zeros((40, 48), np.uint8), np.full((40, 48), 117, np.uint8), np.full((40, 48), 0.5)):
        value = FOCUS_MEASURES[name](frame)
        assert value == pytest.approx(0.0, abs=1e-12) and not math.isnan(value)


@pytest.mark.parametrize("name", ALL)
def test_roi_measures_the_crop_and_is_normalised_by_pixel_count(name):
    img = texture(5, shape=(240, 321))
    roi = Roi(40, 32, 160, 120)
    crop = img[32:152, 40:200]
    assert FOCUS_MEASURES[name](img, roi) == FOCUS_MEASURES[name](crop)
    # A stationary texture: a quarter-size ROI gives about the same value as the whole image (not 1/4 of it).
    whole = FOCUS_MEASURES[name](img)
    assert FOCUS_MEASURES[name](img, Roi(80, 64, 160, 112)) == pytest.approx(whole, rel=0.25)


def test_tenengrad_matches_a_direct_computation():
    img = texture(6, shape=(30, 42)).astype(np.float64) / 255.0
    pad = np.pad(img, 1, mode="reflect")  # OpenCV's default border is reflect-101 == numpy "reflect"
    gx = (pad[:-2, 2:] + 2 * pad[1:-1, 2:] + pad[2:, 2:]) - (pad[:-2, :-2] + 2 * pad[1:-1, :-2] + pad[2:, :-2])
    gy = (pad[2:, :-2] + 2 * pad[2:, 1:-1] + pad[2:, 2:]) - (pad[:-2, :-2] + 2 * pad[:-2, 1:-1] + pad[:-2, 2:])
    assert tenengrad(img) == pytest.approx(np.mean(gx**2 + gy**2), rel=1e-5)


def test_dct_band_ratio_matches_per_block_cv2_dct():
    img = texture(7, shape=(35, 50)).astype(np.float32)  # 4x6 whole blocks, remainder ignored
    band = dc = 0.0
    order = np.add.outer(np.arange(8), np.arange(8))
    for by in range(4):
        for bx in range(6):
            c = cv2.dct(img[by * 8 : by * 8 + 8, bx * 8 : bx * 8 + 8].astype(np.float64))
            band += float(np.sum(c[order >= 4] ** 2))
            dc += float(c[0, 0] ** 2)
    assert dct_band_ratio(img) == pytest.approx(band / dc, rel=1e-5)
    assert dct_band_ratio(img, min_order=1) > dct_band_ratio(img)


def test_wavelet_and_vollath_match_direct_computations():
    img = texture(8, shape=(20, 26)).astype(np.float64)
    a, b, c, d = img[0::2, 0::2], img[0::2, 1::2], img[1::2, 0::2], img[1::2, 1::2]
    approx = np.sum(((a + b + c + d) / 2) ** 2)
    detail = np.sum(((a + b - c - d) / 2) ** 2 + ((a - b + c - d) / 2) ** 2 + ((a - b - c + d) / 2) ** 2)
    assert wavelet_ratio(img) == pytest.approx(detail / approx, rel=1e-5)
    f = img - img.mean()
    row = np.mean(f[:, :-2] * f[:, 1:-1] - f[:, :-2] * f[:, 2:])
    col = np.mean(f[:-2, :] * f[1:-1, :] - f[:-2, :] * f[2:, :])
    assert vollath_f4(img) == pytest.approx(0.5 * (row + col), rel=1e-4)


# --- Roi ---------------------------------------------------------------------------------------------------------
def test_roi_parse_centered_and_validate():
    assert Roi.parse(" 10, 20,30 ,40") == Roi(10, 20, 30, 40)
    assert Roi.centered((480, 640), 0.5) == Roi(160, 120, 320, 240)
    assert Roi.centered((480, 640, 3), 1.0) == Roi(0, 0, 640, 480)
    Roi(0, 0, 640, 480).validate((480, 640))
    for text in ("1,2,3", "a,b,c,d", "1.5,2,3,4", "", "1,2,3,4,5"):
        with pytest.raises(InvalidInputError, match="X,Y,W,H"):
            Roi.parse(text)
    for bad in ((-1, 0, 5, 5), (0, 0, 0, 5), (0, 0, 5, -2), (0.5, 0, 5, 5)):
        with pytest.raises(InvalidInputError):
            Roi(*bad)
    for fraction in (0, -0.1, 1.5, float("nan"), "x"):
        with pytest.raises(InvalidInputError, match="fraction"):
            Roi.centered((480, 640), fraction)


def test_roi_outside_the_image_is_a_clear_error():
    img = texture(9)
    with pytest.raises(InvalidInputError, match="outside the 129x96 image"):
        tenengrad(img, Roi(100, 0, 40, 10))
    with pytest.raises(InvalidInputError, match="outside"):
        tenengrad(img, Roi(0, 90, 10, 10))
    with pytest.raises(InvalidInputError, match="roi must be a Roi"):
        tenengrad(img, (0, 0, 10, 10))


# --- bad input ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ALL)
def test_bad_images_raise_clear_errors(name):
    f = FOCUS_MEASURES[name]
    with pytest.raises(InvalidInputError, match="empty"):
        f(np.zeros((0, 10), np.uint8))
    with pytest.raises(InvalidInputError, match="shape"):
        f(np.zeros(100, np.uint8))
    with pytest.raises(InvalidInputError, match="shape"):
        f(np.zeros((10, 10, 4), np.uint8))
    with pytest.raises(InvalidInputError, match="shape"):
        f(np.zeros((2, 10, 10, 3), np.uint8))
    nan_img = np.ones((16, 16))
    nan_img[3, 4] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        f(nan_img)
    with pytest.raises(InvalidInputError, match="numpy array"):
        f([[1, 2, 3]] * 3)
    with pytest.raises(InvalidInputError, match="dtype"):
        f(np.zeros((16, 16), np.complex64))
    if name != "normalized_variance":  # a statistic of any number of pixels; the others need a neighbourhood
        with pytest.raises(InvalidInputError, match="too small"):
            f(np.zeros((16, 16), np.uint8), Roi(0, 0, 1, 1))


def test_unknown_method_lists_the_choices():
    with pytest.raises(InvalidInputError, match="tenengrad"):
        focus_measure(texture(0), method="sharpness")


def test_roi_contains_the_points_on_its_pixels():
    roi = Roi(10, 20, 3, 2)  # pixels x 10..12, y 20..21: continuous [9.5, 12.5) x [19.5, 21.5)
    points = np.array([[9.5, 20.0], [12.49, 21.49], [11.0, 19.5], [12.5, 20.0], [9.49, 20.0], [11.0, 21.5],
                       [np.nan, 20.0]])
    assert roi.contains(points).tolist() == [True, True, True, False, False, False, False]
    # the pixels a crop keeps are exactly those whose centres it contains
    yy, xx = np.mgrid[0:40, 0:40]
    inside = roi.contains(np.column_stack([xx.ravel(), yy.ravel()])).reshape(40, 40)
    image = np.zeros((40, 40))
    roi.crop(image)[:] = 1
    assert np.array_equal(inside, image == 1)


def test_check_roi_takes_only_a_roi():
    from slamscale.focus import check_roi

    assert check_roi("roi", Roi(0, 0, 1, 1)) == Roi(0, 0, 1, 1)
    with pytest.raises(InvalidInputError, match="my_roi must be a slamscale.focus.Roi"):
        check_roi("my_roi", (0, 0, 1, 1))
