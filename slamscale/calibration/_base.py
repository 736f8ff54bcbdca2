"""The common shape of every lens-position model: position <-> object distance u, derivative, sigma, dict I/O.

Every model is written internally in terms of the inverse object distance ``w = 1/u`` (1/mm), because all five are
smooth and monotonic in ``w`` and infinity focus is simply ``w = 0``. A concrete model implements four small private
functions (``_inverse_distance``, ``_d_inverse_distance``, ``_position_from_inverse_distance``, ``_parameters``);
the public, checked API lives here once.

Range tolerance: a position is accepted when it lies inside ``position_range`` widened on each side by
``1e-9 * span + 1e-12`` (``span`` = max - min). This absorbs floating-point round-off of an inverse/forward round trip
only; a real reading beyond the calibrated range is an error, and the caller who trusts an extrapolation must widen
``position_range`` explicitly.
"""

from __future__ import annotations

import abc
import math
from typing import Any, ClassVar

from slamscale.validate import finite_float
from slamscale.errors import CalibrationError, DataFormatError, InvalidInputError, OutOfRangeError


def range_tolerance(position_range: tuple[float, float]) -> float:
    """The documented tolerance (position units) around ``position_range``: round-off only."""
    lo, hi = position_range
    return 1e-9 * (hi - lo) + 1e-12


def checked_range(name: str, value: Any) -> tuple[float, float]:
    """``value`` as a (min, max) pair of finite floats with min < max, or raise naming ``name``."""
    try:
        lo, hi = (finite_float(name, v) for v in value)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a (min, max) pair of numbers, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
        raise InvalidInputError(f"{name} must be finite with min < max, got {value!r}")
    return (lo, hi)


#: kind -> model class, filled as the concrete models are defined (slamscale.calibration.models)
MODEL_CLASSES: dict[str, type["LensPositionModel"]] = {}


class LensPositionModel(abc.ABC):
    """A map between a lens position (motor count, driver code, dioptre reading) and the object distance u (mm).

    Concrete models are frozen dataclasses with a ``position_range`` (min, max) they are valid for. Positions
    outside it (beyond the tolerance in the module docstring) raise OutOfRangeError.
    """

    kind: ClassVar[str]
    position_range: tuple[float, float]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Every concrete model that names its ``kind`` is registered for :meth:`from_dict` (no import of the models
        from here: they import this module)."""
        super().__init_subclass__(**kwargs)
        kind = cls.__dict__.get("kind")
        if kind is not None:
            if kind in MODEL_CLASSES and MODEL_CLASSES[kind] is not cls:
                raise TypeError(f"two lens-position models named {kind!r}: {MODEL_CLASSES[kind].__qualname__} and "
                                f"{cls.__qualname__}")
            MODEL_CLASSES[kind] = cls

    # --- what a concrete model provides (unchecked, scalar) -------------------------------------------------------
    @abc.abstractmethod
    def _inverse_distance(self, position: float) -> float:
        """w = 1/u (1/mm) at ``position``; <= 0 means at or beyond infinity focus."""

    @abc.abstractmethod
    def _d_inverse_distance(self, position: float) -> float:
        """dw/dposition (1/mm per position unit)."""

    @abc.abstractmethod
    def _position_from_inverse_distance(self, inverse_distance: float) -> float:
        """The position focusing at w = 1/u; raise OutOfRangeError if the model cannot reach it."""

    @abc.abstractmethod
    def _parameters(self) -> dict[str, Any]:
        """The constructor arguments as JSON-ready values (without "model")."""

    # --- public, checked API -------------------------------------------------------------------------------------
    def _check_position(self, position: float) -> float:
        p = finite_float("lens position", position)
        lo, hi = self.position_range
        tol = range_tolerance(self.position_range)
        if p < lo - tol or p > hi + tol:
            raise OutOfRangeError(
                f"lens position {p!r} is outside the calibrated range [{lo!r}, {hi!r}] of this {self.kind} "
                "model; recalibrate over a wider range or pass a wider position_range"
            )
        return p

    def object_distance_mm(self, position: float) -> float:
        """Object distance u (mm) focused at ``position``; +inf at the infinity-focus position."""
        w = self._inverse_distance(self._check_position(position))
        return math.inf if w <= 0.0 else 1.0 / w

    def lens_position(self, distance_mm: float) -> float:
        """The lens position focusing at ``distance_mm`` (> 0, +inf allowed); inverse of object_distance_mm."""
        try:
            u = float(distance_mm)
        except (TypeError, ValueError):
            raise InvalidInputError(f"distance_mm must be a number, got {distance_mm!r}") from None
        if math.isnan(u) or u <= 0.0:
            raise InvalidInputError(f"distance_mm must be > 0 (or +inf), got {distance_mm!r}")
        p = self._position_from_inverse_distance(0.0 if math.isinf(u) else 1.0 / u)
        lo, hi = self.position_range
        tol = range_tolerance(self.position_range)
        if not math.isfinite(p) or p < lo - tol or p > hi + tol:
            near, far = self.distance_range_mm
            raise OutOfRangeError(
                f"distance {u!r} mm needs lens position {p!r}, outside the calibrated range [{lo!r}, {hi!r}] "
                f"(distances {near:.6g} to {far:.6g} mm) of this {self.kind} model"
            )
        return p

    def d_distance_d_position(self, position: float) -> float:
        """du/dposition (mm per position unit), analytic: -(dw/dp) / w^2; +-inf at infinity focus."""
        p = self._check_position(position)
        w = self._inverse_distance(p)
        dw = self._d_inverse_distance(p)
        if w <= 0.0:
            return -math.copysign(math.inf, dw)
        return -dw / (w * w)

    def distance_sigma_mm(self, position: float, position_sigma: float) -> float:
        """First-order standard deviation of u: |du/dposition| * ``position_sigma`` (position units, >= 0)."""
        s = finite_float("position_sigma", position_sigma)
        if s < 0.0:
            raise InvalidInputError(f"position_sigma must be >= 0, got {position_sigma!r}")
        slope = abs(self.d_distance_d_position(position))
        if s == 0.0:
            return 0.0
        return slope * s

    @property
    def distance_range_mm(self) -> tuple[float, float]:
        """(nearest, farthest) object distance covered by ``position_range`` (farthest may be +inf)."""
        ends = []
        for p in self.position_range:
            w = self._inverse_distance(p)
            ends.append(math.inf if w <= 0.0 else 1.0 / w)
        return (min(ends), max(ends))

    def _check_valid_over_range(self) -> None:
        """Raise CalibrationError unless w >= 0 and w is strictly monotonic over the whole position range."""
        lo, hi = self.position_range
        w_lo, w_hi = self._inverse_distance(lo), self._inverse_distance(hi)
        d_lo, d_hi = self._d_inverse_distance(lo), self._d_inverse_distance(hi)
        if not all(math.isfinite(x) for x in (w_lo, w_hi, d_lo, d_hi)):
            raise CalibrationError(f"{self.kind} model is not finite over its position range [{lo}, {hi}]: {self}")
        eps = 1e-9 * max(abs(w_lo), abs(w_hi))
        if min(w_lo, w_hi) < -eps:
            p_bad = lo if w_lo < w_hi else hi
            raise CalibrationError(
                f"{self.kind} model focuses beyond infinity at lens position {p_bad} inside its position range "
                f"[{lo}, {hi}]; narrow position_range to the side of the infinity position: {self}"
            )
        if d_lo == 0.0 or d_hi == 0.0 or (d_lo > 0) != (d_hi > 0):
            raise CalibrationError(
                f"{self.kind} model is not monotonic over its position range [{lo}, {hi}] (d(1/u)/dposition "
                f"{d_lo:.3g} at {lo}, {d_hi:.3g} at {hi}): {self}"
            )

    # --- dict I/O ---------------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """{"model": kind, ...parameters}, JSON-ready (tuples as lists)."""
        out: dict[str, Any] = {"model": self.kind}
        for key, value in self._parameters().items():
            out[key] = list(value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LensPositionModel:
        """Build a model from ``to_dict`` output. On the base class, dispatch on d["model"]; strict keys."""
        if not isinstance(d, dict):
            raise DataFormatError(f"a calibration must be a JSON object, got {type(d).__name__}")
        kind = d.get("model")
        if not isinstance(kind, str) or kind not in MODEL_CLASSES:
            raise DataFormatError(f"unknown calibration model {kind!r}; known: {sorted(MODEL_CLASSES)}")
        target = MODEL_CLASSES[kind]
        if cls is not LensPositionModel and target is not cls:
            raise DataFormatError(f"{cls.__name__}.from_dict got a {kind!r} calibration")
        return target._from_parameters({k: v for k, v in d.items() if k != "model"})

    @classmethod
    def _from_parameters(cls, params: dict[str, Any]) -> LensPositionModel:
        """Strict construction from the parameter dict: unknown or missing keys raise DataFormatError."""
        import dataclasses

        fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        required = {n for n, f in fields.items() if f.default is dataclasses.MISSING}
        unknown = sorted(set(params) - set(fields))
        missing = sorted(required - set(params))
        if unknown or missing:
            raise DataFormatError(
                f"{cls.kind} calibration: unknown key(s) {unknown}, missing key(s) {missing}; "
                f"expected {sorted(fields)}"
            )
        for key, value in params.items():
            for item in value if isinstance(value, list) else [value]:
                if isinstance(item, bool) or not (item is None or isinstance(item, (int, float))):
                    what = "a boolean" if isinstance(item, bool) else f"{type(item).__name__} {item!r}"
                    raise DataFormatError(f"{cls.kind} calibration: {key} must be a number, got {what}")
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in params.items()}
        try:
            return cls(**kwargs)
        except (TypeError, ValueError) as exc:
            raise DataFormatError(f"{cls.kind} calibration: {exc}") from None
