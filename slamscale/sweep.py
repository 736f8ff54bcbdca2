"""A focus sweep (frames at known lens positions) -> focus curve -> sub-step peak lens position and its sigma.

Defocus blur grows about linearly with the lens displacement from best focus, so focus measures fall off roughly
like a Gaussian (or Lorentzian) of lens position around the peak. The peak is found by a weighted least-squares
fit of a Gaussian-plus-offset (or, as an alternative, a quadratic) over a window of samples around the sampled
maximum; its sigma comes from the fit covariance scaled by the residual variance, floored at a fraction of the
sampling step. Curves that cannot give a trustworthy peak come back with a PeakStatus and a reason.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import find_peaks

from slamscale.errors import InvalidInputError
from slamscale.focus import DEFAULT_FOCUS_MEASURE, FOCUS_MEASURES, Roi, focus_measure
from slamscale.stats import MAD_TO_STD

logger = logging.getLogger(__name__)

__all__ = [
    "FocusCurve",
    "PeakFitConfig",
    "PeakModel",
    "PeakStatus",
    "SweepPeak",
    "analyse_sweep",
    "find_peak",
    "focus_curve",
]



class PeakModel(enum.Enum):
    """The curve fitted to the focus values about their maximum: a Gaussian plus offset, or a parabola."""

    GAUSSIAN = "gaussian"
    QUADRATIC = "quadratic"


class PeakStatus(enum.Enum):
    OK = "ok"
    FLAT = "flat"  # no texture / no contrast: the curve's variation is within its noise
    MULTIPLE_PEAKS = "multiple_peaks"  # a separated secondary maximum is comparable to the main one
    PEAK_AT_EDGE = "peak_at_edge"  # the maximum is at an end of the range: the true focus may lie outside it
    TOO_FEW_SAMPLES = "too_few_samples"
    FIT_FAILED = "fit_failed"


@dataclass(frozen=True, eq=False)
class FocusCurve:
    """Focus values against lens position, sorted by increasing position with distinct positions.

    lens_positions: (N,) float64, strictly increasing. focus_values: (N,) float64, the mean of the ``sample_counts``
    samples taken at each position. timestamps_s: (N,) float64 (mean per position) or None.
    Build one from raw samples (any order, repeats allowed) with :meth:`from_samples`.
    """

    lens_positions: np.ndarray
    focus_values: np.ndarray
    timestamps_s: np.ndarray | None = None
    sample_counts: np.ndarray | None = None  # (N,) int64; None means one sample per position

    def __post_init__(self) -> None:
        pos = _finite_vector("lens_positions", self.lens_positions)
        val = _finite_vector("focus_values", self.focus_values, len(pos))
        if len(pos) == 0:
            raise InvalidInputError("a focus curve needs at least one sample, got none")
        if np.any(np.diff(pos) <= 0):
            raise InvalidInputError(
                "FocusCurve lens_positions must be strictly increasing; use FocusCurve.from_samples for raw samples"
            )
        times = None if self.timestamps_s is None else _finite_vector("timestamps_s", self.timestamps_s, len(pos))
        counts = np.ones(len(pos), np.int64) if self.sample_counts is None else np.asarray(self.sample_counts)
        if counts.shape != pos.shape or not np.issubdtype(counts.dtype, np.integer) or np.any(counts < 1):
            raise InvalidInputError(f"sample_counts must be {len(pos)} integers >= 1, got {self.sample_counts!r}")
        for name, arr in (("lens_positions", pos), ("focus_values", val), ("timestamps_s", times),
                          ("sample_counts", counts.astype(np.int64))):
            if arr is not None:
                arr = arr.copy()
                arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @classmethod
    def from_samples(
        cls,
        lens_positions: Sequence[float] | np.ndarray,
        focus_values: Sequence[float] | np.ndarray,
        timestamps_s: Sequence[float] | np.ndarray | None = None,
    ) -> FocusCurve:
        """Raw samples in any order (ascending or descending sweeps, repeated positions) -> a sorted curve.

        Samples at the same position are averaged (values and timestamps) and counted in ``sample_counts``.
        """
        pos = _finite_vector("lens_positions", lens_positions)
        val = _finite_vector("focus_values", focus_values, len(pos))
        times = None if timestamps_s is None else _finite_vector("timestamps_s", timestamps_s, len(pos))
        unique, inverse, counts = np.unique(pos, return_inverse=True, return_counts=True)
        mean_val = np.bincount(inverse, weights=val) / counts
        mean_t = None if times is None else np.bincount(inverse, weights=times) / counts
        return cls(unique, mean_val, mean_t, counts.astype(np.int64))

    def __len__(self) -> int:
        return len(self.lens_positions)

    @property
    def step(self) -> float:
        """The median spacing of the lens positions (nan for a single position)."""
        return float(np.median(np.diff(self.lens_positions))) if len(self) > 1 else math.nan


@dataclass(frozen=True)
class PeakFitConfig:
    """How a focus curve's peak is fitted and when it is rejected.

    window_half_width: samples each side of the sampled maximum used by the fit (clipped at the curve's ends).
    min_samples: fewest distinct positions in the curve (and in the fit window) to attempt a fit.
    flat_relative_threshold: FLAT if max / median - 1 is below this (a curve without contrast change).
    flat_noise_factor: FLAT if max - median is below this many noise sigmas (noise from the curve's second
        differences).
    secondary_peak_ratio: MULTIPLE_PEAKS if a separated local maximum rises at least this fraction of the main
        peak's height above the curve's minimum...
    secondary_min_prominence: ...and stands out from the valley between them by at least this fraction of the main
        peak's height (and by flat_noise_factor noise sigmas), so shoulders and noise wiggles do not count.
    sigma_floor_steps: the reported peak sigma is never below this fraction of the median position step.
    model: GAUSSIAN (Gaussian plus offset, the default) or QUADRATIC (:class:`PeakModel`).
    min_side_drop: PEAK_AT_EDGE unless the curve falls, on each side of its maximum, by at least this fraction of
        its height (max - min) before the range ends: a maximum on a flat stretch that runs to an end of the range
        (a real webcam's lens that does not move over its first focus values) is no peak, the true focus may lie at
        or beyond that end. 0 turns the test off.
    """

    window_half_width: int = 4
    min_samples: int = 5
    flat_relative_threshold: float = 0.05
    flat_noise_factor: float = 3.0
    secondary_peak_ratio: float = 0.5
    secondary_min_prominence: float = 0.2
    sigma_floor_steps: float = 0.01
    model: PeakModel = PeakModel.GAUSSIAN
    min_side_drop: float = 0.05

    def __post_init__(self) -> None:
        if isinstance(self.window_half_width, bool) or not isinstance(self.window_half_width, int) \
                or self.window_half_width < 2:
            raise InvalidInputError(f"window_half_width must be an integer >= 2, got {self.window_half_width!r}")
        if isinstance(self.min_samples, bool) or not isinstance(self.min_samples, int) or self.min_samples < 3:
            raise InvalidInputError(f"min_samples must be an integer >= 3, got {self.min_samples!r}")
        for name in ("flat_relative_threshold", "flat_noise_factor", "secondary_min_prominence",
                     "sigma_floor_steps", "min_side_drop"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise InvalidInputError(f"{name} must be a finite number >= 0, got {value!r}")
        if not isinstance(self.secondary_peak_ratio, (int, float)) or not (0 < self.secondary_peak_ratio <= 1):
            raise InvalidInputError(f"secondary_peak_ratio must be in (0, 1], got {self.secondary_peak_ratio!r}")
        if not isinstance(self.model, PeakModel):
            raise InvalidInputError(f"model must be a PeakModel ({', '.join(m.value for m in PeakModel)}), got "
                                    f"{self.model!r}")


@dataclass(frozen=True)
class SweepPeak:
    """The sweep's best-focus lens position, or why there is none.

    peak_position / peak_sigma: lens-position units; nan unless status is OK. peak_focus_value: the fitted focus
    value at the peak (nan unless OK). fit_window: (first, last) indices (inclusive) into ``curve`` used by the fit.
    """

    status: PeakStatus
    reason: str
    peak_position: float
    peak_sigma: float
    curve: FocusCurve
    fit_window: tuple[int, int] | None
    model: PeakModel
    peak_focus_value: float = math.nan

    @property
    def ok(self) -> bool:
        return self.status is PeakStatus.OK


def _finite_vector(name: str, value, length: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a sequence of numbers, got {type(value).__name__}") from None
    if arr.ndim != 1:
        raise InvalidInputError(f"{name} must be one-dimensional (N,), got shape {arr.shape}")
    if length is not None and len(arr) != length:
        raise InvalidInputError(f"{name} has {len(arr)} entries but there are {length} lens positions")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise InvalidInputError(f"{name}[{bad[0]}] is {float(arr[bad[0]])}: every entry must be finite")
    return arr


# --- the curve ---------------------------------------------------------------------------------------------------
def focus_curve(
    frames: Sequence[np.ndarray],
    lens_positions: Sequence[float] | np.ndarray,
    *,
    timestamps_s: Sequence[float] | np.ndarray | None = None,
    roi: Roi | None = None,
    method: str = DEFAULT_FOCUS_MEASURE,
) -> FocusCurve:
    """Frames (each (H, W) or (H, W, 3), all the same size) at ``lens_positions`` (N,) -> a FocusCurve. A sweep too
    short for a peak is not an error here: :func:`find_peak` rejects it as TOO_FEW_SAMPLES."""
    if method not in FOCUS_MEASURES:
        raise InvalidInputError(f"unknown focus measure {method!r}; choose one of {sorted(FOCUS_MEASURES)}")
    if isinstance(frames, np.ndarray) and frames.ndim in (2,):
        raise InvalidInputError("frames must be a sequence of images, got a single 2-D array")
    frames = list(frames)
    positions = _finite_vector("lens_positions", lens_positions)
    if len(frames) != len(positions):
        raise InvalidInputError(f"got {len(frames)} frames but {len(positions)} lens positions: they must match")
    if timestamps_s is not None:
        _finite_vector("timestamps_s", timestamps_s, len(positions))
    values = np.empty(len(frames))
    shape0 = None
    for i, frame in enumerate(frames):
        if not isinstance(frame, np.ndarray):
            raise InvalidInputError(f"frame {i} is a {type(frame).__name__}, not a numpy image")
        if shape0 is None:
            shape0 = frame.shape
        elif frame.shape != shape0:
            raise InvalidInputError(f"frame {i} has shape {frame.shape} but frame 0 has {shape0}: all must match")
        try:
            values[i] = focus_measure(frame, roi, method)
        except InvalidInputError as exc:
            raise InvalidInputError(f"frame {i}: {exc}") from None
    return FocusCurve.from_samples(positions, values, timestamps_s)


# --- the peak ----------------------------------------------------------------------------------------------------
def _noise_sigma(values: np.ndarray) -> float:
    """Robust per-sample noise of a smooth curve: MAD of second differences / sqrt(6) (0 if too short)."""
    if len(values) < 4:
        return 0.0
    d2 = np.diff(values, 2)
    return float(MAD_TO_STD * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


def _reject(status: PeakStatus, reason: str, curve: FocusCurve, config: PeakFitConfig,
            window: tuple[int, int] | None = None) -> SweepPeak:
    logger.debug("sweep peak rejected (%s): %s", status.name, reason)
    return SweepPeak(status, reason, math.nan, math.nan, curve, window, config.model)


def _secondary_peak(values: np.ndarray, i_max: int, noise: float, config: PeakFitConfig) -> str | None:
    """A reason string if a separated local maximum other than ``i_max`` is comparable to it, else None."""
    base = float(values.min())
    height = float(values[i_max]) - base
    padded = np.concatenate([[base], values, [base]])  # lets a maximum at an end count as a local maximum
    min_prominence = max(config.secondary_min_prominence * height, config.flat_noise_factor * noise)
    peaks, props = find_peaks(padded, prominence=min_prominence if min_prominence > 0 else None)
    for p, prom in zip(peaks - 1, props.get("prominences", np.zeros(len(peaks)))):
        if p == i_max:
            continue
        ratio = (float(values[p]) - base) / height
        if ratio >= config.secondary_peak_ratio:
            return (f"a second maximum at index {p} reaches {ratio:.0%} of the main peak (index {i_max}) "
                    f"above the curve's minimum, separated by a dip of {prom / height:.0%}")
    return None


def _fit_gaussian(x: np.ndarray, y: np.ndarray, w: np.ndarray, step: float):
    """Weighted fit y = c + a exp(-(x - mu)^2 / (2 s^2)); returns (params, covariance or None, dof)."""
    span = float(x[-1] - x[0])
    i = int(np.argmax(y))
    c0 = float(y.min())
    a0 = max(float(y[i]) - c0, 1e-12 * max(abs(float(y[i])), 1.0))
    above = y - c0 > 0.5 * a0
    s0 = max(float(np.sum(above)) * step / 2.355, step / 2.0)
    p0 = np.array([a0, float(x[i]), s0, c0])
    lower = [0.0, x[0] - span, 0.05 * step, -np.inf]
    upper = [np.inf, x[-1] + span, 50.0 * span, np.inf]
    p0 = np.clip(p0, np.array(lower) + 1e-12, np.array(upper) - 1e-12)
    scale = max(a0, 1e-300)

    def residuals(p):
        return w * ((p[3] + p[0] * np.exp(-0.5 * ((x - p[1]) / p[2]) ** 2)) - y) / scale

    res = least_squares(residuals, p0, bounds=(lower, upper), x_scale=[a0, step, step, a0], method="trf",
                        xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=2000)
    if not res.success:
        return None, None, 0, f"least squares did not converge: {res.message}"
    jac = res.jac * scale  # residuals were divided by scale
    return res.x, jac, len(x) - 4, None


def _fit_quadratic(x: np.ndarray, y: np.ndarray, w: np.ndarray, step: float):
    """Weighted fit y = q0 + q1 t + q2 t^2 with t = (x - x_mid) / step; returns mu-ready params and Jacobian."""
    x_mid = float(np.mean(x))
    t = (x - x_mid) / step
    design = np.stack([np.ones_like(t), t, t * t], axis=1) * w[:, None]
    q, *_ = np.linalg.lstsq(design, w * y, rcond=None)
    return (q, x_mid), design, len(x) - 3, None


def find_peak(curve: FocusCurve, config: PeakFitConfig = PeakFitConfig()) -> SweepPeak:
    """Best-focus lens position of ``curve`` with sub-step precision and its sigma, or a rejection status."""
    if not isinstance(curve, FocusCurve):
        raise InvalidInputError(f"curve must be a FocusCurve, got {type(curve).__name__}")
    n = len(curve)
    if n < max(config.min_samples, 3):
        return _reject(PeakStatus.TOO_FEW_SAMPLES,
                       f"{n} distinct lens positions; at least {config.min_samples} are needed", curve, config)
    x, y = curve.lens_positions, curve.focus_values
    counts = curve.sample_counts.astype(np.float64)
    i_max = int(np.argmax(y))
    peak, median = float(y[i_max]), float(np.median(y))
    noise = _noise_sigma(y)
    if peak <= 0.0 or peak == float(y.min()):
        return _reject(PeakStatus.FLAT, f"no contrast: every focus value is {peak:g}", curve, config)
    relative = peak / median - 1.0 if median > 0 else math.inf
    if relative < config.flat_relative_threshold or peak - median <= config.flat_noise_factor * noise:
        return _reject(PeakStatus.FLAT,
                       f"focus varies by only {relative:.1%} (max/median - 1) with noise {noise:.3g}; "
                       f"need > {config.flat_relative_threshold:.1%} and > {config.flat_noise_factor:g} noise sigmas",
                       curve, config)
    if i_max in (0, n - 1):
        end = "first" if i_max == 0 else "last"
        return _reject(PeakStatus.PEAK_AT_EDGE,
                       f"the maximum is at the {end} lens position {x[i_max]:g}: the true focus may lie outside "
                       f"the swept range [{x[0]:g}, {x[-1]:g}]", curve, config)
    height = peak - float(y.min())
    for side, values, end in (("first", y[:i_max], x[0]), ("last", y[i_max + 1:], x[-1])):
        drop = (peak - float(values.min())) / height
        if drop < config.min_side_drop:
            return _reject(PeakStatus.PEAK_AT_EDGE,
                           f"the curve falls by only {drop:.1%} of its height between its maximum at {x[i_max]:g} and "
                           f"the {side} lens position {end:g} (need {config.min_side_drop:.0%}): a flat stretch to "
                           "the end of the range, the true focus may lie at or beyond it", curve, config)
    secondary = _secondary_peak(y, i_max, noise, config)
    if secondary is not None:
        return _reject(PeakStatus.MULTIPLE_PEAKS, secondary, curve, config)

    lo, hi = max(0, i_max - config.window_half_width), min(n - 1, i_max + config.window_half_width)
    window = (lo, hi)
    n_params = 4 if config.model is PeakModel.GAUSSIAN else 3
    if hi - lo + 1 < max(config.min_samples, n_params + 1):
        return _reject(PeakStatus.TOO_FEW_SAMPLES,
                       f"the fit window {window} holds {hi - lo + 1} samples; the {config.model.value} model needs at "
                       f"least {max(config.min_samples, n_params + 1)}", curve, config, window)
    xs, ys, ws = x[lo : hi + 1], y[lo : hi + 1], np.sqrt(counts[lo : hi + 1])
    step = curve.step
    if config.model is PeakModel.GAUSSIAN:
        params, jac, dof, error = _fit_gaussian(xs, ys, ws, step)
    else:
        params, jac, dof, error = _fit_quadratic(xs, ys, ws, step)
    if error is not None:
        return _reject(PeakStatus.FIT_FAILED, error, curve, config, window)

    if config.model is PeakModel.GAUSSIAN:
        a, mu, s, c = (float(v) for v in params)
        model_y = c + a * np.exp(-0.5 * ((xs - mu) / s) ** 2)
        grad = np.array([0.0, 1.0, 0.0, 0.0])
        peak_value = a + c
        if a <= 0:
            return _reject(PeakStatus.FIT_FAILED, "the fitted Gaussian has no positive amplitude", curve, config,
                           window)
    else:
        (q, x_mid) = params
        if q[2] >= 0:
            return _reject(PeakStatus.FIT_FAILED, "the fitted quadratic opens upwards (no maximum)", curve, config,
                           window)
        t_peak = -q[1] / (2.0 * q[2])
        mu = x_mid + step * t_peak
        t = (xs - x_mid) / step
        model_y = q[0] + q[1] * t + q[2] * t * t
        grad = step * np.array([0.0, -1.0 / (2.0 * q[2]), q[1] / (2.0 * q[2] ** 2)])
        peak_value = float(q[0] + q[1] * t_peak + q[2] * t_peak**2)

    if not (x[0] <= mu <= x[-1]):
        return _reject(PeakStatus.PEAK_AT_EDGE,
                       f"the fitted peak {mu:g} lies outside the swept range [{x[0]:g}, {x[-1]:g}]",
                       curve, config, window)
    if not (xs[0] <= mu <= xs[-1]):
        return _reject(PeakStatus.FIT_FAILED,
                       f"the fitted peak {mu:g} lies outside its fit window [{xs[0]:g}, {xs[-1]:g}]",
                       curve, config, window)
    resid = ws * (model_y - ys)
    residual_var = float(resid @ resid) / dof
    try:
        cov_unit = np.linalg.pinv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return _reject(PeakStatus.FIT_FAILED, "singular fit covariance", curve, config, window)
    var_mu = float(grad @ cov_unit @ grad) * residual_var
    if not math.isfinite(var_mu) or var_mu < 0:
        return _reject(PeakStatus.FIT_FAILED, f"non-finite peak variance {var_mu!r}", curve, config, window)
    sigma = max(math.sqrt(var_mu), config.sigma_floor_steps * step)
    return SweepPeak(PeakStatus.OK, "ok", float(mu), float(sigma), curve, window, config.model, float(peak_value))


def analyse_sweep(
    frames: Sequence[np.ndarray],
    lens_positions: Sequence[float] | np.ndarray,
    *,
    timestamps_s: Sequence[float] | np.ndarray | None = None,
    roi: Roi | None = None,
    method: str = DEFAULT_FOCUS_MEASURE,
    config: PeakFitConfig = PeakFitConfig(),
) -> SweepPeak:
    """Frames at known lens positions -> focus curve (``method`` within ``roi``) -> :func:`find_peak`."""
    curve = focus_curve(frames, lens_positions, timestamps_s=timestamps_s, roi=roi, method=method)
    return find_peak(curve, config)
