"""Focus readings (and optional focus sweeps) a camera module would have produced on real frames with real depth.

For real images with real depth (e.g. TUM RGB-D keyframes), :func:`synthesize_focus_at_keyframe` gives the AF-lock
reading of the module's actuator truth (hysteresis, gravity, lock noise, quantisation) for the median depth of a ROI,
and optionally a sweep: the image defocused by its depth map for each lens position, and its focus values. A whole
recording with synthesized focus readings: :mod:`slamscale.sim.synthetic_focus`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import cv2
import numpy as np

from slamscale.camera_api import AfState, CalibrationLevel, FocusReading, FocusSource, FocusUnit
from slamscale.errors import InvalidInputError
from slamscale.focus import Roi, focus_measure
from slamscale.sim.actuator import Actuator, ActuatorUnit, make_units
from slamscale.sim.cameras import CameraModule, resolve_module
from slamscale.sim.scene_render import DefocusConfig, NoiseConfig, add_sensor_noise, apply_layered_defocus, blur_diameter_px

__all__ = ["KeyframeFocusStatus", "KeyframeFocus", "contrast_weighted_distance_mm", "synthesize_focus_at_keyframe"]


class KeyframeFocusStatus(enum.Enum):
    OK = "ok"
    NO_VALID_DEPTH = "no_valid_depth"      # no depth reading inside the ROI
    OUT_OF_AF_RANGE = "out_of_af_range"    # the ROI distance needs a lens position outside the AF search range


@dataclass(frozen=True, eq=False)
class KeyframeFocus:
    """The focus a module would report on a real frame. Distances in mm; positions in actuator units.

    lens_position: the commanded position of an AF lock on the ROI (NaN unless OK). true_distance_mm: the median
    valid depth in the ROI, or with ``image`` its contrast-weighted depth (what a contrast AF focuses on).
    sweep_positions / sweep_focus_values: (K,) the sweep (empty when not requested).
    """

    status: KeyframeFocusStatus
    reason: str
    lens_position: float
    true_distance_mm: float
    reading: FocusReading | None
    sweep_positions: np.ndarray
    sweep_focus_values: np.ndarray


def contrast_weighted_distance_mm(image: np.ndarray, depth_m: np.ndarray, roi: Roi, fallback_mm: float) -> float:
    """The distance a contrast-detect AF focuses on in ``roi``: the median, in dioptres, of the valid depths weighted
    by the local image gradient energy (a contrast AF maximises the summed gradient energy, which each pixel
    contributes most of at its own depth). Falls back to ``fallback_mm`` when the ROI has no texture."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    g = grey.astype(np.float32)
    energy = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) ** 2 + cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) ** 2
    w = roi.crop(energy).ravel().astype(np.float64)
    d = roi.crop(depth_m).ravel()
    ok = np.isfinite(d) & (d > 0) & (w > 0)
    if ok.sum() < 10:
        return fallback_mm
    dioptres = 1.0 / d[ok]
    order = np.argsort(dioptres)
    cum = np.cumsum(w[ok][order])
    median_d = float(dioptres[order][np.searchsorted(cum, 0.5 * cum[-1])])
    return 1000.0 / median_d


def synthesize_focus_at_keyframe(depth_m: np.ndarray, roi: Roi, module: str | CameraModule = "n900",
                                 rng: np.random.Generator | None = None, *, image: np.ndarray | None = None,
                                 unit: ActuatorUnit | None = None, pitch_deg: float = 0.0,
                                 lock_noise_units: float = 1.0, sweep_positions: np.ndarray | None = None,
                                 timestamp_s: float | None = None, focus_measure_name: str = "tenengrad",
                                 defocus: DefocusConfig | None = None,
                                 noise: NoiseConfig | None = None) -> KeyframeFocus:
    """Focus reading (and optional sweep) for a real frame from its depth map ``depth_m`` (H, W) metres, 0/NaN =
    no reading.

    The in-focus lens position follows the actuator truth of ``unit`` (default: a realistic unit drawn from
    ``rng``): the effective position focusing the ROI's median depth exactly, plus the hysteresis of an approach
    from below, the gravity offset at ``pitch_deg`` and Gaussian AF-lock noise of ``lock_noise_units``, quantised
    like the driver. With ``sweep_positions`` and ``image`` (H, W) grey or BGR uint8, the image is defocused by the
    depth map for each lens position (blur for the module's sensor binned to the image width; invalid depth filled
    with the median valid depth) and the focus value of the ROI measured; ``noise`` (default none: a real image is
    already noisy) adds sensor noise to each sweep frame.
    """
    cam_module = resolve_module(module)
    rng = rng if rng is not None else np.random.default_rng(0)
    depth = np.asarray(depth_m, dtype=np.float64)
    if depth.ndim != 2:
        raise InvalidInputError(f"depth_m must be (H, W), got shape {depth.shape}")
    roi.validate(depth.shape)
    if unit is None:
        unit = make_units(cam_module.actuator, 1, rng)[0]
    empty = np.zeros(0)
    roi_depth = roi.crop(depth)
    valid = roi_depth[np.isfinite(roi_depth) & (roi_depth > 0)]
    if valid.size == 0:
        return KeyframeFocus(KeyframeFocusStatus.NO_VALID_DEPTH, f"no valid depth in ROI {roi.as_tuple()}",
                             math.nan, math.nan, None, empty, empty)
    distance_mm = float(np.median(valid)) * 1000.0
    if image is not None:
        distance_mm = contrast_weighted_distance_mm(image, depth, roi, fallback_mm=distance_mm)
    f_mm = cam_module.focal_length_mm
    imp = unit.imperfections
    effective = unit.static_position_for_distance_mm(distance_mm, f_mm)
    position = (effective + imp.hysteresis_units + imp.gravity_offset_units * math.sin(math.radians(pitch_deg))
                + lock_noise_units * float(rng.standard_normal()))
    if imp.quantisation:
        position = float(np.floor(position + 0.5))
    lo, hi = cam_module.actuator.af_range
    positions, values = empty, empty
    if sweep_positions is not None:
        if image is None:
            raise InvalidInputError("a sweep needs the real image: pass image=")
        positions, values = _sweep_real_image(image, depth, roi, cam_module, unit, rng, pitch_deg,
                                              np.asarray(sweep_positions, float), focus_measure_name,
                                              defocus or DefocusConfig(), noise)
    if not lo <= position <= hi:
        return KeyframeFocus(KeyframeFocusStatus.OUT_OF_AF_RANGE,
                             f"distance {distance_mm:.0f} mm needs position {position:.1f}, outside the AF range "
                             f"[{lo:.0f}, {hi:.0f}]", math.nan, distance_mm, None, positions, values)
    reading = FocusReading(position, FocusUnit.MOTOR_COUNT, CalibrationLevel.UNCALIBRATED, FocusSource.SIMULATOR,
                           timestamp_s, AfState.LOCKED)
    return KeyframeFocus(KeyframeFocusStatus.OK, "", position, distance_mm, reading, positions, values)


def _sweep_real_image(image, depth, roi, module, unit, rng, pitch_deg, positions, measure, defocus, noise):
    grey = np.asarray(image)
    if grey.dtype != np.uint8 or grey.shape[:2] != depth.shape or grey.ndim not in (2, 3):
        raise InvalidInputError(f"image must be uint8 of the depth map's size {depth.shape}, got {grey.dtype} "
                                f"{grey.shape}")
    if grey.ndim == 3:
        grey = cv2.cvtColor(grey, cv2.COLOR_BGR2GRAY)
    ok = np.isfinite(depth) & (depth > 0)
    filled = np.where(ok, depth, np.median(depth[ok])).astype(np.float32)
    pitch_mm = module.sensor.width_mm / depth.shape[1]
    actuator = Actuator(unit, rng, pitch_deg, focal_length_mm=module.focal_length_mm)
    values = []
    for p in positions:
        v_mm = actuator.move_to(float(p))
        blurred = apply_layered_defocus(grey, blur_diameter_px(filled, module.lens, v_mm, pitch_mm), defocus)
        frame = add_sensor_noise(blurred, rng, noise if noise is not None else NoiseConfig(enabled=False))
        values.append(focus_measure(frame, roi, measure))
    return positions.copy(), np.asarray(values)
