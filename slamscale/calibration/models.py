"""The five lens-position models. Units: distances in mm, positions in the driver's own units.

Notation: u object distance, v image distance (lens to sensor), f focal length, 1/f = 1/u + 1/v (eq. 1 of the paper),
e = v - f the lens extension from its infinity position (e = f^2/(u - f)), w = 1/u.

- ``two-point`` (paper mode 1): v = v0 + (m - m0) * unit (eq. 3), unit and v0 from two focusings at known distances.
- ``hyperbolic`` (paper mode 2): m = a/u + b, so u = a/(m - b).
- ``hyperbolic-one-step`` (mode 2 with one-step user calibration): dm = m_ref - m = a/u + c, fitted on pooled units;
  each unit supplies its own m_ref (its reading at the reference distance, 70 mm in the paper).
- ``linear-dioptre``: dioptres = gain * (position - position_at_infinity), u = 1000/dioptres (Camera2, libcamera,
  FCam N900). Identical in form to ``hyperbolic`` with a = 1000/gain, b = position_at_infinity.
- ``thin-lens-actuator``: v = f + gain * (p - offset) [+ q (p - offset)^2], u = f v/(v - f): the exact thin lens
  driven by an actuator whose displacement is linear in its drive (voice coil). ``linear-dioptre`` is its
  first-order form: it takes e = f^2/u instead of f^2/(u - f), a relative difference of f/(u - f) (8 % at 70 mm
  for f = 5.2 mm).

Direction: on some drivers the position grows toward near focus (N900, libcamera), on others it shrinks; every
model carries the direction in the sign of its gain/unit/a and works either way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Sequence

from slamscale.validate import finite_float, positive_float
from slamscale.calibration._base import MODEL_CLASSES, LensPositionModel, checked_range
from slamscale.errors import CalibrationError, InvalidInputError, OutOfRangeError


def _nonzero(name: str, value: Any) -> float:
    x = finite_float(name, value)
    if x == 0.0:
        raise InvalidInputError(f"{name} must be non-zero, got {value!r}")
    return x


def _thin_lens_position_check(f_mm: float, inverse_distance: float) -> float:
    """Lens extension e = f^2 w/(1 - f w) for w = 1/u; u must exceed f."""
    if f_mm * inverse_distance >= 1.0:
        raise OutOfRangeError(
            f"distance {1.0 / inverse_distance!r} mm is not beyond the focal length {f_mm} mm: no thin-lens focus"
        )
    return f_mm * f_mm * inverse_distance / (1.0 - f_mm * inverse_distance)


@dataclass(frozen=True)
class TwoPointThinLens(LensPositionModel):
    """Paper mode 1: v = v0_mm + (m - m0) * unit_mm_per_position, u = f v/(v - f).

    ``v0_mm``/``m0`` are the image distance and motor count at the far calibration focusing; the unit may be
    negative (counts that shrink toward near focus).
    """

    kind: ClassVar[str] = "two-point"
    focal_length_mm: float
    v0_mm: float
    m0: float
    unit_mm_per_position: float
    position_range: tuple[float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "focal_length_mm", positive_float("focal_length_mm", self.focal_length_mm))
        object.__setattr__(self, "v0_mm", positive_float("v0_mm", self.v0_mm))
        object.__setattr__(self, "m0", finite_float("m0", self.m0))
        object.__setattr__(self, "unit_mm_per_position", _nonzero("unit_mm_per_position", self.unit_mm_per_position))
        object.__setattr__(self, "position_range", checked_range("position_range", self.position_range))
        self._check_valid_over_range()

    @classmethod
    def from_two_focusings(
        cls,
        f_mm: float,
        first: tuple[float, float],
        second: tuple[float, float],
        *,
        position_range: tuple[float, float] | None = None,
    ) -> TwoPointThinLens:
        """From two (distance_mm, motor count) focusings: near the minimum focus distance and ~1/6 hyperfocal.

        Default ``position_range``: from the near calibration position to the infinity-focus position (v = f).
        """
        f = positive_float("f_mm", f_mm)
        (u1, m1), (u2, m2) = first, second
        u1, u2 = positive_float("first distance_mm", u1), positive_float("second distance_mm", u2)
        m1, m2 = finite_float("first position", m1), finite_float("second position", m2)
        for u in (u1, u2):
            if u <= f:
                raise InvalidInputError(f"calibration distance {u} mm must exceed the focal length {f} mm")
        if u1 == u2:
            raise CalibrationError(f"the two calibration focusings must be at different distances, both at {u1} mm")
        if m1 == m2:
            raise CalibrationError(
                f"the two calibration focusings ({u1} mm, {u2} mm) gave the same position {m1}: the lens did not move"
            )
        (u_near, m_near), (u_far, m_far) = sorted([(u1, m1), (u2, m2)])
        v_near, v_far = f * u_near / (u_near - f), f * u_far / (u_far - f)
        unit = (v_near - v_far) / (m_near - m_far)
        if position_range is None:
            m_inf = m_far + (f - v_far) / unit
            position_range = (min(m_near, m_inf), max(m_near, m_inf))
        return cls(f, v_far, m_far, unit, tuple(position_range))  # type: ignore[arg-type]

    def _image_distance(self, position: float) -> float:
        return self.v0_mm + (position - self.m0) * self.unit_mm_per_position

    def _inverse_distance(self, position: float) -> float:
        v = self._image_distance(position)
        return (v - self.focal_length_mm) / (self.focal_length_mm * v)

    def _d_inverse_distance(self, position: float) -> float:
        v = self._image_distance(position)
        return self.unit_mm_per_position / (v * v)

    def _position_from_inverse_distance(self, inverse_distance: float) -> float:
        e = _thin_lens_position_check(self.focal_length_mm, inverse_distance)
        return self.m0 + (self.focal_length_mm + e - self.v0_mm) / self.unit_mm_per_position

    def _parameters(self) -> dict[str, Any]:
        return {"focal_length_mm": self.focal_length_mm, "v0_mm": self.v0_mm, "m0": self.m0,
                "unit_mm_per_position": self.unit_mm_per_position, "position_range": self.position_range}


@dataclass(frozen=True)
class HyperbolicModel(LensPositionModel):
    """Paper mode 2: m = a/u + b (a in position*mm), u = a/(m - b); b is the infinity position."""

    kind: ClassVar[str] = "hyperbolic"
    a: float
    b: float
    position_range: tuple[float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "a", _nonzero("a", self.a))
        object.__setattr__(self, "b", finite_float("b", self.b))
        object.__setattr__(self, "position_range", checked_range("position_range", self.position_range))
        self._check_valid_over_range()

    def _inverse_distance(self, position: float) -> float:
        return (position - self.b) / self.a

    def _d_inverse_distance(self, position: float) -> float:
        return 1.0 / self.a

    def _position_from_inverse_distance(self, inverse_distance: float) -> float:
        return self.a * inverse_distance + self.b

    def _parameters(self) -> dict[str, Any]:
        return {"a": self.a, "b": self.b, "position_range": self.position_range}


@dataclass(frozen=True)
class HyperbolicOneStepModel(LensPositionModel):
    """Mode 2 with one-step user calibration: dm = m_ref - m = a/u + c, u = a/(dm - c).

    Sign convention (the paper's): dm = m_ref - m, where m_ref is this unit's own reading when focused at
    ``reference_distance_mm`` (the near user calibration, 70 mm in the paper). On a driver whose count grows toward
    near focus (N900) dm >= 0 at and beyond the reference distance and a < 0; on a driver whose count shrinks
    toward near focus dm <= 0 and a > 0. The fit does not care; ``a`` carries the direction.
    ``offset_range`` is the (min, max) dm the pooled fit covers. The pooled model has ``reference_position=None``
    and converts offsets only (``distance_from_offset_mm``); ``with_user_reference(m_ref)`` personalises it.
    """

    kind: ClassVar[str] = "hyperbolic-one-step"
    a: float
    c: float
    reference_distance_mm: float
    offset_range: tuple[float, float]
    reference_position: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "a", _nonzero("a", self.a))
        object.__setattr__(self, "c", finite_float("c", self.c))
        object.__setattr__(self, "reference_distance_mm",
                           positive_float("reference_distance_mm", self.reference_distance_mm))
        object.__setattr__(self, "offset_range", checked_range("offset_range", self.offset_range))
        if self.reference_position is not None:
            object.__setattr__(self, "reference_position", finite_float("reference_position", self.reference_position))
        lo, hi = self.offset_range
        w_lo, w_hi = (lo - self.c) / self.a, (hi - self.c) / self.a
        if min(w_lo, w_hi) < -1e-9 * max(abs(w_lo), abs(w_hi)):
            raise CalibrationError(
                f"{self.kind} model focuses beyond infinity inside its offset range [{lo}, {hi}]: {self}"
            )

    def with_user_reference(self, reference_position: float) -> HyperbolicOneStepModel:
        """This model personalised with a unit's reading ``reference_position`` at ``reference_distance_mm``."""
        return replace(self, reference_position=finite_float("reference_position", reference_position))

    def _m_ref(self) -> float:
        if self.reference_position is None:
            raise CalibrationError(
                "this hyperbolic-one-step model has no user reference: focus the unit at "
                f"{self.reference_distance_mm} mm once and call with_user_reference(that position)"
            )
        return self.reference_position

    @property
    def position_range(self) -> tuple[float, float]:  # type: ignore[override]
        m_ref = self._m_ref()
        lo, hi = self.offset_range
        return (m_ref - hi, m_ref - lo)

    def distance_from_offset_mm(self, offset: float) -> float:
        """u for dm = m_ref - m (``offset``), without a user reference; OutOfRangeError outside offset_range."""
        dm = finite_float("offset", offset)
        lo, hi = self.offset_range
        tol = 1e-9 * (hi - lo) + 1e-12
        if dm < lo - tol or dm > hi + tol:
            raise OutOfRangeError(f"offset m_ref - m = {dm!r} is outside the calibrated offset range [{lo}, {hi}]")
        w = (dm - self.c) / self.a
        return math.inf if w <= 0.0 else 1.0 / w

    def _inverse_distance(self, position: float) -> float:
        return (self._m_ref() - position - self.c) / self.a

    def _d_inverse_distance(self, position: float) -> float:
        return -1.0 / self.a

    def _position_from_inverse_distance(self, inverse_distance: float) -> float:
        return self._m_ref() - (self.a * inverse_distance + self.c)

    def _parameters(self) -> dict[str, Any]:
        return {"a": self.a, "c": self.c, "reference_distance_mm": self.reference_distance_mm,
                "offset_range": self.offset_range, "reference_position": self.reference_position}


@dataclass(frozen=True)
class LinearDioptreModel(LensPositionModel):
    """dioptres = gain * (position - position_at_infinity); u = 1000 / dioptres (mm)."""

    kind: ClassVar[str] = "linear-dioptre"
    gain_dioptres_per_position: float
    position_at_infinity: float
    position_range: tuple[float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "gain_dioptres_per_position",
                           _nonzero("gain_dioptres_per_position", self.gain_dioptres_per_position))
        p_inf = finite_float("position_at_infinity", self.position_at_infinity)
        object.__setattr__(self, "position_at_infinity", p_inf)
        object.__setattr__(self, "position_range", checked_range("position_range", self.position_range))
        self._check_valid_over_range()

    @classmethod
    def fcam_n900(cls) -> LinearDioptreModel:
        """Nokia N900 (AD5820 VCM) per the FCam N900 lens code: 0.0315 D/tick, 227 ticks at infinity, 0..20 D."""
        gain, p_inf = 0.0315, 227.0
        return cls(gain, p_inf, (p_inf, p_inf + 20.0 / gain))

    @classmethod
    def physical_dioptres(cls, max_dioptres: float = 100.0) -> LinearDioptreModel:
        """The identity map for readings that already are physical dioptres (Android Camera2 CALIBRATED or
        APPROXIMATE ``LENS_FOCUS_DISTANCE``, libcamera ``LensPosition``): u = 1000 / reading, over 0 (infinity) to
        ``max_dioptres`` (default 100 D = 10 mm, nearer than any phone's close focus, so a larger reading is refused
        as out of range rather than read)."""
        return cls(1.0, 0.0, (0.0, positive_float("max_dioptres", max_dioptres)))

    @classmethod
    def from_libcamera_map(
        cls, dioptre_code_pairs: Sequence[tuple[float, float]], *, dioptre_range: tuple[float, float] | None = None
    ) -> LinearDioptreModel:
        """From a libcamera ``rpi.af`` "map" [(dioptres, driver code), ...] (e.g. imx708 [(0, 445), (15, 925)]).

        The map must be linear (two points, or collinear points; libcamera interpolates piecewise otherwise).
        ``dioptre_range`` defaults to the map's own dioptre span.
        """
        pts = [(finite_float("map dioptres", d), finite_float("map driver code", c)) for d, c in dioptre_code_pairs]
        if len(pts) < 2:
            raise CalibrationError(f"a libcamera map needs at least two (dioptres, code) points, got {pts}")
        pts.sort()
        (d0, c0), (d1, c1) = pts[0], pts[-1]
        if d1 == d0 or c1 == c0:
            raise CalibrationError(f"libcamera map {pts} does not span a dioptre and a code range")
        gain = (d1 - d0) / (c1 - c0)
        p_inf = c0 - d0 / gain
        for d, c in pts[1:-1]:
            if abs(p_inf + d / gain - c) > 1e-9 * abs(c1 - c0):
                raise CalibrationError(
                    f"libcamera map {pts} is piecewise linear (point ({d}, {c}) off the line): not a linear-dioptre"
                )
        d_lo, d_hi = checked_range("dioptre_range", dioptre_range) if dioptre_range is not None else (d0, d1)
        ends = (p_inf + d_lo / gain, p_inf + d_hi / gain)
        return cls(gain, p_inf, (min(ends), max(ends)))

    def as_hyperbolic(self) -> HyperbolicModel:
        """The same map written as m = a/u + b: a = 1000/gain, b = position_at_infinity."""
        return HyperbolicModel(1000.0 / self.gain_dioptres_per_position, self.position_at_infinity, self.position_range)

    def dioptres(self, position: float) -> float:
        """Focus in dioptres (1/m) at ``position`` (range-checked)."""
        return self.gain_dioptres_per_position * (self._check_position(position) - self.position_at_infinity)

    def _inverse_distance(self, position: float) -> float:
        return self.gain_dioptres_per_position * (position - self.position_at_infinity) / 1000.0

    def _d_inverse_distance(self, position: float) -> float:
        return self.gain_dioptres_per_position / 1000.0

    def _position_from_inverse_distance(self, inverse_distance: float) -> float:
        return self.position_at_infinity + 1000.0 * inverse_distance / self.gain_dioptres_per_position

    def _parameters(self) -> dict[str, Any]:
        return {"gain_dioptres_per_position": self.gain_dioptres_per_position,
                "position_at_infinity": self.position_at_infinity, "position_range": self.position_range}


@dataclass(frozen=True)
class ThinLensActuatorModel(LensPositionModel):
    """Exact thin lens, actuator displacement v - f = g x + q x^2 with x = position - offset_position (mm).

    ``offset_position`` is the infinity-focus position; ``quadratic_mm_per_position2`` (q) is 0 for the physical
    two-parameter voice-coil model. The model must stay monotonic over ``position_range`` (checked).
    """

    kind: ClassVar[str] = "thin-lens-actuator"
    focal_length_mm: float
    gain_mm_per_position: float
    offset_position: float
    position_range: tuple[float, float]
    quadratic_mm_per_position2: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "focal_length_mm", positive_float("focal_length_mm", self.focal_length_mm))
        object.__setattr__(self, "gain_mm_per_position", _nonzero("gain_mm_per_position", self.gain_mm_per_position))
        object.__setattr__(self, "offset_position", finite_float("offset_position", self.offset_position))
        object.__setattr__(self, "quadratic_mm_per_position2",
                           finite_float("quadratic_mm_per_position2", self.quadratic_mm_per_position2))
        object.__setattr__(self, "position_range", checked_range("position_range", self.position_range))
        self._check_valid_over_range()

    def _extension(self, position: float) -> float:
        x = position - self.offset_position
        return self.gain_mm_per_position * x + self.quadratic_mm_per_position2 * x * x

    def _inverse_distance(self, position: float) -> float:
        e = self._extension(position)
        return e / (self.focal_length_mm * (self.focal_length_mm + e))

    def _d_inverse_distance(self, position: float) -> float:
        x = position - self.offset_position
        v = self.focal_length_mm + self._extension(position)
        return (self.gain_mm_per_position + 2.0 * self.quadratic_mm_per_position2 * x) / (v * v)

    def _position_from_inverse_distance(self, inverse_distance: float) -> float:
        e = _thin_lens_position_check(self.focal_length_mm, inverse_distance)
        g, q = self.gain_mm_per_position, self.quadratic_mm_per_position2
        disc = g * g + 4.0 * q * e
        if disc < 0.0:
            raise OutOfRangeError(f"distance {1.0 / inverse_distance!r} mm is beyond what this actuator reaches")
        return self.offset_position + 2.0 * e / (g + math.copysign(math.sqrt(disc), g))

    def _parameters(self) -> dict[str, Any]:
        return {"focal_length_mm": self.focal_length_mm, "gain_mm_per_position": self.gain_mm_per_position,
                "offset_position": self.offset_position, "position_range": self.position_range,
                "quadratic_mm_per_position2": self.quadratic_mm_per_position2}


MODEL_NAMES: tuple[str, ...] = tuple(MODEL_CLASSES)
