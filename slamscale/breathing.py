"""Focus breathing measured from the frames of a focus sweep: image magnification against lens position, registered
with OpenCV, and what the thin lens predicts for it.

Moving the lens to focus nearer moves it away from the sensor (image distance v grows) and magnifies the whole image
about the optical axis by v / v_ref (chief rays through the lens centre), whatever the scene depth. Each frame is
registered to the reference frame by OpenCV's ECC (``cv2.findTransformECC``, an affine motion) after the same
Gaussian blur of both (defocus differs between frames; the blur makes the two comparable), optionally on downsampled
copies (magnification does not depend on resolution); the magnification is sqrt(det) of the affine's linear part.

The thin lens with an actuator that moves the lens linearly in its drive predicts a magnification linear in the lens
position once the lens moves: m(p) = 1 + k max(0, p - p0) (a voice coil does not move below the current that
overcomes its spring preload, p0). :func:`fit_linear_actuator_breathing` fits that prediction and reports what real
optics leave over. With the lens at its rest position focused at infinity (v_ref = f), the thin lens also turns a
magnification into the distance in focus, u = f m / (m - 1) (:func:`focus_distance_in_focal_lengths`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import cv2
import numpy as np

from slamscale.errors import InvalidInputError

__all__ = ["BreathingMeasurement", "LinearActuatorBreathing", "RegistrationStatus", "fit_linear_actuator_breathing",
           "focus_distance_in_focal_lengths", "measure_breathing"]


class RegistrationStatus(enum.Enum):
    OK = "ok"
    FAILED = "failed"  # ECC did not converge or its correlation is below min_correlation


@dataclass(frozen=True)
class BreathingMeasurement:
    """Per frame (N,): lens_positions, magnification relative to the reference frame (nan where registration
    failed), shift_px (N, 2) the affine's translation at full resolution (x, y), correlation (ECC), status and
    reason; reference_index."""

    lens_positions: np.ndarray
    magnification: np.ndarray
    shift_px: np.ndarray
    correlation: np.ndarray
    status: tuple[RegistrationStatus, ...]
    reasons: tuple[str, ...]
    reference_index: int

    @property
    def ok(self) -> np.ndarray:
        return np.array([s is RegistrationStatus.OK for s in self.status])


def _prepare(frame: np.ndarray, downsample: int, blur_sigma_px: float) -> np.ndarray:
    grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    f = grey.astype(np.float32) / 255.0
    for _ in range(int(math.log2(downsample))):
        f = cv2.pyrDown(f)
    return cv2.GaussianBlur(f, (0, 0), blur_sigma_px)


def measure_breathing(frames, lens_positions, *, reference_index: int = 0, downsample: int = 1,
                      blur_sigma_px: float = 2.0, min_correlation: float = 0.9) -> BreathingMeasurement:
    """Magnification of every frame against ``frames[reference_index]`` (see the module docstring).

    frames: N images (H, W) or (H, W, 3) uint8 of one size; lens_positions: (N,); downsample: 1, 2, 4 ...;
    blur_sigma_px: Gaussian sigma applied to both images, in downsampled pixels (downsampling by 2 runs ~5x faster
    and biases the magnification by ~2e-4 on test images, against ~1e-4 at full resolution); min_correlation: a
    registration whose ECC correlation is below it is FAILED (its magnification nan).
    """
    frames = list(frames)
    positions = np.asarray(lens_positions, dtype=np.float64)
    if len(frames) != len(positions) or len(frames) < 2:
        raise InvalidInputError(f"need >= 2 frames with one lens position each, got {len(frames)} and "
                                f"{len(positions)}")
    if not 0 <= reference_index < len(frames):
        raise InvalidInputError(f"reference_index {reference_index} outside the {len(frames)} frames")
    if downsample < 1 or downsample & (downsample - 1):
        raise InvalidInputError(f"downsample must be a power of two, got {downsample}")
    shapes = {f.shape[:2] for f in frames}
    if len(shapes) != 1:
        raise InvalidInputError(f"all frames must have one size, got {sorted(shapes)}")
    reference = _prepare(frames[reference_index], downsample, blur_sigma_px)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-7)
    n = len(frames)
    magnification, shift, correlation = np.full(n, math.nan), np.full((n, 2), math.nan), np.full(n, math.nan)
    status, reasons = [], []
    for k, frame in enumerate(frames):
        warp = np.eye(2, 3, dtype=np.float32)
        try:
            cc, warp = cv2.findTransformECC(reference, _prepare(frame, downsample, blur_sigma_px), warp,
                                            cv2.MOTION_AFFINE, criteria, None, 5)
        except cv2.error as exc:
            status.append(RegistrationStatus.FAILED)
            reasons.append(f"ECC did not converge: {str(exc).strip().splitlines()[-1]}")
            continue
        correlation[k] = cc
        if cc < min_correlation:
            status.append(RegistrationStatus.FAILED)
            reasons.append(f"ECC correlation {cc:.3f} below {min_correlation}")
            continue
        linear = warp[:, :2].astype(np.float64)
        magnification[k] = math.sqrt(abs(np.linalg.det(linear)))
        shift[k] = warp[:, 2] * downsample
        status.append(RegistrationStatus.OK)
        reasons.append("ok")
    return BreathingMeasurement(positions, magnification, shift, correlation, tuple(status), tuple(reasons),
                                reference_index)


@dataclass(frozen=True)
class LinearActuatorBreathing:
    """The thin lens with a linear actuator fitted to measured magnifications: m = 1 + slope * max(0, p - p0).

    dead_zone_end (p0) and slope_per_unit in lens-position units; predicted (N,) at the measured positions;
    residual (N,) measured - predicted; rms_residual and max_abs_residual (magnification, e.g. 0.001 = 0.1 %)."""

    dead_zone_end: float
    slope_per_unit: float
    predicted: np.ndarray
    residual: np.ndarray
    rms_residual: float
    max_abs_residual: float


def fit_linear_actuator_breathing(lens_positions, magnification, grid_step: float = 0.25) -> LinearActuatorBreathing:
    """Least-squares fit of m = 1 + k max(0, p - p0) to finite magnifications: p0 searched on a grid of
    ``grid_step`` over the measured span, k in closed form for each p0."""
    p = np.asarray(lens_positions, dtype=np.float64)
    m = np.asarray(magnification, dtype=np.float64)
    good = np.isfinite(m) & np.isfinite(p)
    if good.sum() < 3:
        raise InvalidInputError(f"need >= 3 finite magnifications to fit, got {int(good.sum())}")
    pg, yg = p[good], m[good] - 1.0
    best = None
    for p0 in np.arange(pg.min(), pg.max(), grid_step):
        x = np.maximum(0.0, pg - p0)
        xx = float(x @ x)
        if xx == 0.0:
            continue
        k = float(x @ yg) / xx
        cost = float(np.sum((yg - k * x) ** 2))
        if best is None or cost < best[0]:
            best = (cost, float(p0), k)
    if best is None:
        raise InvalidInputError("the lens positions do not span a range to fit")
    _, p0, k = best
    predicted = 1.0 + k * np.maximum(0.0, p - p0)
    residual = m - predicted
    r = residual[good]
    return LinearActuatorBreathing(p0, k, predicted, residual, float(np.sqrt(np.mean(r * r))),
                                   float(np.max(np.abs(r))))


def focus_distance_in_focal_lengths(magnification) -> np.ndarray:
    """u / f = m / (m - 1): the distance in focus (in focal lengths) of a thin lens whose image distance is m times
    its infinity-focus one; inf for m <= 1 (at or beyond infinity)."""
    m = np.asarray(magnification, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(m > 1.0, m / (m - 1.0), math.inf)
