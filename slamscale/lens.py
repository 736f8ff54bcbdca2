"""Thin-lens optics: image/object distance (eq. 1), depth of field, hyperfocal distance, blur circle, breathing.

Frames and units: every distance is in millimetres, measured along the optical axis from the (thin) lens. ``u`` is
the object distance, ``v`` the image distance (lens to sensor when the object is in focus), ``f`` the focal length;
1/f = 1/u + 1/v. Focusing closer moves the lens away from the sensor, so v grows from f (at infinity) and the field
of view shrinks ("focus breathing"): the focal length in pixels is v / pixel pitch, not f / pixel pitch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slamscale.validate import positive_float
from slamscale.errors import InvalidInputError

INFINITY_MM = math.inf


def dioptres_from_distance_mm(distance_mm: float | np.ndarray) -> float | np.ndarray:
    """Focus distance in mm -> dioptres (1/m). Infinity -> 0."""
    return 1000.0 / np.asarray(distance_mm, dtype=float) if np.ndim(distance_mm) else 1000.0 / float(distance_mm)


def distance_mm_from_dioptres(dioptres: float | np.ndarray) -> float | np.ndarray:
    """Dioptres (1/m) -> distance in mm; 0 D -> infinity."""
    d = np.asarray(dioptres, dtype=float)
    with np.errstate(divide="ignore"):
        out = np.where(d > 0, 1000.0 / np.where(d > 0, d, 1.0), np.inf)
    return out if np.ndim(dioptres) else float(out)


@dataclass(frozen=True)
class Sensor:
    """An image sensor: resolution in pixels and pixel pitch in micrometres (square pixels)."""

    width_px: int
    height_px: int
    pixel_pitch_um: float

    def __post_init__(self) -> None:
        if int(self.width_px) <= 0 or int(self.height_px) <= 0:
            raise InvalidInputError(f"sensor size must be positive, got {self.width_px}x{self.height_px}")
        positive_float("pixel_pitch_um", self.pixel_pitch_um)

    @property
    def pixel_pitch_mm(self) -> float:
        return self.pixel_pitch_um * 1e-3

    @property
    def width_mm(self) -> float:
        return self.width_px * self.pixel_pitch_mm

    @property
    def height_mm(self) -> float:
        return self.height_px * self.pixel_pitch_mm


@dataclass(frozen=True)
class ThinLens:
    """A thin lens of focal length ``focal_length_mm`` and relative aperture ``f_number`` (f/N)."""

    focal_length_mm: float
    f_number: float

    def __post_init__(self) -> None:
        positive_float("focal_length_mm", self.focal_length_mm)
        positive_float("f_number", self.f_number)

    @property
    def aperture_diameter_mm(self) -> float:
        return self.focal_length_mm / self.f_number

    # --- eq. (1) -------------------------------------------------------------------------------------------
    def image_distance_mm(self, object_distance_mm: float) -> float:
        """v = f u / (u - f). ``object_distance_mm`` must exceed f; infinity gives f."""
        f = self.focal_length_mm
        u = float(object_distance_mm)
        if math.isinf(u) and u > 0:
            return f
        if not math.isfinite(u) or u <= f:
            raise InvalidInputError(
                f"object distance must be > focal length ({f} mm) and finite or +inf, got {object_distance_mm!r}"
            )
        return f * u / (u - f)

    def object_distance_mm(self, image_distance_mm: float) -> float:
        """u = f v / (v - f). ``image_distance_mm`` must be >= f; v == f gives infinity."""
        f = self.focal_length_mm
        v = float(image_distance_mm)
        if not math.isfinite(v) or v < f:
            raise InvalidInputError(f"image distance must be >= focal length ({f} mm), got {image_distance_mm!r}")
        if v == f:
            return math.inf
        return f * v / (v - f)

    def lens_extension_mm(self, object_distance_mm: float) -> float:
        """v - f = f^2 / (u - f): how far the lens moves from its infinity position to focus at u."""
        return self.image_distance_mm(object_distance_mm) - self.focal_length_mm

    # --- depth of field --------------------------------------------------------------------------------------
    def hyperfocal_distance_mm(self, coc_mm: float) -> float:
        """H = f^2 / (N c) + f for a circle of confusion of diameter ``coc_mm``."""
        c = positive_float("coc_mm", coc_mm)
        f = self.focal_length_mm
        return f * f / (self.f_number * c) + f

    def depth_of_field_mm(self, focus_distance_mm: float, coc_mm: float) -> tuple[float, float]:
        """(near, far) limits of acceptable sharpness when focused at ``focus_distance_mm``; far may be inf."""
        u = positive_float("focus_distance_mm", focus_distance_mm) if math.isfinite(focus_distance_mm) else math.inf
        h = self.hyperfocal_distance_mm(coc_mm)
        f = self.focal_length_mm
        if math.isinf(u):
            return (h, math.inf)
        near = u * (h - f) / (h + u - 2.0 * f)
        far = math.inf if u >= h else u * (h - f) / (h - u)
        return (near, far)

    def blur_diameter_mm(self, focus_distance_mm: float, object_distance_mm: float) -> float:
        """Diameter on the sensor of the blur circle of a point at ``object_distance_mm`` when focused at
        ``focus_distance_mm``: c = A |v_s - v_o| / v_o, with the sensor at v_s = v(focus) and A = f/N."""
        v_s = self.image_distance_mm(focus_distance_mm)
        v_o = self.image_distance_mm(object_distance_mm)
        return self.aperture_diameter_mm * abs(v_s - v_o) / v_o

    def blur_diameter_at_sensor_mm(self, sensor_distance_mm: float, object_distance_mm: float) -> float:
        """Blur circle diameter for a sensor at ``sensor_distance_mm`` behind the lens (any lens position)."""
        v_o = self.image_distance_mm(object_distance_mm)
        return self.aperture_diameter_mm * abs(sensor_distance_mm - v_o) / v_o

    # --- focus breathing ---------------------------------------------------------------------------------------
    def magnification(self, focus_distance_mm: float) -> float:
        """Lateral magnification v/u of the in-focus plane (0 at infinity)."""
        if math.isinf(focus_distance_mm):
            return 0.0
        return self.image_distance_mm(focus_distance_mm) / float(focus_distance_mm)

    def focal_length_px(self, sensor: Sensor, focus_distance_mm: float = INFINITY_MM) -> float:
        """Effective pinhole focal length in pixels when focused at ``focus_distance_mm``: v / pitch."""
        return self.image_distance_mm(focus_distance_mm) / sensor.pixel_pitch_mm

    def horizontal_fov_deg(self, sensor: Sensor, focus_distance_mm: float = INFINITY_MM) -> float:
        """Horizontal field of view 2 atan(W / 2v); at infinity focus v = f (the spec-sheet value)."""
        v = self.image_distance_mm(focus_distance_mm)
        return math.degrees(2.0 * math.atan(sensor.width_mm / (2.0 * v)))

    def vertical_fov_deg(self, sensor: Sensor, focus_distance_mm: float = INFINITY_MM) -> float:
        v = self.image_distance_mm(focus_distance_mm)
        return math.degrees(2.0 * math.atan(sensor.height_mm / (2.0 * v)))

    def breathing_ratio(self, focus_distance_mm: float) -> float:
        """v(u) / f = 1 + f / (u - f): how much larger the focal length in pixels is than at infinity focus."""
        return self.image_distance_mm(focus_distance_mm) / self.focal_length_mm


def sensor_for_fov(width_px: int, height_px: int, focal_length_mm: float, horizontal_fov_deg: float) -> Sensor:
    """The sensor whose width gives ``horizontal_fov_deg`` at infinity focus with ``focal_length_mm``."""
    f = positive_float("focal_length_mm", focal_length_mm)
    fov = positive_float("horizontal_fov_deg", horizontal_fov_deg)
    if fov >= 180.0:
        raise InvalidInputError(f"horizontal_fov_deg must be < 180, got {fov}")
    width_mm = 2.0 * f * math.tan(math.radians(fov) / 2.0)
    return Sensor(width_px=width_px, height_px=height_px, pixel_pitch_um=1000.0 * width_mm / width_px)
