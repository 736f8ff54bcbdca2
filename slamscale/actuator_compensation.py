"""Compensation of a voice-coil lens actuator's two systematic offsets: hysteresis and gravity sag.

A reading is a COMMANDED lens position ``p`` (the number the camera API reports). The lens truly sits at

    p_neutral = p - d * hysteresis_units - gravity_units_per_sin_pitch * sin(pitch)

where ``d`` is the approach direction of the move that brought the lens to ``p`` (+1: the position was approached
from BELOW, the lens moved upward, towards larger positions; -1: from ABOVE; 0: unknown or mixed, no hysteresis
correction) and ``pitch`` is the elevation of the camera's optical axis above the horizontal (+90 deg looking
straight up, -90 deg looking straight down at a table), as an IMU's gravity vector gives it.

Signs: ``hysteresis_units`` > 0 means the lens lags behind the command (an upward approach leaves it below the
command); ``gravity_units_per_sin_pitch`` > 0 means looking up lets gravity pull the lens towards the sensor (lower
effective position), looking down lets it sag outwards. ``p_neutral`` is the position the lens would have for the same
focus when approached without hysteresis at pitch 0: a calibration model fitted on neutral positions
(:func:`slamscale.dff_experiment.unit_calibration.calibrate_unit_with_compensation`) reads any reading once it is
passed through :meth:`ActuatorCompensation.corrected_position`.

Both quantities are MEASURED by the calibration (a phone can do this): the hysteresis is the half-difference of the
focus-sweep peaks swept upward and downward at the same distance, the gravity sensitivity the difference of the
direction-averaged peaks at two pitches divided by the difference of their sines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from slamscale.errors import DataFormatError, InvalidInputError

__all__ = ["ActuatorCompensation", "APPROACH_DIRECTIONS"]

APPROACH_DIRECTIONS = (-1, 0, 1)
_KEYS = ("hysteresis_units", "gravity_units_per_sin_pitch", "hysteresis_sigma_units", "gravity_sigma_units")


def _check_direction(approach_direction: Any) -> int:
    if isinstance(approach_direction, bool) or approach_direction not in APPROACH_DIRECTIONS:
        raise InvalidInputError(f"approach_direction must be +1 (approached from below, moving up), -1 (from above) "
                                f"or 0 (unknown), got {approach_direction!r}")
    return int(approach_direction)


def _check_pitch(pitch_deg: Any) -> float | None:
    if pitch_deg is None:
        return None
    if isinstance(pitch_deg, bool) or not isinstance(pitch_deg, (int, float)) or not math.isfinite(pitch_deg) \
            or abs(pitch_deg) > 90.0:
        raise InvalidInputError(f"pitch_deg must be a number in [-90, 90] degrees (optical-axis elevation, + looking "
                                f"up) or None, got {pitch_deg!r}")
    return float(pitch_deg)


@dataclass(frozen=True)
class ActuatorCompensation:
    """Measured hysteresis and gravity sensitivity of one actuator unit, with their 1-sigma uncertainties.

    All in the reading's lens-position units (e.g. driver codes). See the module docstring for the signs.
    """

    hysteresis_units: float
    gravity_units_per_sin_pitch: float
    hysteresis_sigma_units: float = 0.0
    gravity_sigma_units: float = 0.0

    def __post_init__(self) -> None:
        for name in _KEYS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise InvalidInputError(f"ActuatorCompensation.{name} must be a finite number, got {value!r}")
            if name.endswith("sigma_units") and value < 0:
                raise InvalidInputError(f"ActuatorCompensation.{name} must be >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))

    def corrected_position(self, position: float, approach_direction: int, pitch_deg: float | None) -> float:
        """The neutral lens position (no hysteresis, pitch 0) of a commanded ``position`` approached from
        ``approach_direction`` (+1 from below / -1 from above / 0 unknown) at ``pitch_deg`` (None: unknown, no
        gravity correction)."""
        if isinstance(position, bool) or not isinstance(position, (int, float)) or not math.isfinite(position):
            raise InvalidInputError(f"position must be a finite number, got {position!r}")
        d = _check_direction(approach_direction)
        pitch = _check_pitch(pitch_deg)
        out = float(position) - d * self.hysteresis_units
        if pitch is not None:
            out -= self.gravity_units_per_sin_pitch * math.sin(math.radians(pitch))
        return out

    def position_sigma(self, approach_direction: int, pitch_deg: float | None) -> float:
        """1-sigma uncertainty (position units) that :meth:`corrected_position` leaves: the estimates' own sigmas,
        or, for what it cannot correct, the whole offset (direction 0: +-hysteresis, std = |h|; pitch None: the
        gravity offset at its worst, |g| at +-90 deg)."""
        d = _check_direction(approach_direction)
        pitch = _check_pitch(pitch_deg)
        hyst = self.hysteresis_sigma_units if d != 0 else math.hypot(self.hysteresis_units,
                                                                       self.hysteresis_sigma_units)
        if pitch is None:
            grav = math.hypot(self.gravity_units_per_sin_pitch, self.gravity_sigma_units)
        else:
            grav = self.gravity_sigma_units * abs(math.sin(math.radians(pitch)))
        return math.hypot(hyst, grav)

    def to_dict(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in _KEYS}

    @classmethod
    def from_dict(cls, data: Any, path=None) -> "ActuatorCompensation":
        """Inverse of :meth:`to_dict`; DataFormatError (naming ``path``) for missing, unknown or bad keys."""
        if not isinstance(data, dict) or set(data) != set(_KEYS):
            got = sorted(data) if isinstance(data, dict) else type(data).__name__
            raise DataFormatError(f"actuator_compensation must have exactly the keys {sorted(_KEYS)}, got {got}",
                                  path)
        try:
            return cls(**data)
        except InvalidInputError as exc:
            raise DataFormatError(f"actuator_compensation: {exc}", path) from None
