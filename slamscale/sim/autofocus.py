"""Contrast-detect autofocus emulation: coarse-to-fine hill climb, as in a native camera app or libcamera rpi.af.

The search (positions in driver units) follows libcamera's rpi.af "programmed scan" (src/ipa/rpi/controller/rpi/
af.cpp, doScan): coarse steps from the start end until the contrast drops below ``contrast_ratio`` x the best seen
(or the range ends); then jump to 2 fine steps beyond the coarse peak and step back with fine steps, at most
``fine_samples`` frames or until the contrast again drops below the ratio; then pick the peak. libcamera picks the
peak with a quadratic fit (``final_pick="quadratic"``); a native phone app reports the best *sampled* position
(``"best_sample"``, the default), which is what the N900's V4L2 ``FOCUS_ABSOLUTE`` reads after a lock. Finally the
lens is moved to the locked position (one more frame), so the actuator state (hysteresis) is physical.

``measure_at(position)`` commands the actuator, renders and returns a focus value, so the search is independent of
the renderer (see :func:`slamscale.sim.defocus.planar_focus_probe`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from slamscale.validate import finite_float
from slamscale.errors import InvalidInputError

__all__ = ["AfStatus", "HillClimbConfig", "AutofocusResult", "hill_climb_autofocus", "laplacian_variance"]

_STARTS = ("far", "near", "current")
_PICKS = ("best_sample", "quadratic")


class AfStatus(enum.Enum):
    LOCKED = "locked"
    FLAT_CURVE = "flat_curve"
    FRAME_BUDGET = "frame_budget"


@dataclass(frozen=True)
class HillClimbConfig:
    """Search settings in driver units. ``fine_step`` 0 disables the fine pass (libcamera "fast" speed).

    ``position_quantum``: commanded positions are rounded to multiples of it (1 = integer driver codes, 0 = off).
    ``min_relative_contrast``: the lock fails as a flat curve when (max - min) / max of the focus values is below it.
    """

    coarse_step: float
    fine_step: float
    start: str = "far"
    max_frames: int = 60
    contrast_ratio: float = 0.75
    fine_samples: int = 5
    final_pick: str = "best_sample"
    min_relative_contrast: float = 0.05
    move_to_lock: bool = True
    position_quantum: float = 1.0

    def __post_init__(self) -> None:
        if not math.isfinite(self.coarse_step) or self.coarse_step <= 0:
            raise InvalidInputError(f"coarse_step must be > 0, got {self.coarse_step!r}")
        if not math.isfinite(self.fine_step) or self.fine_step < 0 or self.fine_step > self.coarse_step:
            raise InvalidInputError(f"fine_step must be in [0, coarse_step], got {self.fine_step!r}")
        if self.start not in _STARTS:
            raise InvalidInputError(f"start must be one of {_STARTS}, got {self.start!r}")
        if self.final_pick not in _PICKS:
            raise InvalidInputError(f"final_pick must be one of {_PICKS}, got {self.final_pick!r}")
        if int(self.max_frames) != self.max_frames or self.max_frames < 3:
            raise InvalidInputError(f"max_frames must be an integer >= 3, got {self.max_frames!r}")
        if not 0 < self.contrast_ratio < 1:
            raise InvalidInputError(f"contrast_ratio must be in (0, 1), got {self.contrast_ratio!r}")
        if not math.isfinite(self.position_quantum) or self.position_quantum < 0:
            raise InvalidInputError(f"position_quantum must be >= 0 (0 = continuous), got {self.position_quantum!r}")
        if int(self.fine_samples) != self.fine_samples or self.fine_samples < 1:
            raise InvalidInputError(f"fine_samples must be a positive integer, got {self.fine_samples!r}")

    @classmethod
    def from_dioptres(cls, actuator_spec, coarse_dioptres: float = 1.0, fine_dioptres: float = 0.25, **kw):
        """Steps given in dioptres (libcamera rpi.af 'normal' speed: 1.0 D / 0.25 D) converted to driver units
        with the spec's published dioptre map."""
        g = actuator_spec.gain_dioptres_per_unit
        return cls(coarse_step=coarse_dioptres / g, fine_step=fine_dioptres / g, **kw)


@dataclass(frozen=True)
class AutofocusResult:
    """The AF lock: commanded position a native app would report, and every frame of the search."""

    locked_position: float
    n_frames: int
    positions: tuple[float, ...]
    focus_values: tuple[float, ...]
    success: bool
    reason: str
    status: AfStatus = AfStatus.LOCKED


class _BudgetExhausted(Exception):
    pass


def _parabolic_peak(xs, ys, i):
    """Vertex of the parabola through samples i-1, i, i+1 (sorted by x); the sample itself at an end."""
    if i == 0 or i == len(xs) - 1:
        return xs[i]
    x0, x1, x2 = xs[i - 1], xs[i], xs[i + 1]
    y0, y1, y2 = ys[i - 1], ys[i], ys[i + 1]
    den = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
    b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / den
    if a >= 0:
        return x1
    return float(np.clip(-b / (2 * a), x0, x2))


def _record(samples: dict, measure, p: float) -> float:
    """Measure at p; store the value under the position actually commanded (after rounding); return it."""
    val, actual = measure(p)
    samples[actual] = val
    return actual


def _coarse_pass(coarse: dict, measure, p: float, direction: float, best: float, lo: float, hi: float, config):
    """Coarse steps from ``p`` until the contrast drops below ratio x best (returns (True, p)) or the range ends."""
    while True:
        if (direction > 0 and p >= hi - 1e-9) or (direction < 0 and p <= lo + 1e-9):
            return False, p
        nxt = min(max(p + direction * config.coarse_step, lo), hi)
        prev, p = p, _record(coarse, measure, nxt)
        if p == prev:  # step smaller than the position quantum
            return False, p
        best = max(best, coarse[p])
        if coarse[p] < config.contrast_ratio * best:
            return True, p


def _peak(samples, pick):
    xs = sorted(samples)
    ys = [samples[x] for x in xs]
    i = int(np.argmax(ys))
    return xs[i] if pick == "best_sample" else _parabolic_peak(xs, ys, i)


def hill_climb_autofocus(
    measure_at: Callable[[float], float],
    position_range: tuple[float, float],
    config: HillClimbConfig,
    start_position: float | None = None,
) -> AutofocusResult:
    """Run a coarse-to-fine contrast hill climb over ``position_range`` = (lo, hi) and return the lock.

    ``start="far"`` scans upwards from lo (far focus for a VCM), ``"near"`` downwards from hi, ``"current"`` starts
    at ``start_position`` and climbs in the direction where contrast rises.
    """
    lo = finite_float("position_range[0]", position_range[0])
    hi = finite_float("position_range[1]", position_range[1])
    if hi - lo < config.coarse_step:
        raise InvalidInputError(f"position_range {position_range!r} is shorter than one coarse step")
    positions: list[float] = []
    values: list[float] = []

    def measure(p: float) -> float:
        if len(positions) >= config.max_frames:
            raise _BudgetExhausted
        p = float(min(max(p, lo), hi))
        q = config.position_quantum
        if q > 0:  # the driver takes integer codes: the app commands (and reports) whole units
            p = min(max(math.floor(p / q + 0.5) * q, math.ceil(lo / q) * q), math.floor(hi / q) * q)
        val = float(measure_at(p))
        if not math.isfinite(val):
            raise InvalidInputError(f"measure_at({p}) returned a non-finite focus value {val!r}")
        positions.append(p)
        values.append(val)
        return val, p

    if config.start == "current":
        if start_position is None:
            raise InvalidInputError('start="current" needs start_position')
        p0 = min(max(finite_float("start_position", start_position), lo), hi)
    else:
        p0 = lo if config.start == "far" else hi
    direction = 1.0 if config.start == "far" else -1.0
    coarse: dict[float, float] = {}
    fine: dict[float, float] = {}
    try:
        if config.start == "current":
            probe = p0 + config.coarse_step if p0 + config.coarse_step <= hi else p0 - config.coarse_step
            p0 = _record(coarse, measure, p0)
            probe = _record(coarse, measure, probe)
            direction = math.copysign(1.0, probe - p0) if coarse[probe] >= coarse[p0] else -math.copysign(
                1.0, probe - p0)
            p = max(p0, probe) if direction > 0 else min(p0, probe)
            best = max(coarse.values())
        else:
            p = _record(coarse, measure, p0)
            best = coarse[p]
        # coarse pass; from "current" it is reversed once when it reached the range limit without a contrast
        # drop and without a rise of at least the contrast ratio either (i.e. no peak on that side)
        dropped, p = _coarse_pass(coarse, measure, p, direction, best, lo, hi, config)
        vals = coarse.values()
        if config.start == "current" and not dropped and min(vals) >= config.contrast_ratio * max(vals):
            direction = -direction
            p = min(p0, probe) if direction < 0 else max(p0, probe)
            dropped, p = _coarse_pass(coarse, measure, p, direction, max(coarse.values()), lo, hi, config)
        peak = _peak(coarse, config.final_pick)
        # fine pass: from 2 fine steps beyond the coarse peak, back towards it and past it
        if config.fine_step > 0:
            p = peak + direction * 2.0 * config.fine_step
            p = min(p, max(coarse)) if direction > 0 else max(p, min(coarse))
            best_fine = -math.inf
            for _ in range(int(config.fine_samples)):
                if p < lo - 1e-9 or p > hi + 1e-9:
                    break
                p = _record(fine, measure, p)
                val = fine[p]
                best_fine = max(best_fine, val)
                if val < config.contrast_ratio * best_fine:
                    break
                p -= direction * config.fine_step
            locked = _peak(fine, config.final_pick) if fine else peak
        else:
            locked = peak
        if config.move_to_lock:
            measure(locked)
            locked = positions[-1]
    except _BudgetExhausted:
        best_i = int(np.argmax(values))
        return AutofocusResult(positions[best_i], len(positions), tuple(positions), tuple(values), False,
                               f"frame budget of {config.max_frames} exhausted before the lock",
                               AfStatus.FRAME_BUDGET)
    vmax, vmin = max(values), min(values)
    if vmax <= 0 or (vmax - vmin) / vmax < config.min_relative_contrast:
        return AutofocusResult(locked, len(positions), tuple(positions), tuple(values), False,
                               f"flat focus curve: relative contrast {(vmax - vmin) / max(vmax, 1e-300):.3g} < "
                               f"{config.min_relative_contrast}", AfStatus.FLAT_CURVE)
    at_end = (locked <= lo + 1e-9) or (locked >= hi - 1e-9)
    reason = "locked at the end of the search range" if at_end else "locked"
    return AutofocusResult(float(locked), len(positions), tuple(positions), tuple(values), True, reason)


def laplacian_variance(image: np.ndarray) -> float:
    """A simple focus measure (variance of the 3x3 Laplacian), local so the simulator does not need
    :mod:`slamscale.focus`."""
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0:
        raise InvalidInputError(f"image must be a non-empty 2-D array, got shape {img.shape}")
    lap = cv2.Laplacian(img.astype(np.float32), cv2.CV_32F, ksize=3)
    return float(lap.var())
