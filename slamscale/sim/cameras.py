"""Camera modules with real autofocus actuator units (published constants) and the simulator's physical truth.

PHYSICAL TRUTH used everywhere in :mod:`slamscale.sim`: a voice-coil actuator (VCM) moves the lens linearly in drive
code, so the image distance (lens to sensor) is

    v(p) = f + gain_mm_per_unit * (p - position_at_infinity)

and the object in focus is the *exact* thin lens u = f v / (v - f). The gain is chosen so that this truth agrees to
first order with the published linear-in-dioptres driver map (FCam, libcamera): v - f ~ f^2 D / 1000 (D in dioptres,
f in mm), i.e. gain_mm_per_unit = f^2 * gain_dioptres_per_unit / 1000. The published map is therefore the first-order
approximation of the truth; it reads 1000/D = u - f instead of u, off by f / (u - f) (8.0 % at 70 mm, 1.1 % at
500 mm for the N900). A specific phone's unit adds gain/offset spread and a mild spring non-linearity on top
(:mod:`slamscale.sim.actuator`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from slamscale.validate import finite_float, positive_float
from slamscale.calibration import LinearDioptreModel
from slamscale.errors import InvalidInputError
from slamscale.lens import Sensor, ThinLens, sensor_for_fov

__all__ = [
    "ActuatorSpec",
    "CameraModule",
    "nokia_n900",
    "rpi_camera_module_3",
    "CAMERA_MODULES",
    "MODULE_ALIASES",
    "resolve_module",
]

_POSITION_UNITS = ("ticks", "code")


@dataclass(frozen=True)
class ActuatorSpec:
    """The published description of an autofocus actuator model (not one physical unit).

    ``position_min``/``position_max`` are the driver's command limits; ``gain_mm_per_unit`` the lens displacement per
    unit; ``position_at_infinity`` the position where v == f. ``gain_dioptres_per_unit`` and
    ``position_at_zero_dioptres`` are the published linear dioptre map D = gain * (p - p0), valid on
    [``dioptres_min``, ``dioptres_max``] (the autofocus search range).
    """

    name: str
    position_unit: str
    position_min: float
    position_max: float
    gain_mm_per_unit: float
    position_at_infinity: float
    gain_dioptres_per_unit: float
    position_at_zero_dioptres: float
    dioptres_min: float = 0.0
    dioptres_max: float = 20.0
    source: str = ""

    def __post_init__(self) -> None:
        if self.position_unit not in _POSITION_UNITS:
            raise InvalidInputError(f"position_unit must be one of {_POSITION_UNITS}, got {self.position_unit!r}")
        lo = finite_float("position_min", self.position_min)
        hi = finite_float("position_max", self.position_max)
        if hi <= lo:
            raise InvalidInputError(f"position_max ({hi}) must exceed position_min ({lo})")
        positive_float("gain_mm_per_unit", self.gain_mm_per_unit)
        positive_float("gain_dioptres_per_unit", self.gain_dioptres_per_unit)
        finite_float("position_at_infinity", self.position_at_infinity)
        finite_float("position_at_zero_dioptres", self.position_at_zero_dioptres)
        if not (0.0 <= self.dioptres_min < self.dioptres_max):
            raise InvalidInputError(
                f"need 0 <= dioptres_min < dioptres_max, got {self.dioptres_min}, {self.dioptres_max}"
            )

    def published_dioptres(self, position: float | np.ndarray) -> float | np.ndarray:
        """The published (first-order) map: dioptres = gain_dioptres_per_unit * (position - position_at_zero)."""
        d = self.gain_dioptres_per_unit * (np.asarray(position, dtype=float) - self.position_at_zero_dioptres)
        return d if np.ndim(position) else float(d)

    def published_position(self, dioptres: float | np.ndarray) -> float | np.ndarray:
        """Inverse of :meth:`published_dioptres` (not rounded)."""
        p = np.asarray(dioptres, dtype=float) / self.gain_dioptres_per_unit + self.position_at_zero_dioptres
        return p if np.ndim(dioptres) else float(p)

    @property
    def af_range(self) -> tuple[float, float]:
        """(far, near) autofocus search positions from the published dioptre range, clipped to the driver limits."""
        lo = max(self.position_min, self.published_position(self.dioptres_min))
        hi = min(self.position_max, self.published_position(self.dioptres_max))
        return (float(lo), float(hi))

    @property
    def af_span_units(self) -> float:
        """Length of the autofocus range in units (normalises the actuator non-linearity)."""
        lo, hi = self.af_range
        return hi - lo


@dataclass(frozen=True)
class CameraModule:
    """A phone camera module: thin lens, sensor, AF actuator, and the circle of confusion (pixels) for DoF.

    ``aberration_sigma_um`` is a Gaussian lens-MTF floor added (in quadrature) to the diffraction blur when
    rendering; phone lenses are not diffraction limited.
    """

    name: str
    lens: ThinLens
    sensor: Sensor
    actuator: ActuatorSpec
    coc_px: float = 2.0
    aberration_sigma_um: float = 0.5

    def __post_init__(self) -> None:
        positive_float("coc_px", self.coc_px)
        if not math.isfinite(self.aberration_sigma_um) or self.aberration_sigma_um < 0:
            raise InvalidInputError(f"aberration_sigma_um must be finite and >= 0, got {self.aberration_sigma_um}")

    @property
    def focal_length_mm(self) -> float:
        return self.lens.focal_length_mm

    @property
    def coc_mm(self) -> float:
        return self.coc_px * self.sensor.pixel_pitch_mm

    # --- nominal physical truth (an ideal unit of this model) -----------------------------------------------
    def image_distance_mm_at(self, position: float | np.ndarray) -> float | np.ndarray:
        """True image distance of an ideal unit: v = f + gain_mm_per_unit * (position - position_at_infinity)."""
        a = self.actuator
        v = self.focal_length_mm + a.gain_mm_per_unit * (np.asarray(position, dtype=float) - a.position_at_infinity)
        return v if np.ndim(position) else float(v)

    def position_for_image_distance_mm(self, image_distance_mm: float) -> float:
        """Inverse of :meth:`image_distance_mm_at` for an ideal unit."""
        a = self.actuator
        v = positive_float("image_distance_mm", image_distance_mm)
        return a.position_at_infinity + (v - self.focal_length_mm) / a.gain_mm_per_unit

    def in_focus_distance_mm_at(self, position: float) -> float:
        """Exact thin-lens object distance in focus for an ideal unit at ``position`` (inf at or beyond infinity)."""
        v = self.image_distance_mm_at(finite_float("position", position))
        if v <= self.focal_length_mm:
            return math.inf
        return self.lens.object_distance_mm(v)

    def position_for_distance_mm(self, object_distance_mm: float) -> float:
        """Ideal-unit position that focuses ``object_distance_mm`` exactly (raises for u <= f)."""
        return self.position_for_image_distance_mm(self.lens.image_distance_mm(object_distance_mm))

    def depth_of_field_mm(self, focus_distance_mm: float) -> tuple[float, float]:
        """(near, far) DoF limits for the module's circle of confusion ``coc_px``."""
        return self.lens.depth_of_field_mm(focus_distance_mm, self.coc_mm)

    def published_calibration(self) -> LinearDioptreModel:
        """The module's published first-order dioptre map as a calibration model (N900: dioptres = 0.0315 (ticks -
        227)) over the AF search range (0..20 D). Approximate by construction: the truth is the exact thin lens."""
        a = self.actuator
        return LinearDioptreModel(a.gain_dioptres_per_unit, a.position_at_zero_dioptres, a.af_range)


def _first_order_gain_mm(focal_length_mm: float, gain_dioptres_per_unit: float) -> float:
    """Lens displacement per unit so that v - f = f^2 D / 1000 reproduces the published dioptre map."""
    return focal_length_mm * focal_length_mm * gain_dioptres_per_unit / 1000.0


def nokia_n900() -> CameraModule:
    """Nokia N900 main camera (the reference paper's phone): 5.2 mm, f/2.8, 56 deg horizontal FOV, 2576x1936.

    Optics: Pucihar & Coulton 2011 ("focal length of 5.2 millimetres, aperture f/2.8 and a horizontal field of view
    of 56 degrees"); 5 Mpx = 2576x1936. Actuator: AD5820 10-bit VCM DAC (0..1023 ticks); dioptre map from FCam
    (Stanford Frankencamera) src/N900/Lens.cpp: dioptres = 0.0315 * (ticks - 227), clamped to 0..20 D.
    """
    f_mm = 5.2
    gain_d = 0.0315
    spec = ActuatorSpec(
        name="AD5820 (Nokia N900)",
        position_unit="ticks",
        position_min=0.0,
        position_max=1023.0,
        gain_mm_per_unit=_first_order_gain_mm(f_mm, gain_d),
        position_at_infinity=227.0,
        gain_dioptres_per_unit=gain_d,
        position_at_zero_dioptres=227.0,
        dioptres_min=0.0,
        dioptres_max=20.0,
        source="FCam src/N900/Lens.cpp: diopters = 0.0315 * (ticks - 227), clamp 0..20 D",
    )
    return CameraModule(
        name="nokia_n900",
        lens=ThinLens(focal_length_mm=f_mm, f_number=2.8),
        sensor=sensor_for_fov(2576, 1936, f_mm, 56.0),
        actuator=spec,
    )


def rpi_camera_module_3() -> CameraModule:
    """Raspberry Pi Camera Module 3 (Sony IMX708): f ~ 4.74 mm, f/1.8, 4608x2592, 1.4 um pixels.

    Actuator: DW9807-class 10-bit VCM driver (0..1023 codes). Dioptre map from libcamera rpi.af tuning
    (src/ipa/rpi/{vc4,pisp}/data/imx708.json, BSD-2-Clause (c) Raspberry Pi Ltd): map [0 D -> 445, 15 D -> 925],
    i.e. code = 445 + (925 - 445) / 15 * dioptres.
    """
    f_mm = 4.74
    gain_d = 15.0 / (925.0 - 445.0)
    spec = ActuatorSpec(
        name="DW9807 VCM (RPi Camera Module 3, imx708)",
        position_unit="code",
        position_min=0.0,
        position_max=1023.0,
        gain_mm_per_unit=_first_order_gain_mm(f_mm, gain_d),
        position_at_infinity=445.0,
        gain_dioptres_per_unit=gain_d,
        position_at_zero_dioptres=445.0,
        dioptres_min=0.0,
        dioptres_max=15.0,
        source="libcamera rpi.af imx708.json map [0.0, 445, 15.0, 925]",
    )
    return CameraModule(
        name="rpi_camera_module_3",
        lens=ThinLens(focal_length_mm=f_mm, f_number=1.8),
        sensor=Sensor(width_px=4608, height_px=2592, pixel_pitch_um=1.4),
        actuator=spec,
    )


#: the one registry of simulated camera modules: name -> factory
CAMERA_MODULES: dict[str, Callable[[], CameraModule]] = {
    "nokia_n900": nokia_n900,
    "rpi_camera_module_3": rpi_camera_module_3,
}
#: short names (the command line's) -> registry names
MODULE_ALIASES: dict[str, str] = {"n900": "nokia_n900", "rpi3": "rpi_camera_module_3"}


def resolve_module(module: "str | CameraModule") -> CameraModule:
    """A CameraModule from a registry name (:data:`CAMERA_MODULES`), a short name (:data:`MODULE_ALIASES`: "n900",
    "rpi3") or an instance."""
    if isinstance(module, CameraModule):
        return module
    name = MODULE_ALIASES.get(str(module), str(module))
    if name not in CAMERA_MODULES:
        known = sorted(set(CAMERA_MODULES) | set(MODULE_ALIASES))
        raise InvalidInputError(f"unknown camera module {module!r}; choose one of {known}")
    return CAMERA_MODULES[name]()
