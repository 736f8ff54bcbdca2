"""Focus readings from real camera APIs as one type, and the one policy for their sigma.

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

The sigma of a reading is decided in ONE place, :class:`SigmaPolicy` (documented there with its reasons); every
default sigma of the library comes from it: :func:`slamscale.dff.observation_from_reading` (the one path from a
reading to a distance, used by :mod:`slamscale.api`), :class:`slamscale.focus_events.LockObservationConfig` (the
online DFF) and :meth:`slamscale.sequences.FocusSetup.position_sigma_for` (per-reading Camera2 sigmas). Android
documents no numeric accuracy for either calibration level: the dioptre sigmas are assumptions, stated as fields a
caller with better knowledge overrides.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass
from typing import Any, Protocol

from slamscale.validate import finite_float
from slamscale.errors import InvalidInputError

__all__ = ["AfState", "CalibrationLevel", "DEFAULT_SIGMA_POLICY", "FocusModel", "FocusReading", "FocusSource",
           "FocusUnit", "SigmaPolicy"]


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
    """What a reading needs of a calibration model to become a distance (slamscale.calibration provides them)."""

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


@dataclass(frozen=True)
class SigmaPolicy:
    """The one sigma policy of a focus reading: its 1-sigma in the reading's own unit, before a calibration model
    turns it into a distance (the model propagates it: ``distance_sigma_mm(position, position_sigma)``).

    af_lock_position: an AF lock's lens position in lens-driver units (MOTOR_COUNT): how far a contrast hill climb
        locks from the true focus. An assumption of 3 ticks, of the order of the quantisation of a best-sampled fine
        step (the N900's fine step of 0.25 D is 8 ticks: 8 / sqrt(12) = 2.3 ticks) with some uncompensated
        hysteresis; :func:`slamscale.dff.af_lock_position_sigma` computes it from a known fine step, hysteresis and
        calibration residual instead.
    calibration_position: the calibration model's own lens-position error in lens-driver units (its residual RMS,
        the hysteresis and gravity sag it does not model), added in quadrature to every driver-unit reading: 2
        ticks. A recording that knows its calibration's sigma (``FocusSetup.calibration_sigma``) replaces it.
    normalized_position: AVFoundation's lensPosition (NORMALIZED, 0..1): 1 % of the travel, read through a model.
    calibrated_fraction, calibrated_floor_d: Camera2 CALIBRATED dioptres: max(3 % of the reading, 0.02 D).
    approximate_fraction, approximate_floor_d: APPROXIMATE dioptres (and libcamera's nominal tuning maps):
        max(10 % of the reading, 0.1 D). UNCALIBRATED dioptres read through a model get the same relative rule.

    A physical-dioptre reading (CALIBRATED / APPROXIMATE) is a distance as reported, not an AF lock in driver units:
    neither ``af_lock_position`` nor ``calibration_position`` applies to it.
    """

    af_lock_position: float = 3.0
    calibration_position: float = 2.0
    normalized_position: float = 0.01
    calibrated_fraction: float = 0.03
    calibrated_floor_d: float = 0.02
    approximate_fraction: float = 0.10
    approximate_floor_d: float = 0.1

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or value < 0:
                raise InvalidInputError(f"SigmaPolicy.{f.name} must be a finite number >= 0, got {value!r}")

    def dioptre_sigma(self, level: CalibrationLevel, dioptres: float) -> float | None:
        """The 1-sigma (dioptres) of a dioptre reading of ``dioptres`` at a Camera2 calibration ``level``:
        max(fraction * D, floor) per level; None for UNCALIBRATED (no physical unit, so no dioptre sigma)."""
        level = _enum(CalibrationLevel, level, "calibration level")
        d = finite_float("dioptres", dioptres)
        if level is CalibrationLevel.CALIBRATED:
            return max(self.calibrated_fraction * d, self.calibrated_floor_d)
        if level is CalibrationLevel.APPROXIMATE:
            return max(self.approximate_fraction * d, self.approximate_floor_d)
        return None

    @property
    def driver_position(self) -> float:
        """The sigma of an AF lock in driver units read through a calibration: hypot(af_lock, calibration)."""
        return math.hypot(self.af_lock_position, self.calibration_position)

    def position_sigma(self, reading: FocusReading) -> float:
        """The 1-sigma of ``reading`` in its own unit: MOTOR_COUNT ``driver_position``; NORMALIZED
        ``normalized_position``; DIOPTRES the level's dioptre sigma (UNCALIBRATED: the APPROXIMATE rule)."""
        if reading.unit is FocusUnit.MOTOR_COUNT:
            return self.driver_position
        if reading.unit is FocusUnit.NORMALIZED:
            return self.normalized_position
        sigma = self.dioptre_sigma(reading.calibration_level, reading.value)
        if sigma is None:  # uncalibrated dioptres, read through a model: a relative guess like APPROXIMATE
            sigma = max(self.approximate_fraction * reading.value, self.approximate_floor_d)
        return sigma


#: the library's defaults (see :class:`SigmaPolicy`)
DEFAULT_SIGMA_POLICY = SigmaPolicy()
