"""Tests for slamscale.sweep: sub-step peak fits on synthetic curves and blur sweeps, rejections, bad input."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

import slamscale.sweep as sweep_mod
from slamscale.config import from_mapping
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.focus import FOCUS_MEASURES, Roi
from slamscale.sweep import (
    PeakModel,
    FocusCurve,
    PeakFitConfig,
    PeakStatus,
    analyse_sweep,
    find_peak,
    focus_curve,
)

STEP = 0.5  # lens-position units per sweep step in the synthetic curves


def gaussian_curve(mu, positions, *, amplitude=100.0, width=1.25, offset=5.0):
    positions = np.asarray(positions, dtype=np.float64)
    return offset + amplitude * np.exp(-0.5 * ((positions - mu) / width) ** 2)


POSITIONS = np.arange(21) * STEP + 100.0  # 100 .. 110


# --- noise-free tier ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mu", [105.0, 105.13, 104.81, 103.3])
def test_noise_free_gaussian_peak_to_1e6_of_a_step(mu):
    peak = find_peak(FocusCurve.from_samples(POSITIONS, gaussian_curve(mu, POSITIONS)))
    assert peak.status is PeakStatus.OK, peak.reason
    assert abs(peak.peak_position - mu) < 1e-6 * STEP
    assert peak.peak_sigma == pytest.approx(PeakFitConfig().sigma_floor_steps * STEP)  # the floor, not zero
    assert peak.peak_focus_value == pytest.approx(105.0, rel=1e-6)
    lo, hi = peak.fit_window
    assert hi - lo + 1 == 2 * PeakFitConfig().window_half_width + 1
    assert peak.model is PeakModel.GAUSSIAN


def test_noise_free_parabola_with_the_quadratic_model():
    mu = 104.37
    y = 50.0 - 3.0 * (POSITIONS - mu) ** 2
    peak = find_peak(FocusCurve.from_samples(POSITIONS, y), PeakFitConfig(model=PeakModel.QUADRATIC))
    assert peak.status is PeakStatus.OK
    assert abs(peak.peak_position - mu) < 1e-9
    assert peak.peak_focus_value == pytest.approx(50.0)


def test_descending_sweep_and_repeated_positions_give_the_same_peak():
    mu = 105.21
    y = gaussian_curve(mu, POSITIONS)
    ref = find_peak(FocusCurve.from_samples(POSITIONS, y))
    desc = find_peak(FocusCurve.from_samples(POSITIONS[::-1], y[::-1]))
    there_and_back = FocusCurve.from_samples(np.r_[POSITIONS, POSITIONS[::-1]], np.r_[y, y[::-1]])
    rep = find_peak(there_and_back)
    assert np.array_equal(there_and_back.sample_counts, np.full(21, 2))
    assert np.allclose(there_and_back.focus_values, y)
    for other in (desc, rep):
        assert other.status is PeakStatus.OK
        assert other.peak_position == pytest.approx(ref.peak_position, abs=1e-9)


def test_from_samples_averages_repeats_and_timestamps():
    curve = FocusCurve.from_samples([3, 1, 2, 1, 3], [30, 10, 20, 12, 34], timestamps_s=[0.0, 0.1, 0.2, 0.3, 0.4])
    assert np.array_equal(curve.lens_positions, [1, 2, 3])
    assert np.allclose(curve.focus_values, [11, 20, 32])
    assert np.allclose(curve.timestamps_s, [0.2, 0.2, 0.2])
    assert np.array_equal(curve.sample_counts, [2, 1, 2])
    assert curve.step == 1.0
    with pytest.raises(ValueError):
        curve.focus_values[0] = 1.0  # read-only


# --- noisy tier --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("model", list(PeakModel))
def test_noisy_gaussian_within_a_fraction_of_a_step_and_sigma_is_honest(model):
    rng = np.random.default_rng(2024)
    noise = 2.0  # 2% of the peak height
    z, errors = [], []
    for _ in range(200):
        mu = 105.0 + rng.uniform(-STEP, STEP)
        y = gaussian_curve(mu, POSITIONS) + rng.normal(0.0, noise, POSITIONS.size)
        peak = find_peak(FocusCurve.from_samples(POSITIONS, y), PeakFitConfig(model=model))
        assert peak.status is PeakStatus.OK, peak.reason
        errors.append(peak.peak_position - mu)
        z.append((peak.peak_position - mu) / peak.peak_sigma)
    errors, z = np.array(errors), np.array(z)
    assert np.max(np.abs(errors)) < 0.25 * STEP
    if model is PeakModel.GAUSSIAN:  # the right model: unbiased, and about 1/20 of a step at this noise
        assert np.sqrt(np.mean(errors**2)) < 0.06 * STEP
        assert abs(np.mean(z)) < 0.3
    assert 0.5 < np.std(z) < 2.0


def test_noisy_repeats_reduce_the_reported_sigma():
    rng = np.random.default_rng(7)
    mu = 104.9
    pos = np.repeat(POSITIONS, 4)
    y = gaussian_curve(mu, pos) + rng.normal(0.0, 2.0, pos.size)
    many = find_peak(FocusCurve.from_samples(pos, y))
    one = find_peak(FocusCurve.from_samples(POSITIONS, y[::4]))
    assert many.status is PeakStatus.OK and one.status is PeakStatus.OK
    assert many.peak_sigma < one.peak_sigma
    assert abs(many.peak_position - mu) < 4 * many.peak_sigma


# --- rejections --------------------------------------------------------------------------------------------------
def test_flat_curves_are_rejected():
    rng = np.random.default_rng(3)
    for y in (np.zeros(21), np.full(21, 7.5), 100.0 + rng.normal(0, 0.5, 21)):
        peak = find_peak(FocusCurve.from_samples(POSITIONS, y))
        assert peak.status is PeakStatus.FLAT
        assert peak.reason and math.isnan(peak.peak_position) and math.isnan(peak.peak_sigma)


def test_two_comparable_peaks_are_rejected_but_a_small_bump_is_not():
    two = gaussian_curve(102.5, POSITIONS, width=0.8) + gaussian_curve(107.5, POSITIONS, amplitude=80, width=0.8)
    peak = find_peak(FocusCurve.from_samples(POSITIONS, two))
    assert peak.status is PeakStatus.MULTIPLE_PEAKS
    assert "second maximum" in peak.reason
    bump = gaussian_curve(102.5, POSITIONS, width=0.8) + gaussian_curve(107.5, POSITIONS, amplitude=20, width=0.8)
    assert find_peak(FocusCurve.from_samples(POSITIONS, bump)).status is PeakStatus.OK


def test_secondary_maximum_rising_at_the_range_end_counts():
    y = gaussian_curve(103.0, POSITIONS, width=0.8) + 70.0 * np.clip((POSITIONS - 107.0) / 3.0, 0, None)
    assert find_peak(FocusCurve.from_samples(POSITIONS, y)).status is PeakStatus.MULTIPLE_PEAKS


def test_peak_at_the_edge_is_rejected():
    for mu in (99.0, 100.0, 110.0, 112.0):
        peak = find_peak(FocusCurve.from_samples(POSITIONS, gaussian_curve(mu, POSITIONS)))
        assert peak.status is PeakStatus.PEAK_AT_EDGE, mu
        assert "outside" in peak.reason


def test_fitted_peak_outside_the_sampled_range_is_an_edge_peak():
    # The sampled maximum (index 7 of 0..8) is interior, but the quadratic through the top puts the peak past 8.
    x = np.arange(9.0)
    y = [0.06, 0.24, 0.25, 0.28, 0.28, 0.33, 0.68, 0.84, 0.75]
    peak = find_peak(FocusCurve.from_samples(x, y), PeakFitConfig(model=PeakModel.QUADRATIC, window_half_width=3))
    assert peak.status is PeakStatus.PEAK_AT_EDGE
    assert "fitted peak" in peak.reason and "outside the swept range" in peak.reason


def test_too_few_samples():
    x = POSITIONS[:4]
    peak = find_peak(FocusCurve.from_samples(x, [1.0, 5.0, 4.0, 1.0]))
    assert peak.status is PeakStatus.TOO_FEW_SAMPLES and "5" in peak.reason
    # an interior maximum one sample from the end leaves too few samples in the window for the Gaussian
    y = gaussian_curve(100.5, POSITIONS[:6])
    tight = find_peak(FocusCurve.from_samples(POSITIONS[:6], y), PeakFitConfig(window_half_width=2))
    assert tight.status is PeakStatus.TOO_FEW_SAMPLES


def test_fit_failure_is_a_status(monkeypatch):
    class Failed:
        success = False
        message = "forced failure"

    monkeypatch.setattr(sweep_mod, "least_squares", lambda *a, **k: Failed())
    peak = find_peak(FocusCurve.from_samples(POSITIONS, gaussian_curve(105.0, POSITIONS)))
    assert peak.status is PeakStatus.FIT_FAILED and "forced failure" in peak.reason


# --- image-level sweeps ------------------------------------------------------------------------------------------
def textured_image(seed: int, shape=(120, 160)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = (rng.random((shape[0] // 3, shape[1] // 3)) * 255).astype(np.float32)
    return np.clip(cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC), 0, 255)


def blur_sweep(image: np.ndarray, positions: np.ndarray, focus_position: float, rng, blur_per_unit=0.5):
    """Frames (uint8) whose Gaussian blur grows linearly with |position - focus_position|, plus sensor noise."""
    frames = []
    for p in positions:
        sigma = blur_per_unit * abs(p - focus_position)
        frame = image if sigma < 0.05 else cv2.GaussianBlur(image, (0, 0), sigma)
        frames.append(np.clip(frame + rng.normal(0.0, 1.0, frame.shape), 0, 255).astype(np.uint8))
    return frames


@pytest.mark.parametrize("focus_position", [8.0, 8.3, 7.6])
def test_blur_sweep_sub_step_recovery_with_every_measure(focus_position, rng):
    positions = np.arange(17.0)
    frames = blur_sweep(textured_image(11), positions, focus_position, rng)
    for name in sorted(FOCUS_MEASURES):
        peak = analyse_sweep(frames, positions, method=name)
        assert peak.status is PeakStatus.OK, (name, peak.reason)
        # Gaussian blur does not make an exactly Gaussian curve: model bias stays below 0.1 step here
        assert abs(peak.peak_position - focus_position) < 0.1, name


def test_blur_sweep_descending_with_roi_and_timestamps(rng):
    positions = np.linspace(300.0, 200.0, 21)  # descending, 5 units per step
    frames = blur_sweep(textured_image(12, (140, 180)), positions, 252.0, rng, blur_per_unit=0.1)
    roi = Roi.centered(frames[0].shape, 0.6)
    peak = analyse_sweep(frames, positions, roi=roi, timestamps_s=np.arange(21) * 0.033)
    assert peak.status is PeakStatus.OK
    assert abs(peak.peak_position - 252.0) < 0.1 * 5.0
    assert peak.curve.timestamps_s is not None and peak.curve.timestamps_s[0] == pytest.approx(20 * 0.033)


def test_textureless_sweep_is_flat(rng):
    frames = [np.clip(128 + rng.normal(0, 1.0, (60, 80)), 0, 255).astype(np.uint8) for _ in range(11)]
    peak = analyse_sweep(frames, np.arange(11.0))
    assert peak.status is PeakStatus.FLAT
    black = [np.zeros((60, 80), np.uint8)] * 11
    assert analyse_sweep(black, np.arange(11.0)).status is PeakStatus.FLAT


# --- bad input ---------------------------------------------------------------------------------------------------
def test_bad_sweep_input_raises_clear_errors():
    frames = [textured_image(1, (30, 40)).astype(np.uint8)] * 5
    pos = np.arange(5.0)
    with pytest.raises(InvalidInputError, match="5 frames but 4 lens positions"):
        focus_curve(frames, pos[:4])
    with pytest.raises(InvalidInputError, match=r"lens_positions\[2\] is nan"):
        focus_curve(frames, [0, 1, float("nan"), 3, 4])
    with pytest.raises(InvalidInputError, match="infinite|finite"):
        focus_curve(frames, [0, 1, float("inf"), 3, 4])
    with pytest.raises(InvalidInputError, match="frame 3 has shape"):
        focus_curve(frames[:3] + [np.zeros((31, 40), np.uint8)] + frames[4:], pos)
    with pytest.raises(InvalidInputError, match="frame 1:.*NaN"):
        focus_curve([np.ones((30, 40))] + [np.full((30, 40), np.nan)] + [np.ones((30, 40))] * 3, pos)
    with pytest.raises(InvalidInputError, match="unknown focus measure"):
        focus_curve(frames, pos, method="nope")
    with pytest.raises(InvalidInputError, match="timestamps_s"):
        focus_curve(frames, pos, timestamps_s=[0, 1])
    with pytest.raises(InvalidInputError, match="outside"):
        focus_curve(frames, pos, roi=Roi(30, 0, 20, 20))
    with pytest.raises(InvalidInputError, match="frame 0 is a list"):
        focus_curve([[[1, 2]]] * 5, pos)


def test_bad_curves_and_configs():
    with pytest.raises(InvalidInputError, match="strictly increasing"):
        FocusCurve(np.array([0.0, 2.0, 1.0]), np.array([1.0, 2.0, 3.0]))
    with pytest.raises(InvalidInputError, match="focus_values"):
        FocusCurve.from_samples([0, 1, 2], [1.0, np.nan, 2.0])
    with pytest.raises(InvalidInputError, match="entries"):
        FocusCurve.from_samples([0, 1, 2], [1.0, 2.0])
    for bad in ({"model": "cubic"}, {"window_half_width": 1}, {"min_samples": 2}, {"secondary_peak_ratio": 0},
                {"flat_relative_threshold": -1.0}, {"sigma_floor_steps": float("nan")}):
        with pytest.raises(InvalidInputError):
            PeakFitConfig(**bad)
    with pytest.raises(InvalidInputError, match="FocusCurve"):
        find_peak([1, 2, 3])


def test_peak_fit_config_loads_strictly_from_a_mapping():
    cfg = from_mapping(PeakFitConfig, {"model": "quadratic", "window_half_width": 3})
    assert cfg == PeakFitConfig(model=PeakModel.QUADRATIC, window_half_width=3)
    with pytest.raises(DataFormatError, match="unknown key"):
        from_mapping(PeakFitConfig, {"half_width": 3})
    with pytest.raises(DataFormatError, match="model"):
        from_mapping(PeakFitConfig, {"model": "spline"})


def test_a_maximum_on_a_flat_stretch_to_the_range_end_is_no_peak():
    # a real webcam's lens does not move over its first focus values: the curve is flat there, then falls
    x = np.arange(0.0, 100.0, 5.0)
    y = np.where(x < 40, 1.0, np.exp(-0.5 * ((x - 40) / 15) ** 2)) + 0.002 * np.sin(x)
    peak = find_peak(FocusCurve(x, y))
    assert peak.status is PeakStatus.PEAK_AT_EDGE and "flat stretch" in peak.reason
    assert find_peak(FocusCurve(x, y), PeakFitConfig(min_side_drop=0.0)).ok  # the test off: a spurious "peak"
    # a real peak inside the range is unaffected
    y2 = np.exp(-0.5 * ((x - 47.0) / 12) ** 2)
    assert find_peak(FocusCurve(x, y2)).peak_position == pytest.approx(47.0, abs=0.05)


def test_region_grid_covers_the_frame():
    from slamscale.sweep_regions import grid_rois

    cells = grid_rois((481, 641), 4, 4)
    assert len(cells) == 16
    assert sum(roi.width * roi.height for _, _, roi in cells) == 481 * 641
    assert cells[-1][2].x + cells[-1][2].width == 641 and cells[-1][2].y + cells[-1][2].height == 481
