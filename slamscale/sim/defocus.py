"""Render a planar poster at distance u through a thin lens with the sensor at v: breathing, defocus, noise.

Geometry (mm, along the optical axis): the poster is perpendicular to the axis at object distance u; the axis meets
it at ``axis_point_mm`` (poster coordinates, default its centre) and meets the sensor at its centre. Chief rays
through the lens centre map a poster point at lateral offset x to the sensor offset x * v_s / u, where v_s is the
actual lens-to-sensor distance (so magnification, i.e. focus breathing, follows the lens position). The image is
shown upright (the usual 180 deg readout rotation is implied).

Blur: a point of the poster focuses at v_o = f u / (u - f); on a sensor at v_s its blur circle has diameter
c = A |v_s - v_o| / v_o with A = f / N. The PSF is an anti-aliased pillbox of diameter c / pitch pixels convolved with
a Gaussian floor: diffraction (the Airy core ~ 2.44 lambda N across, Gaussian sigma ~ 0.42 lambda N, lambda =
0.55 um) plus the module's ``aberration_sigma_um`` in quadrature.

Sensor: irradiance in [0, 1] (poster reflectance) * exposure_scale * full well -> electrons; shot noise (Poisson,
drawn as a Gaussian of equal variance: all signals here are >= ~100 e-), read noise, ADC at ``bit_depth`` bits,
shown as 8 bit (linear, no gamma).

Speed: the poster is rasterised once per object distance (~2.4x supersampled at the in-focus magnification, kept in
the texture's ``view_cache``); each frame area-resamples that raster to the exact breathing magnification
(cv2.resize INTER_AREA), convolves once (cv2.filter2D, kernels cached per blur size) and adds noise.
"""

from __future__ import annotations

import functools
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from slamscale.validate import finite_float, positive_float
from slamscale.errors import InvalidInputError
from slamscale.focus import Roi, check_roi
from slamscale.sim.actuator import Actuator
from slamscale.sim.cameras import CameraModule
from slamscale.sim.textures import PosterTexture

__all__ = [
    "SensorNoise",
    "default_roi",
    "blur_diameter_px",
    "defocus_kernel",
    "render_planar_irradiance",
    "apply_sensor_noise",
    "render_planar_target",
    "planar_focus_probe",
]

_WAVELENGTH_MM = 0.55e-3
_SUPERSAMPLE = 1.0 + math.sqrt(2.0)  # ~2.41, irrational on purpose: see _poster_view
_VIEW_CACHE_SIZE = 8


@dataclass(frozen=True)
class SensorNoise:
    """Photon/electronic noise of the sensor. ``exposure_scale``: fraction of full well reached by reflectance 1."""

    full_well_electrons: float = 6000.0
    read_noise_electrons: float = 3.0
    bit_depth: int = 10
    exposure_scale: float = 0.6
    enabled: bool = True

    def __post_init__(self) -> None:
        positive_float("full_well_electrons", self.full_well_electrons)
        if not math.isfinite(self.read_noise_electrons) or self.read_noise_electrons < 0:
            raise InvalidInputError(f"read_noise_electrons must be >= 0, got {self.read_noise_electrons!r}")
        if int(self.bit_depth) != self.bit_depth or not 8 <= self.bit_depth <= 16:
            raise InvalidInputError(f"bit_depth must be an integer in 8..16, got {self.bit_depth!r}")
        if not 0 < self.exposure_scale <= 1:
            raise InvalidInputError(f"exposure_scale must be in (0, 1], got {self.exposure_scale!r}")


def default_roi(module: CameraModule, width_px: int = 640, height_px: int = 480) -> Roi:
    """A centred window of ``width_px`` x ``height_px`` at full sensor resolution."""
    s = module.sensor
    return Roi((s.width_px - width_px) // 2, (s.height_px - height_px) // 2, width_px, height_px)


def _check_roi(module: CameraModule, roi: Roi | None) -> Roi:
    if roi is None:
        return default_roi(module)
    roi = check_roi("roi", roi)
    s = module.sensor
    if roi.x + roi.width > s.width_px or roi.y + roi.height > s.height_px:
        raise InvalidInputError(f"roi {roi.as_tuple()} (x, y, width, height) must lie inside the "
                                f"{s.width_px}x{s.height_px} sensor")
    return roi


def blur_diameter_px(module: CameraModule, object_distance_mm: float, image_distance_mm: float) -> float:
    """Geometric blur-circle diameter in pixels, c = A |v_s - v_o| / v_o / pitch."""
    v_o = module.lens.image_distance_mm(object_distance_mm)
    v_s = positive_float("image_distance_mm", image_distance_mm)
    return module.lens.aperture_diameter_mm * abs(v_s - v_o) / v_o / module.sensor.pixel_pitch_mm


def _floor_sigma_px(module: CameraModule) -> float:
    diffraction_um = 0.42 * _WAVELENGTH_MM * 1e3 * module.lens.f_number
    return math.hypot(diffraction_um, module.aberration_sigma_um) / module.sensor.pixel_pitch_um


@functools.lru_cache(maxsize=256)
def _kernel_cached(diameter_centi_px: int, sigma_milli_px: int) -> np.ndarray:
    """Continuous PSF (disc * Gaussian) built on a 16x sub-pixel grid, then integrated over each pixel."""
    radius = diameter_centi_px / 200.0
    sigma = sigma_milli_px / 1000.0
    half = int(math.ceil(radius + 3.0 * sigma)) + 1
    n_sub = 16
    size = 2 * half + 1
    fine = (np.arange(size * n_sub) + 0.5) / n_sub - (half + 0.5)  # sub-sample centres, pixel units
    fine_psf = ((fine[:, None] ** 2 + fine[None, :] ** 2) <= radius * radius).astype(np.float32)
    if fine_psf.sum() == 0:  # smaller than the sub-pixel grid: a point at the kernel centre
        c = half * n_sub + n_sub // 2
        fine_psf[c - 1:c + 1, c - 1:c + 1] = 1.0
    if sigma > 0:
        fine_psf = cv2.GaussianBlur(fine_psf, (0, 0), sigma * n_sub, borderType=cv2.BORDER_CONSTANT)
    kernel = fine_psf.reshape(size, n_sub, size, n_sub).sum(axis=(1, 3))
    kernel /= kernel.sum()
    kernel.setflags(write=False)
    return kernel


def defocus_kernel(diameter_px: float, floor_sigma_px: float) -> np.ndarray:
    """Normalised PSF: anti-aliased pillbox of ``diameter_px`` convolved with a Gaussian of ``floor_sigma_px``
    (cached at 0.01 px / 0.001 px resolution). Returns (k, k) float32, k odd."""
    d = finite_float("diameter_px", diameter_px)
    s = finite_float("floor_sigma_px", floor_sigma_px)
    if d < 0 or s < 0:
        raise InvalidInputError(f"diameter_px and floor_sigma_px must be >= 0, got {d}, {s}")
    if d > 2000:
        raise InvalidInputError(f"blur diameter {d:.0f} px is absurdly large; check the distances")
    return _kernel_cached(int(round(d * 100)), int(round(s * 1000)))


def _poster_view(texture: PosterTexture, module: CameraModule, u_mm: float, axis_mm, rect_mm) -> tuple:
    """Cached ~2.4x-supersampled raster of the poster around the axis for object distance ``u_mm`` covering
    ``rect_mm`` = (x0, y0, x1, y1); returns (raster float32, origin (x, y) mm, px_per_mm).

    The supersampling factor is irrational (1 + sqrt 2) so the area resampling to the breathing magnification is
    never an exact integer/simple-ratio decimation at the in-focus position: an aligned 2:1 decimation is sharper
    than a misaligned one and would bias the focus curve towards the truth by ~7 % (measured)."""
    v_o = module.lens.image_distance_mm(u_mm)
    ppm = _SUPERSAMPLE * v_o / (u_mm * module.sensor.pixel_pitch_mm)
    key = (module.lens.focal_length_mm, module.sensor.pixel_pitch_um, round(u_mm, 6), axis_mm)
    cache: OrderedDict = texture.view_cache.setdefault("planar", OrderedDict())
    hit = cache.get(key)
    if hit is not None:
        img, (ox, oy), hppm = hit
        h, w = img.shape
        if ox <= rect_mm[0] and oy <= rect_mm[1] and ox + w / hppm >= rect_mm[2] and oy + h / hppm >= rect_mm[3]:
            cache.move_to_end(key)
            return hit
    x0, y0, x1, y1 = rect_mm
    # margin: ~12 % breathing over a VCM's range plus the pad of a ~80 px blur, so an AF sweep rarely re-renders
    extra_mm = 40.0 * _SUPERSAMPLE / ppm
    mx, my = 0.12 * (x1 - x0) + extra_mm, 0.12 * (y1 - y0) + extra_mm
    x0, y0, x1, y1 = x0 - mx, y0 - my, x1 + mx, y1 + my
    w_px, h_px = int(math.ceil((x1 - x0) * ppm)), int(math.ceil((y1 - y0) * ppm))
    if w_px * h_px > 60e6:
        raise InvalidInputError(f"poster view of {w_px}x{h_px} px is too large; use a smaller roi")
    img = texture.render_region(x0, y0, ppm, w_px, h_px)
    entry = (img, (x0, y0), ppm)
    cache[key] = entry
    while len(cache) > _VIEW_CACHE_SIZE:
        cache.popitem(last=False)
    return entry


def render_planar_irradiance(
    module: CameraModule,
    texture: PosterTexture,
    object_distance_mm: float,
    image_distance_mm: float,
    roi: Roi | None = None,
    axis_point_mm: tuple[float, float] | None = None,
) -> np.ndarray:
    """Noise-free blurred irradiance in the ROI: (h, w) float32 in [0, 1]. See the module docstring."""
    f = module.lens.focal_length_mm
    u = finite_float("object_distance_mm", object_distance_mm)
    if u <= f:
        raise InvalidInputError(f"object_distance_mm must exceed the focal length {f} mm, got {object_distance_mm!r}")
    v_s = positive_float("image_distance_mm", image_distance_mm)
    if v_s > 2.0 * f:
        raise InvalidInputError(f"image_distance_mm {v_s} exceeds 2 f (1:1 macro) for f = {f} mm; check units")
    x, y, w, h = _check_roi(module, roi).as_tuple()
    axis = (texture.width_mm / 2, texture.height_mm / 2) if axis_point_mm is None else (
        finite_float("axis_point_mm[0]", axis_point_mm[0]), finite_float("axis_point_mm[1]", axis_point_mm[1]))
    pitch = module.sensor.pixel_pitch_mm
    c_px = blur_diameter_px(module, u, v_s)
    kernel = defocus_kernel(c_px, _floor_sigma_px(module))
    pad = kernel.shape[0] // 2 + 1
    # ROI (with pad) on the sensor, in mm from the optical axis, then on the poster
    cx, cy = module.sensor.width_px / 2.0, module.sensor.height_px / 2.0
    mm_per_px = pitch * u / v_s
    rx0, ry0 = axis[0] + (x - pad - cx) * mm_per_px, axis[1] + (y - pad - cy) * mm_per_px
    wp, hp = w + 2 * pad, h + 2 * pad
    rect = (rx0, ry0, rx0 + wp * mm_per_px, ry0 + hp * mm_per_px)
    hi, (ox, oy), hppm = _poster_view(texture, module, u, axis, rect)
    c0, r0 = int(round((rect[0] - ox) * hppm)), int(round((rect[1] - oy) * hppm))
    c1, r1 = int(round((rect[2] - ox) * hppm)), int(round((rect[3] - oy) * hppm))
    sampled = cv2.resize(hi[r0:r1, c0:c1], (wp, hp), interpolation=cv2.INTER_AREA)
    blurred = cv2.filter2D(sampled, -1, kernel, borderType=cv2.BORDER_REPLICATE)
    return blurred[pad:pad + h, pad:pad + w]


def apply_sensor_noise(irradiance: np.ndarray, noise: SensorNoise, rng: np.random.Generator) -> np.ndarray:
    """Irradiance (h, w) float in [0, 1] -> 8-bit image (h, w) uint8 through electrons, noise and the ADC."""
    e = irradiance.astype(np.float32) * np.float32(noise.exposure_scale * noise.full_well_electrons)
    if noise.enabled:
        sigma = np.sqrt(np.maximum(e, 0) + np.float32(noise.read_noise_electrons ** 2))
        e = e + sigma * rng.standard_normal(e.shape, dtype=np.float32)
    levels = float(2 ** int(noise.bit_depth) - 1)
    dn = np.clip(np.rint(e * np.float32(levels / noise.full_well_electrons)), 0, levels)
    return np.rint(dn * np.float32(255.0 / levels)).astype(np.uint8)


def render_planar_target(
    module: CameraModule,
    texture: PosterTexture,
    object_distance_mm: float,
    image_distance_mm: float,
    roi: Roi | None = None,
    rng: np.random.Generator | None = None,
    noise: SensorNoise = SensorNoise(),
    axis_point_mm: tuple[float, float] | None = None,
) -> np.ndarray:
    """The 8-bit image (h, w) uint8 of the ``roi`` (a Roi at full sensor resolution; default a 640x480 centre
    window) of a poster at ``object_distance_mm`` with the sensor ``image_distance_mm`` behind the lens."""
    if noise.enabled and rng is None:
        raise InvalidInputError("rng is required when sensor noise is enabled (pass np.random.default_rng(seed))")
    irr = render_planar_irradiance(module, texture, object_distance_mm, image_distance_mm, roi, axis_point_mm)
    return apply_sensor_noise(irr, noise, rng)


def planar_focus_probe(
    module: CameraModule,
    actuator: Actuator,
    texture: PosterTexture,
    object_distance_mm: float,
    focus_fn: Callable[[np.ndarray], float],
    rng: np.random.Generator | None = None,
    roi: Roi | None = None,
    noise: SensorNoise = SensorNoise(),
) -> Callable[[float], float]:
    """A ``measure_at(position)`` for :func:`slamscale.sim.autofocus.hill_climb_autofocus`: move the actuator,
    render the poster at the resulting TRUE image distance, and return ``focus_fn(image)``."""
    module.lens.image_distance_mm(object_distance_mm)  # validates u > f early

    def measure_at(position: float) -> float:
        v = actuator.move_to(position)
        img = render_planar_target(module, texture, object_distance_mm, v, roi, rng, noise)
        return float(focus_fn(img))

    return measure_at
