"""Input checks for public boundaries (slamscale and its hosts): each raises InvalidInputError naming the value and
the fix. Public: tracker and host code use them as the library does."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from slamscale.errors import InvalidInputError


def _not_bool(name: str, value: Any) -> None:
    if isinstance(value, (bool, np.bool_)):
        raise InvalidInputError(f"{name} must be a number, got the boolean {value!r}")


def _as_float(name: str, value: Any) -> float:
    """``value`` as a float, or raise naming ``name`` (a boolean is not a number)."""
    _not_bool(name, value)
    try:
        return float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a number, got {value!r}") from None


def positive_float(name: str, value: Any) -> float:
    """Return ``value`` as a finite float > 0, or raise naming ``name`` (a boolean is not a number)."""
    out = _as_float(name, value)
    if not math.isfinite(out) or out <= 0.0:
        raise InvalidInputError(f"{name} must be a finite number > 0, got {value!r}")
    return out


def finite_float(name: str, value: Any) -> float:
    """Return ``value`` as a finite float, or raise naming ``name`` (a boolean is not a number)."""
    out = _as_float(name, value)
    if not math.isfinite(out):
        raise InvalidInputError(f"{name} must be finite, got {value!r}")
    return out


def positive_int(name: str, value: Any) -> int:
    """Return ``value`` as an int > 0 (an integral number, not a boolean), or raise naming ``name``."""
    _not_bool(name, value)
    if isinstance(value, (int, np.integer)):
        out = int(value)
    elif isinstance(value, (float, np.floating)) and math.isfinite(value) and float(value).is_integer():
        out = int(value)
    else:
        raise InvalidInputError(f"{name} must be an integer, got {value!r}")
    if out <= 0:
        raise InvalidInputError(f"{name} must be > 0, got {value!r}")
    return out


def finite_array(name: str, value: Any, shape: tuple[int | None, ...] | None = None) -> np.ndarray:
    """Return ``value`` as a float64 array, checking finiteness and (``None`` = any) the shape. Booleans are not
    numbers."""
    _not_bool(name, value)
    if isinstance(value, np.ndarray) and value.dtype == bool:
        raise InvalidInputError(f"{name} must be numeric, got a boolean array")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be numeric, got {type(value).__name__}") from None
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
            raise InvalidInputError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} contains NaN or infinite values")
    return arr
