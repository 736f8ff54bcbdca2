"""Voice-coil autofocus actuator of ONE physical unit: spread, spring non-linearity, hysteresis, gravity, jitter.

Model of one unit (positions in driver units, see :class:`slamscale.sim.cameras.ActuatorSpec`):

    p_cmd  = commanded position (rounded to an integer code when ``quantisation``)
    p_eff  = p_cmd - dir * hysteresis_units - gravity_offset_units * sin(pitch) + jitter
             dir = +1 when the last move approached from below (lens lags behind: p_eff < p_cmd), -1 from above;
             pitch = elevation of the optical axis above horizontal (+90 deg looking up: gravity pulls the lens
             towards the sensor, v shrinks); jitter ~ N(0, settling_jitter_units) drawn afresh at every settle.
    y      = p_eff - (position_at_infinity + offset_units)
    v      = f + gain_mm_per_unit * gain_scale * y * (1 + nonlinearity * y / af_span_units)

The last factor is a mild spring non-linearity (a stiffening/softening suspension): the displacement deviates from
linear by the fraction ``nonlinearity`` at the far end of the AF range. With it, a two-point thin-lens calibration
(paper mode 1, linear v in code) is no longer exact. The object in focus is the exact thin lens u = f v / (v - f).

Defaults (:class:`ActuatorImperfections`) are typical of an open-loop phone VCM: integer DAC codes, ~3 codes of
hysteresis, ~1 code settling jitter, a gravity (posture) offset of ~5 codes, unit-to-unit gain spread of 3 % and an
infinity-code spread of 8 codes (1 sigma), 3 % spring non-linearity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from slamscale.validate import finite_float
from slamscale.errors import InvalidInputError, OutOfRangeError
from slamscale.sim.cameras import ActuatorSpec

__all__ = ["ActuatorImperfections", "ActuatorUnit", "make_units", "Actuator"]


@dataclass(frozen=True)
class ActuatorImperfections:
    """Imperfections of a VCM. Offsets and jitter in driver units; spreads are 1-sigma unit-to-unit values."""

    quantisation: bool = True
    hysteresis_units: float = 3.0
    gravity_offset_units: float = 5.0
    settling_jitter_units: float = 1.0
    gain_spread: float = 0.03
    offset_spread_units: float = 8.0
    nonlinearity: float = 0.03
    nonlinearity_spread: float = 0.01

    def __post_init__(self) -> None:
        for name in (
            "hysteresis_units",
            "gravity_offset_units",
            "settling_jitter_units",
            "gain_spread",
            "offset_spread_units",
            "nonlinearity_spread",
        ):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise InvalidInputError(f"{name} must be finite and >= 0, got {value!r}")
        if not math.isfinite(self.nonlinearity) or abs(self.nonlinearity) >= 0.5:
            raise InvalidInputError(f"nonlinearity must be finite with |value| < 0.5, got {self.nonlinearity!r}")

    @classmethod
    def ideal(cls) -> "ActuatorImperfections":
        """A perfect actuator: continuous positions, no hysteresis, gravity, jitter, spread or non-linearity."""
        return cls(False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ActuatorUnit:
    """One physical actuator (a specific phone): the model ``spec`` plus this unit's deviations."""

    spec: ActuatorSpec
    gain_scale: float = 1.0
    offset_units: float = 0.0
    nonlinearity: float = 0.0
    imperfections: ActuatorImperfections = field(default_factory=ActuatorImperfections.ideal)

    def __post_init__(self) -> None:
        if not math.isfinite(self.gain_scale) or self.gain_scale <= 0:
            raise InvalidInputError(f"gain_scale must be finite and > 0, got {self.gain_scale!r}")
        finite_float("offset_units", self.offset_units)
        if not math.isfinite(self.nonlinearity) or abs(self.nonlinearity) >= 0.5:
            raise InvalidInputError(f"nonlinearity must be finite with |value| < 0.5, got {self.nonlinearity!r}")

    @property
    def infinity_position(self) -> float:
        """Effective position where this unit's v == f."""
        return self.spec.position_at_infinity + self.offset_units

    def lens_displacement_mm(self, effective_position: float | np.ndarray) -> float | np.ndarray:
        """v - f for an effective (post-hysteresis/gravity) position."""
        y = np.asarray(effective_position, dtype=float) - self.infinity_position
        d = self.spec.gain_mm_per_unit * self.gain_scale * y * (1.0 + self.nonlinearity * y / self.spec.af_span_units)
        return d if np.ndim(effective_position) else float(d)

    def static_image_distance_mm(self, effective_position: float | np.ndarray, focal_length_mm: float):
        """True v at an effective position (no hysteresis/gravity/jitter applied here)."""
        return focal_length_mm + self.lens_displacement_mm(effective_position)

    def static_position_for_image_distance_mm(self, image_distance_mm: float, focal_length_mm: float) -> float:
        """Effective position that puts the lens at ``image_distance_mm`` (inverse of the quadratic spring model)."""
        d = finite_float("image_distance_mm", image_distance_mm) - focal_length_mm
        g = self.spec.gain_mm_per_unit * self.gain_scale
        k = self.nonlinearity / self.spec.af_span_units
        if abs(k) < 1e-15:
            y = d / g
        else:
            disc = 1.0 + 4.0 * k * d / g
            if disc < 0:
                raise OutOfRangeError(f"image distance {image_distance_mm} mm is unreachable by this actuator unit")
            y = (-1.0 + math.sqrt(disc)) / (2.0 * k)
        return self.infinity_position + y

    def static_position_for_distance_mm(self, object_distance_mm: float, focal_length_mm: float) -> float:
        """Effective position focusing ``object_distance_mm`` exactly (thin lens), horizontal, no hysteresis."""
        u = finite_float("object_distance_mm", object_distance_mm)
        if u <= focal_length_mm:
            raise InvalidInputError(f"object distance must exceed f = {focal_length_mm} mm, got {u}")
        v = focal_length_mm * u / (u - focal_length_mm)
        return self.static_position_for_image_distance_mm(v, focal_length_mm)


def make_units(
    spec: ActuatorSpec, n: int, rng: np.random.Generator, imperfections: ActuatorImperfections | None = None
) -> tuple[ActuatorUnit, ...]:
    """``n`` units of one model with unit-to-unit spread drawn from ``imperfections`` (default: realistic)."""
    imp = ActuatorImperfections() if imperfections is None else imperfections
    if int(n) != n or n < 1:
        raise InvalidInputError(f"n must be a positive integer, got {n!r}")
    units = []
    for _ in range(int(n)):
        gain = 1.0 + imp.gain_spread * rng.standard_normal()
        nl = imp.nonlinearity + imp.nonlinearity_spread * rng.standard_normal()
        units.append(
            ActuatorUnit(
                spec=spec,
                gain_scale=max(gain, 0.5),
                offset_units=imp.offset_spread_units * rng.standard_normal(),
                nonlinearity=float(np.clip(nl, -0.45, 0.45)),
                imperfections=imp,
            )
        )
    return tuple(units)


class Actuator:
    """A unit in use: explicit state (commanded position, approach direction, true lens position, pitch)."""

    def __init__(self, unit: ActuatorUnit, rng: np.random.Generator, pitch_deg: float = 0.0,
                 focal_length_mm: float | None = None) -> None:
        """``focal_length_mm`` (needed to report v) defaults to the focal length implied by the spec's first-order
        gain, f = sqrt(1000 * gain_mm_per_unit / gain_dioptres_per_unit) (exact for the presets in
        :mod:`slamscale.sim.cameras`); pass ``module.focal_length_mm`` for a hand-made spec."""
        self.unit = unit
        self._rng = rng
        self.pitch_deg = finite_float("pitch_deg", pitch_deg)
        spec = unit.spec
        if focal_length_mm is None:
            focal_length_mm = math.sqrt(1000.0 * spec.gain_mm_per_unit / spec.gain_dioptres_per_unit)
        self._f_mm = finite_float("focal_length_mm", focal_length_mm)
        self._commanded = float(unit.spec.position_at_zero_dioptres)
        self._direction = 0
        self._effective = self._commanded
        self._settle()

    @classmethod
    def for_module(cls, module, unit: ActuatorUnit | None, rng: np.random.Generator, pitch_deg: float = 0.0):
        """Convenience: an actuator for ``module`` (an ideal unit of its spec when ``unit`` is None)."""
        unit = ActuatorUnit(spec=module.actuator) if unit is None else unit
        return cls(unit, rng, pitch_deg=pitch_deg, focal_length_mm=module.focal_length_mm)

    # --- state -------------------------------------------------------------------------------------------------
    @property
    def commanded_position(self) -> float:
        return self._commanded

    @property
    def last_direction(self) -> int:
        """+1: last approach from below, -1: from above, 0: not moved yet."""
        return self._direction

    @property
    def effective_position(self) -> float:
        return self._effective

    def set_pitch_deg(self, pitch_deg: float) -> None:
        """Change the optical axis elevation (takes effect at the next settle)."""
        self.pitch_deg = finite_float("pitch_deg", pitch_deg)

    def move_to(self, position: float) -> float:
        """Command ``position``, settle, and return the TRUE image distance v (mm)."""
        spec = self.unit.spec
        p = finite_float("position", position)
        if p < spec.position_min or p > spec.position_max:
            raise OutOfRangeError(
                f"position {p} outside the driver range [{spec.position_min}, {spec.position_max}] {spec.position_unit}"
            )
        if self.unit.imperfections.quantisation:
            p = float(np.floor(p + 0.5))
        if p > self._commanded:
            self._direction = 1
        elif p < self._commanded:
            self._direction = -1
        self._commanded = p
        self._settle()
        return self.image_distance_mm()

    def _settle(self) -> None:
        imp = self.unit.imperfections
        eff = self._commanded - self._direction * imp.hysteresis_units
        eff -= imp.gravity_offset_units * math.sin(math.radians(self.pitch_deg))
        if imp.settling_jitter_units > 0:
            eff += imp.settling_jitter_units * float(self._rng.standard_normal())
        self._effective = eff

    def image_distance_mm(self) -> float:
        """True lens-to-sensor distance v (mm) at the current settled state."""
        return float(self.unit.static_image_distance_mm(self._effective, self._f_mm))

    def in_focus_distance_mm(self) -> float:
        """Exact thin-lens object distance u in focus for the current true v (inf at or beyond infinity)."""
        v = self.image_distance_mm()
        f = self._f_mm
        return math.inf if v <= f else f * v / (v - f)
