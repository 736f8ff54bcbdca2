"""Focus readings from real camera APIs as one type, and their conversion to a distance with an honest sigma.

Sources and what their numbers mean:

- V4L2 (Linux webcams, the N900 of the paper): ``V4L2_CID_FOCUS_ABSOLUTE`` is a lens-driver code (motor count)
  with no physical unit; only a per-device calibration model turns it into a distance.
- Android Camera2: ``LENS_FOCUS_DISTANCE`` is in dioptres (1/m, 0 = infinity). Its meaning depends on
  ``LENS_INFO_FOCUS_DISTANCE_CALIBRATION``: CALIBRATED (physical dioptres, repeatable), APPROXIMATE (dioptres, but
  the real focus distance varies with orientation, temperature, age) or UNCALIBRATED (a monotonic number with 0 at
  infinity but no physical unit).
- AVFoundation (iOS): ``AVCaptureDevice.lensPosition`` is a float in 0..1 with no physical unit (NORMALIZED).
- libcamera: the ``LensPosition`` control is in dioptres, mapped to driver codes by the sensor's tuning file
  (``rpi.af`` map); we treat it as APPROXIMATE because the tuning maps are nominal, not per-unit calibrations.

Android documents no numeric accuracy for either level. The default dioptre sigmas below are assumptions, stated
as keyword arguments of :func:`reading_to_distance` so a caller with better knowledge can override them:
CALIBRATED 3 % of the reading (at least 0.02 D), APPROXIMATE 10 % (at least 0.1 D).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, Protocol

from slamscale._validate import finite_float
from slamscale.errors import CalibrationError, InvalidInputError

__all__ = [
    "AfState", "CalibrationLevel", "FocusModel", "FocusReading", "FocusSource", "FocusUnit", "dioptre_sigma_for_level",
    "reading_to_distance",
]


class FocusUnit(enum.Enum):
    MOTOR_COUNT = "motor_count"  # a lens-driver code (V4L2 focus_absolute, VCM code)
    DIOPTRES = "dioptres"  # 1/m, 0 = infinity (physical only when CALIBRATED or APPROXIMATE)
    NORMALIZED = "normalized"  # 0..1, no physical unit (AVFoundation lensPosition)


class CalibrationLevel(enum.Enum):
    """Android's LENS_INFO_FOCUS_DISTANCE_CALIBRATION (integer values as in the Android constants)."""

    UNCALIBRATED = 0
    APPROXIMATE = 1
    CALIBRATED = 2


class FocusSource(enum.Enum):
    V4L2 = "v4l2"
    CAMERA2 = "camera2"
    AVFOUNDATION = "avfoundation"
    LIBCAMERA = "libcamera"
    SIMULATOR = "simulator"


class AfState(enum.Enum):
    INACTIVE = "inactive"
    SCANNING = "scanning"
    LOCKED = "locked"
    FAILED = "failed"


class FocusModel(Protocol):
    """What reading_to_distance needs of a calibration model (slamscale.calibration provides them)."""

    def object_distance_mm(self, position: float) -> float: ...

    def distance_sigma_mm(self, position: float, position_sigma: float) -> float: ...


def _enum(cls: type[enum.Enum], value: Any, name: str) -> Any:
    if isinstance(value, cls):
        return value
    for member in cls:
        if value == member.value or (isinstance(value, str) and value.upper() == member.name):
            return member
    choices = ", ".join(m.name for m in cls)
    raise InvalidInputError(f"unknown {name} {value!r}; expected one of {choices}")


@dataclass(frozen=True)
class FocusReading:
    """One lens-position reading. ``value`` is in ``unit``; ``timestamp_s`` may be None when unknown."""

    value: float
    unit: FocusUnit
    calibration_level: CalibrationLevel
    source: FocusSource
    timestamp_s: float | None = None
    af_state: AfState = AfState.INACTIVE

    def __post_init__(self) -> None:
        object.__setattr__(self, "unit", _enum(FocusUnit, self.unit, "focus unit"))
        object.__setattr__(self, "calibration_level", _enum(CalibrationLevel, self.calibration_level,
                                                            "calibration level"))
        object.__setattr__(self, "source", _enum(FocusSource, self.source, "focus source"))
        object.__setattr__(self, "af_state", _enum(AfState, self.af_state, "AF state"))
        value = finite_float("value", self.value)
        if self.unit is FocusUnit.DIOPTRES and value < 0:
            raise InvalidInputError(f"a dioptre reading must be >= 0 (0 = infinity), got {value}")
        if self.unit is FocusUnit.NORMALIZED and not 0.0 <= value <= 1.0:
            raise InvalidInputError(f"a normalized lens position must be in [0, 1], got {value}")
        object.__setattr__(self, "value", value)
        if self.timestamp_s is not None:
            object.__setattr__(self, "timestamp_s", finite_float("timestamp_s", self.timestamp_s))
        if self.unit is not FocusUnit.DIOPTRES and self.calibration_level is not CalibrationLevel.UNCALIBRATED:
            raise InvalidInputError(f"a {self.unit.name} reading has no physical unit: its calibration level "
                                    "must be UNCALIBRATED")

    @property
    def has_physical_unit(self) -> bool:
        """True for dioptres that are CALIBRATED or APPROXIMATE: a distance without a calibration model."""
        return self.unit is FocusUnit.DIOPTRES and self.calibration_level is not CalibrationLevel.UNCALIBRATED

    # --- constructors, one per API ----------------------------------------------------------------------
    @classmethod
    def from_v4l2_focus_absolute(cls, count: int, *, timestamp_s: float | None = None,
                                 af_state: AfState = AfState.INACTIVE) -> "FocusReading":
        """V4L2_CID_FOCUS_ABSOLUTE: an integer driver code."""
        if isinstance(count, bool) or float(count) != int(count):
            raise InvalidInputError(f"V4L2 focus_absolute must be an integer, got {count!r}")
        return cls(int(count), FocusUnit.MOTOR_COUNT, CalibrationLevel.UNCALIBRATED, FocusSource.V4L2,
                   timestamp_s, af_state)

    @classmethod
    def from_camera2(cls, lens_focus_distance_dioptres: float, calibration_level: CalibrationLevel | int | str, *,
                     timestamp_s: float | None = None, af_state: AfState = AfState.INACTIVE) -> "FocusReading":
        """Android CaptureResult.LENS_FOCUS_DISTANCE with LENS_INFO_FOCUS_DISTANCE_CALIBRATION (enum, 0/1/2 or name)."""
        return cls(lens_focus_distance_dioptres, FocusUnit.DIOPTRES, calibration_level, FocusSource.CAMERA2,
                   timestamp_s, af_state)

    @classmethod
    def from_avfoundation(cls, lens_position_0_1: float, *, timestamp_s: float | None = None,
                          af_state: AfState = AfState.INACTIVE) -> "FocusReading":
        """AVCaptureDevice.lensPosition in [0, 1], no physical unit."""
        return cls(lens_position_0_1, FocusUnit.NORMALIZED, CalibrationLevel.UNCALIBRATED, FocusSource.AVFOUNDATION,
                   timestamp_s, af_state)

    @classmethod
    def from_libcamera(cls, lens_position_dioptres: float, *, timestamp_s: float | None = None,
                       af_state: AfState = AfState.INACTIVE) -> "FocusReading":
        """libcamera controls::LensPosition in dioptres (nominal tuning map: APPROXIMATE)."""
        return cls(lens_position_dioptres, FocusUnit.DIOPTRES, CalibrationLevel.APPROXIMATE, FocusSource.LIBCAMERA,
                   timestamp_s, af_state)

    def to_mapping(self) -> dict[str, Any]:
        return {"value": self.value, "unit": self.unit.value, "calibration_level": self.calibration_level.name,
                "source": self.source.value, "timestamp_s": self.timestamp_s, "af_state": self.af_state.value}


def dioptre_sigma_for_level(level: CalibrationLevel, dioptres: float, *, calibrated_sigma_fraction: float = 0.03,
                            calibrated_sigma_floor_d: float = 0.02, approximate_sigma_fraction: float = 0.10,
                            approximate_sigma_floor_d: float = 0.1) -> float | None:
    """The 1-sigma (dioptres) of a dioptre reading of ``dioptres`` at a Camera2 calibration ``level``: the one
    policy of this module (see the module docstring), max(fraction * D, floor) per level; None for UNCALIBRATED
    (no physical unit, so no dioptre sigma)."""
    level = _enum(CalibrationLevel, level, "calibration level")
    d = finite_float("dioptres", dioptres)
    if level is CalibrationLevel.CALIBRATED:
        return max(calibrated_sigma_fraction * d, calibrated_sigma_floor_d)
    if level is CalibrationLevel.APPROXIMATE:
        return max(approximate_sigma_fraction * d, approximate_sigma_floor_d)
    return None


def reading_to_distance(reading: FocusReading, model: FocusModel | None = None, *,
                        position_sigma: float | None = None,
                        calibrated_sigma_fraction: float = 0.03, calibrated_sigma_floor_d: float = 0.02,
                        approximate_sigma_fraction: float = 0.10, approximate_sigma_floor_d: float = 0.1,
                        ) -> tuple[float, float]:
    """Focus distance (mm, from the lens) and its 1-sigma (mm) for a reading.

    With a ``model`` (anything with ``object_distance_mm(position)`` and ``distance_sigma_mm(position,
    position_sigma)``), the model converts ``reading.value``; ``position_sigma`` defaults to 1 count for
    MOTOR_COUNT, 0.01 for NORMALIZED and the level's dioptre sigma for DIOPTRES. Without a model, only CALIBRATED
    or APPROXIMATE dioptres have a physical meaning: distance = 1000 / D and sigma_mm = 1000 * sigma_D / D^2, with
    sigma_D = max(fraction * D, floor) per level. A reading at 0 D (infinity) gives (inf, inf). A unit-less reading
    without a model raises CalibrationError.
    """
    d = reading.value
    dioptre_sigma = None
    if reading.unit is FocusUnit.DIOPTRES:
        dioptre_sigma = dioptre_sigma_for_level(
            reading.calibration_level, d, calibrated_sigma_fraction=calibrated_sigma_fraction,
            calibrated_sigma_floor_d=calibrated_sigma_floor_d, approximate_sigma_fraction=approximate_sigma_fraction,
            approximate_sigma_floor_d=approximate_sigma_floor_d)
    if model is not None:
        if position_sigma is None:
            defaults = {FocusUnit.MOTOR_COUNT: 1.0, FocusUnit.NORMALIZED: 0.01}
            position_sigma = defaults.get(reading.unit, dioptre_sigma)
            if position_sigma is None:  # uncalibrated dioptres: a relative guess like APPROXIMATE
                position_sigma = max(approximate_sigma_fraction * d, approximate_sigma_floor_d)
        return float(model.object_distance_mm(d)), float(model.distance_sigma_mm(d, position_sigma))
    if dioptre_sigma is None:
        raise CalibrationError(
            f"a {reading.unit.name} reading ({reading.calibration_level.name}, from {reading.source.name}) has no "
            "physical unit: pass a calibration model (slamscale.calibration) fitted for this camera"
        )
    if d == 0.0:
        return math.inf, math.inf
    return 1000.0 / d, 1000.0 * dioptre_sigma / (d * d)
