"""Configuration of the simulated N900 depth-from-focus study (the reference paper's "empirical study").

Everything that shapes the experiment is here, in nested frozen dataclasses with a ``full()`` preset (the paper's
protocol: 4 phones, 14 distances from 70 to 500 mm, 20 repetitions) and a ``quick()`` preset (a demo/test-sized
run). No module-level tunables.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from slamscale.errors import InvalidInputError
from slamscale.focus import DEFAULT_FOCUS_MEASURE, FOCUS_MEASURES
from slamscale.sim.actuator import ActuatorImperfections
from slamscale.sim.defocus import SensorNoise
from slamscale.sweep import PeakModel

__all__ = ["AfLockDesign", "SweepDesign", "DffExperimentConfig", "PAPER_DISTANCES_MM"]

PAPER_DISTANCES_MM: tuple[float, ...] = (70.0, 80.0, 90.0, 100.0, 125.0, 150.0, 175.0, 200.0, 250.0, 300.0, 350.0,
                                         400.0, 450.0, 500.0)


@dataclass(frozen=True)
class AfLockDesign:
    """The phone's own contrast autofocus (the paper's reading: the lens position after a successful lock).

    Steps in dioptres through the published N900 map (libcamera rpi.af "normal" speed: 1.0 D coarse, 0.25 D fine);
    ``start="current"``: the search climbs from wherever the lens is (the paper refocused the phone at a random
    distance before each gstreamer measurement, which only matters for an AF that starts where it is).
    """

    coarse_dioptres: float = 1.0
    fine_dioptres: float = 0.25
    start: str = "current"
    final_pick: str = "best_sample"


@dataclass(frozen=True)
class SweepDesign:
    """Our focus sweep after the AF lock: pre-position ``approach_ticks`` below the start, then step UP by
    ``step_ticks`` over ``lock - half_width_ticks .. lock + half_width_ticks`` (one approach direction, so the
    actuator hysteresis is the same in calibration and use), focus measure ``focus_measure`` on the full-resolution
    centre ROI; if the sampled maximum is within ``edge_margin_samples`` of an end the sweep is repeated once,
    centred on it. ``peak_window_half_width``: samples each side of the maximum in the Gaussian peak fit.

    ``focus_measure="auto"``: every measure in ``candidate_measures`` is computed on the CALIBRATION sweeps and the
    one with the fewest rejected calibration sweeps is used, ties broken by the largest 5th-percentile curve
    contrast (max/median - 1: the margin against a FLAT rejection); never chosen on test data."""

    step_ticks: float = 2.0
    half_width_ticks: float = 16.0
    approach_ticks: float = 6.0
    focus_measure: str = "auto"
    candidate_measures: tuple[str, ...] = tuple(FOCUS_MEASURES)
    peak_window_half_width: int = 5
    peak_model: PeakModel = PeakModel.GAUSSIAN
    edge_margin_samples: int = 2

    def __post_init__(self) -> None:
        if not (math.isfinite(self.step_ticks) and self.step_ticks > 0):
            raise InvalidInputError(f"step_ticks must be > 0, got {self.step_ticks!r}")
        if not (self.half_width_ticks >= 3 * self.step_ticks):
            raise InvalidInputError(f"half_width_ticks must be >= 3 step_ticks, got {self.half_width_ticks!r}")
        if not self.approach_ticks > 0:
            raise InvalidInputError(f"approach_ticks must be > 0, got {self.approach_ticks!r}")
        for name in (self.focus_measure, *self.candidate_measures):
            if name != "auto" and name not in FOCUS_MEASURES:
                raise InvalidInputError(f"unknown focus measure {name!r}; choose 'auto' or one of "
                                        f"{sorted(FOCUS_MEASURES)}")
        if not self.candidate_measures or "auto" in self.candidate_measures:
            raise InvalidInputError("candidate_measures must name at least one focus measure (not 'auto')")

    @property
    def calibration_measures(self) -> tuple[str, ...]:
        """The measures computed on the calibration sweeps (the first one steers the sweep)."""
        if self.focus_measure == "auto":
            return tuple(dict.fromkeys((DEFAULT_FOCUS_MEASURE, *self.candidate_measures)))
        return (self.focus_measure,)

    @property
    def n_samples(self) -> int:
        return int(round(2 * self.half_width_ticks / self.step_ticks)) + 1


@dataclass(frozen=True)
class DffExperimentConfig:
    """The whole study. Distances in mm, angles in degrees, positions in N900 driver ticks.

    Test session: every phone, every distance in ``distances_mm``, ``repetitions`` measurements (AF lock + sweep),
    each from a random lens position with a random pitch in +-``pitch_range_deg`` and a random aim point on the
    poster within +-``aim_range_mm``. Calibration session (independent random draws, poster
    ``calibration_poster_seed``): ``af_calibration_repetitions`` AF locks per phone at every distance <=
    ``af_calibration_max_distance_mm`` (modes 1/2 use 70/250 mm and the pooled data), one extra AF lock at
    ``one_step_reference_mm`` per phone (the one-step user reference), and ``sweep_calibration_repetitions`` sweeps
    per phone at each of ``sweep_calibration_distances_mm``.
    """

    n_phones: int = 4
    unit_seed: int = 2011
    seed: int = 7
    distances_mm: tuple[float, ...] = PAPER_DISTANCES_MM
    repetitions: int = 20
    pitch_range_deg: float = 5.0
    aim_range_mm: tuple[float, float] = (100.0, 60.0)
    poster_seed: int = 0
    calibration_poster_seed: int = 1
    roi_size_px: tuple[int, int] = (384, 288)
    imperfections: ActuatorImperfections = field(default_factory=ActuatorImperfections)
    noise: SensorNoise = field(default_factory=SensorNoise)
    af: AfLockDesign = field(default_factory=AfLockDesign)
    sweep: SweepDesign = field(default_factory=SweepDesign)
    mode1_distances_mm: tuple[float, float] = (70.0, 250.0)
    af_calibration_max_distance_mm: float = 400.0
    af_calibration_repetitions: int = 10
    one_step_reference_mm: float = 70.0
    sweep_calibration_distances_mm: tuple[float, ...] = (70.0, 100.0, 150.0, 250.0, 400.0)
    sweep_calibration_repetitions: int = 5
    quadratic_significance: float = 3.0
    ranges_mm: tuple[tuple[float, float], ...] = ((70.0, 300.0), (300.0, 500.0))

    def __post_init__(self) -> None:
        if int(self.n_phones) != self.n_phones or self.n_phones < 1:
            raise InvalidInputError(f"n_phones must be a positive integer, got {self.n_phones!r}")
        if int(self.repetitions) != self.repetitions or self.repetitions < 1:
            raise InvalidInputError(f"repetitions must be a positive integer, got {self.repetitions!r}")
        if not self.distances_mm or any(not (60.0 <= d <= 2000.0) for d in self.distances_mm):
            raise InvalidInputError(f"distances_mm must be non-empty, each in [60, 2000] mm, got {self.distances_mm}")
        if not (0.0 <= self.pitch_range_deg <= 45.0):
            raise InvalidInputError(f"pitch_range_deg must be in [0, 45], got {self.pitch_range_deg!r}")
        cal = set(self.sweep_calibration_distances_mm)
        for d in self.mode1_distances_mm:
            if d not in cal:
                raise InvalidInputError(f"mode-1 distance {d} mm must be among sweep_calibration_distances_mm {sorted(cal)} "
                                        "(ours-2pt uses the same two distances)")
        if self.one_step_reference_mm > self.af_calibration_max_distance_mm:
            raise InvalidInputError("one_step_reference_mm must not exceed af_calibration_max_distance_mm")
        if len(cal) < 2 or self.sweep_calibration_repetitions < 1 or self.af_calibration_repetitions < 1:
            raise InvalidInputError("need >= 2 sweep calibration distances and >= 1 calibration repetition")

    @property
    def af_calibration_distances_mm(self) -> tuple[float, ...]:
        """Distances of the AF-lock calibration session: the test distances up to the mode-2 fit limit, plus the
        mode-1 and one-step reference distances."""
        ds = {d for d in self.distances_mm if d <= self.af_calibration_max_distance_mm}
        ds |= set(self.mode1_distances_mm) | {self.one_step_reference_mm}
        return tuple(sorted(ds))

    @classmethod
    def full(cls) -> "DffExperimentConfig":
        """The paper's protocol: 4 phones, 70-500 mm (14 distances), 20 repetitions (the preset study/full)."""
        from slamscale.config import load_preset

        return load_preset(cls, "study", "full")

    @classmethod
    def quick(cls) -> "DffExperimentConfig":
        """A demo/test-sized run (~10-30 s): 2 phones, 5 distances, 3 repetitions, lighter calibration (the preset
        study/quick)."""
        from slamscale.config import load_preset

        return load_preset(cls, "study", "quick")
