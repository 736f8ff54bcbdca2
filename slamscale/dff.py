"""DffObservation: the metric distance to the focused plane, with an honest sigma, from an autofocus-lock reading
(as the paper does) or from a focus sweep with a sub-step peak fit; and the paper's scale unit (eq. 2).

Units: distances in mm along the optical axis from the lens; lens positions in the calibration's own unit (motor
ticks, driver code, dioptres). sigma values are one standard deviation.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from slamscale.calibration import LinearDioptreModel
from slamscale.camera_api import DEFAULT_SIGMA_POLICY, FocusModel, FocusReading, SigmaPolicy
from slamscale.errors import CalibrationError, InvalidInputError, OutOfRangeError
from slamscale.focus import Roi, check_roi
from slamscale.lens import Sensor, ThinLens
from slamscale.validate import finite_float, positive_float

if TYPE_CHECKING:  # pragma: no cover
    from slamscale.calibration import LensPositionModel
    from slamscale.sweep import PeakFitConfig, SweepPeak


class DffSource(enum.Enum):
    AF_LOCK = "af_lock"
    SWEEP = "sweep"


class DffStatus(enum.Enum):
    OK = "ok"
    REJECTED = "rejected"


@dataclass(frozen=True)
class DffObservation:
    """A depth-from-focus observation of the focused plane.

    ``distance_mm`` / ``sigma_mm`` are NaN when ``status`` is REJECTED; ``reason`` then says why.
    ``roi`` is the autofocus window (a :class:`slamscale.focus.Roi`) in the image the focus was measured on, if known.
    """

    status: DffStatus
    reason: str
    distance_mm: float
    sigma_mm: float
    lens_position: float
    lens_position_sigma: float
    source: DffSource
    roi: Roi | None = None
    timestamp_s: float | None = None

    @property
    def ok(self) -> bool:
        return self.status is DffStatus.OK

    @property
    def relative_sigma(self) -> float:
        return self.sigma_mm / self.distance_mm if self.ok else math.nan

    def to_dict(self) -> dict:
        out = {
            "status": self.status.value,
            "distance_mm": None if math.isnan(self.distance_mm) else self.distance_mm,
            "sigma_mm": None if math.isnan(self.sigma_mm) else self.sigma_mm,
            "lens_position": None if math.isnan(self.lens_position) else self.lens_position,
            "lens_position_sigma": None if math.isnan(self.lens_position_sigma) else self.lens_position_sigma,
            "source": self.source.value,
        }
        if self.status is DffStatus.REJECTED:
            out["reason"] = self.reason
        if self.roi is not None:
            out["roi"] = list(self.roi.as_tuple())
        if self.timestamp_s is not None:
            out["timestamp_s"] = self.timestamp_s
        return out


def _rejected(reason: str, source: DffSource, position: float = math.nan, roi=None, timestamp_s=None) -> DffObservation:
    return DffObservation(DffStatus.REJECTED, reason, math.nan, math.nan, position, math.nan, source, roi, timestamp_s)


def observation_from_position(
    lens_position: float,
    lens_position_sigma: float,
    model: "LensPositionModel",
    *,
    source: DffSource = DffSource.AF_LOCK,
    roi: Roi | None = None,
    timestamp_s: float | None = None,
    focal_length_mm: float | None = None,
) -> DffObservation:
    """Distance and sigma from a lens position through a calibration model (first-order propagation).

    A position outside the model's calibrated range is a REJECTED observation, not an exception: an autofocus
    that locked at the end of its travel says nothing reliable about the distance. So is a distance not beyond
    ``focal_length_mm`` (when given): no real lens focuses there, the calibration does not describe this camera.
    """
    f_mm = None if focal_length_mm is None else positive_float("focal_length_mm", focal_length_mm)
    position = finite_float("lens_position", lens_position)
    position_sigma = finite_float("lens_position_sigma", lens_position_sigma)
    if position_sigma < 0:
        raise InvalidInputError(f"lens_position_sigma must be >= 0 (a standard deviation), got {position_sigma!r}")
    roi_t = None if roi is None else check_roi("roi", roi)
    try:
        distance_mm = model.object_distance_mm(position)
        sigma_mm = model.distance_sigma_mm(position, position_sigma)
    except OutOfRangeError as exc:
        return _rejected(f"lens position outside the calibrated range: {exc}", source, position, roi_t, timestamp_s)
    if not (math.isfinite(distance_mm) and distance_mm > 0):
        return _rejected(f"lens position {position:g} maps to no finite distance (focused at infinity)", source,
                         position, roi_t, timestamp_s)
    if f_mm is not None and distance_mm <= f_mm:
        return _rejected(f"lens position {position:g} maps to {distance_mm:.6g} mm, not beyond the focal length "
                         f"{f_mm:g} mm: that is no distance a lens focuses at; the calibration does not describe this "
                         "camera", source, position, roi_t, timestamp_s)
    return DffObservation(DffStatus.OK, "", float(distance_mm), float(sigma_mm), position, position_sigma, source,
                          roi_t, timestamp_s)


def observation_from_reading(
    reading: FocusReading,
    model: FocusModel | None = None,
    *,
    position_sigma: float | None = None,
    sigma_policy: SigmaPolicy = DEFAULT_SIGMA_POLICY,
    roi: Roi | None = None,
    focal_length_mm: float | None = None,
) -> DffObservation:
    """The one path from a camera API's focus reading to a distance with its sigma.

    model: the calibration of this camera unit (anything with ``object_distance_mm`` and ``distance_sigma_mm``,
    e.g. a slamscale.calibration model); None for physical dioptres (Camera2 CALIBRATED / APPROXIMATE, libcamera),
    which are read as they are (:meth:`~slamscale.calibration.LinearDioptreModel.physical_dioptres`).
    position_sigma: the reading's 1-sigma in its own unit; None: the library's one policy,
    ``sigma_policy.position_sigma(reading)`` (:class:`slamscale.camera_api.SigmaPolicy`).

    Expected failures come back as a REJECTED observation with the reason, never as an exception: focus at infinity
    (0 D), a position outside the calibrated range, a distance not beyond ``focal_length_mm`` (when given). A reading
    with no physical unit and no ``model`` is a caller error (CalibrationError: pass the camera's calibration).
    """
    if model is None:
        if not reading.has_physical_unit:
            raise CalibrationError(
                f"a {reading.unit.name} reading ({reading.calibration_level.name}, from {reading.source.name}) has no "
                "physical unit: pass a calibration model (slamscale.calibration) fitted for this camera")
        model = LinearDioptreModel.physical_dioptres()
    sigma = sigma_policy.position_sigma(reading) if position_sigma is None else position_sigma
    if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not math.isfinite(sigma) or sigma < 0:
        raise InvalidInputError(f"position_sigma must be a finite number >= 0 (the reading's unit), got {sigma!r}")
    return observation_from_position(reading.value, sigma, model, source=DffSource.AF_LOCK, roi=roi,
                                     timestamp_s=reading.timestamp_s, focal_length_mm=focal_length_mm)


def observation_from_af_lock(
    lens_position: float,
    model: "LensPositionModel",
    *,
    lens_position_sigma: float,
    roi: Roi | None = None,
    timestamp_s: float | None = None,
    focal_length_mm: float | None = None,
) -> DffObservation:
    """The paper's reading: the lens position reported after a successful autofocus lock.

    ``lens_position_sigma`` must describe how far an AF lock lands from the true focus in position units (the AF's
    fine step over sqrt(12), its hysteresis and the calibration's residual RMS, combined): see
    :func:`af_lock_position_sigma`. There is no default because a made-up one would be a dishonest sigma.
    """
    return observation_from_position(lens_position, lens_position_sigma, model, source=DffSource.AF_LOCK, roi=roi,
                                     timestamp_s=timestamp_s, focal_length_mm=focal_length_mm)


def af_lock_position_sigma(fine_step: float, hysteresis: float = 0.0, calibration_rms: float = 0.0) -> float:
    """Standard deviation of an AF-lock position: uniform quantisation by the fine step (step / sqrt 12), a
    direction-dependent hysteresis of +-``hysteresis`` (uniform sign: std = hysteresis) and the calibration's RMS
    residual, added in quadrature. All in lens-position units."""
    step = positive_float("fine_step", fine_step)
    return math.sqrt(step * step / 12.0 + float(hysteresis) ** 2 + float(calibration_rms) ** 2)


def observation_from_peak(
    peak: "SweepPeak",
    model: "LensPositionModel",
    *,
    extra_position_sigma: float = 0.0,
    roi: Roi | None = None,
    timestamp_s: float | None = None,
    focal_length_mm: float | None = None,
) -> DffObservation:
    """Distance from a fitted sweep peak. A rejected peak gives a rejected observation carrying its reason.

    ``extra_position_sigma`` adds (in quadrature) position uncertainty the sweep cannot see, e.g. the calibration's
    residual RMS or actuator hysteresis between calibration and use.
    """
    if not peak.ok:
        return _rejected(f"{peak.status.value}: {peak.reason}", DffSource.SWEEP,
                         roi=None if roi is None else check_roi("roi", roi), timestamp_s=timestamp_s)
    sigma = math.hypot(float(peak.peak_sigma), float(extra_position_sigma))
    return observation_from_position(peak.peak_position, sigma, model, source=DffSource.SWEEP, roi=roi,
                                     timestamp_s=timestamp_s, focal_length_mm=focal_length_mm)


def observation_from_sweep(
    frames: Sequence[np.ndarray],
    lens_positions: Sequence[float],
    model: "LensPositionModel",
    *,
    roi: "Roi | None" = None,
    timestamps_s: Sequence[float] | None = None,
    method: str | None = None,
    config: "PeakFitConfig | None" = None,
    extra_position_sigma: float = 0.0,
    focal_length_mm: float | None = None,
) -> DffObservation:
    """Focus sweep (frames at known lens positions) -> sub-step peak -> distance and sigma (a distance not beyond
    ``focal_length_mm``, when given, is rejected)."""
    from slamscale import sweep as sweep_mod

    kwargs = {"timestamps_s": timestamps_s, "roi": roi}
    if method is not None:
        kwargs["method"] = method
    if config is not None:
        kwargs["config"] = config
    peak = sweep_mod.analyse_sweep(frames, lens_positions, **kwargs)
    t = None if timestamps_s is None or len(timestamps_s) == 0 else float(np.median(np.asarray(timestamps_s)))
    return observation_from_peak(peak, model, extra_position_sigma=extra_position_sigma, roi=roi, timestamp_s=t,
                                 focal_length_mm=focal_length_mm)


# --- eq. (2): the scale unit -------------------------------------------------------------------------------------
def scale_unit_mm_per_px(
    distance_mm: float,
    lens: ThinLens,
    sensor: Sensor,
    *,
    image_width_px: int | None = None,
    breathing_corrected: bool = True,
) -> float:
    """Millimetres on the focused plane per image pixel, s = u tan(fov/2) / h' (eq. 2), h' = half the image width.

    The paper uses the field of view at infinity focus (the spec-sheet 56 deg of the N900), which is only right for
    a distant plane: focusing at u moves the lens to v = f u / (u - f) > f, so the true field of view is narrower and
    s = u * pitch / v. ``breathing_corrected=False`` reproduces the paper (s = u * pitch / f); the two differ by the
    factor v / f = 1 + f / (u - f) (8 % at 70 mm for the N900). ``image_width_px`` is the width of the image the
    pixels are counted in (default: the full sensor width); a binned preview scales s accordingly.
    """
    u = positive_float("distance_mm", distance_mm)
    width_px = sensor.width_px if image_width_px is None else int(image_width_px)
    if width_px <= 0:
        raise OutOfRangeError(f"image_width_px must be positive, got {image_width_px}")
    focus = u if breathing_corrected else math.inf
    half_fov = math.radians(lens.horizontal_fov_deg(sensor, focus)) / 2.0
    return u * math.tan(half_fov) / (width_px / 2.0)


def scale_unit_breathing_error(distance_mm: float, lens: ThinLens) -> float:
    """Relative error of the paper's (infinity-fov) scale unit at ``distance_mm``: f/(u - f) (positive: too large)."""
    return lens.breathing_ratio(positive_float("distance_mm", distance_mm)) - 1.0
