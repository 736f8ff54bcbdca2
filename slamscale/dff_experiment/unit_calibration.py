"""The per-phone calibration of ONE actuator unit, with the DFF study's procedure (method "ours").

The user (or the factory) holds the phone square to the A3 poster on a wall (pitch 0) at a few known distances; at
each, the phone's AF locks and then our upward focus sweep runs around the lock (:func:`measure.measure_once`, the
study's renderer and actuator); the sub-step sweep peaks are fitted with the thin-lens-actuator model, upgraded to
the quadratic spring term when it is significant on these data (:func:`methods.fit_ours`). Nothing is copied from
the study: this module only chooses a one-phone configuration of it.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np

from slamscale.calibration import CalibrationFit, LensPositionModel
from slamscale.dff_experiment.config import DffExperimentConfig, SweepDesign
from slamscale.dff_experiment.measure import PhoneRig, make_af_config, make_roi, measure_once
from slamscale.dff_experiment.methods import fit_ours
from slamscale.errors import CalibrationError, InvalidInputError
from slamscale.focus import FOCUS_MEASURES
from slamscale.sim.actuator import Actuator, ActuatorUnit
from slamscale.sim.cameras import CameraModule
from slamscale.sim.defocus import SensorNoise
from slamscale.sim.textures import poster_texture

__all__ = ["UnitCalibrationConfig", "calibrate_unit", "use_position_sigma"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class UnitCalibrationConfig:
    """Options of :func:`calibrate_unit` (the defaults are the study's "ours" calibration, 2 sweeps a distance).

    distances_mm: the known poster distances; repetitions: sweeps per distance; roi_size_px: the full-resolution
    centre window (native pixels) the sweeps measure; focus_measure: the sweep's focus measure (a session uses its
    AF figure of merit's); quadratic_significance: |q| / sigma_q for the spring term; poster_seed: the poster.
    """

    distances_mm: tuple[float, ...] = (70.0, 100.0, 150.0, 250.0, 400.0)
    repetitions: int = 2
    roi_size_px: tuple[int, int] = (384, 288)
    focus_measure: str = "tenengrad"
    quadratic_significance: float = 3.0
    poster_seed: int = 1

    def __post_init__(self) -> None:
        ds = tuple(float(d) for d in self.distances_mm)
        if len(set(ds)) < 2 or any(not (60.0 <= d <= 2000.0) for d in ds):
            raise InvalidInputError(f"distances_mm needs >= 2 distinct distances in [60, 2000] mm, got "
                                    f"{self.distances_mm!r}")
        object.__setattr__(self, "distances_mm", ds)
        if int(self.repetitions) != self.repetitions or self.repetitions < 1:
            raise InvalidInputError(f"repetitions must be an integer >= 1, got {self.repetitions!r}")
        w, h = self.roi_size_px
        if int(w) != w or int(h) != h or w < 16 or h < 16:
            raise InvalidInputError(f"roi_size_px must be two integers >= 16, got {self.roi_size_px!r}")
        if self.focus_measure not in FOCUS_MEASURES:
            raise InvalidInputError(f"unknown focus measure {self.focus_measure!r}; choose one of "
                                    f"{sorted(FOCUS_MEASURES)}")
        if not (math.isfinite(self.quadratic_significance) and self.quadratic_significance > 0):
            raise InvalidInputError(f"quadratic_significance must be > 0, got {self.quadratic_significance!r}")


def _study_config(unit: ActuatorUnit, cfg: UnitCalibrationConfig, noise: SensorNoise) -> DffExperimentConfig:
    """A one-phone study configuration whose calibration session is exactly ``cfg`` (pitch 0: a poster on a wall)."""
    ds = cfg.distances_mm
    return DffExperimentConfig(
        n_phones=1, distances_mm=ds, repetitions=1, pitch_range_deg=0.0, roi_size_px=tuple(cfg.roi_size_px),
        imperfections=unit.imperfections, noise=noise,
        sweep=SweepDesign(focus_measure=cfg.focus_measure, candidate_measures=(cfg.focus_measure,)),
        mode1_distances_mm=(min(ds), max(ds)), af_calibration_max_distance_mm=max(ds),
        one_step_reference_mm=min(ds), sweep_calibration_distances_mm=ds,
        sweep_calibration_repetitions=int(cfg.repetitions), quadratic_significance=cfg.quadratic_significance)


def _widened_to_af_range(model: LensPositionModel, module: CameraModule) -> LensPositionModel:
    """The fitted model valid over the module's AF search range (the fit defaults to the sampled range), clipped on
    the infinity side to where it still focuses in front of the lens."""
    lo, hi = module.actuator.af_range
    offset = getattr(model, "offset_position", None)
    if offset is not None:
        lo = max(lo, math.floor(offset) + 1.0)
    try:
        return dataclasses.replace(model, position_range=(lo, hi))
    except CalibrationError:
        log.warning("the fitted calibration is not valid over the AF range [%g, %g]; keeping the sampled range",
                    lo, hi)
        return model


def calibrate_unit(module: CameraModule, unit: ActuatorUnit, rng: np.random.Generator, *,
                   distances_mm: tuple[float, ...] = UnitCalibrationConfig.distances_mm,
                   repetitions: int = UnitCalibrationConfig.repetitions,
                   roi_size_px: tuple[int, int] = UnitCalibrationConfig.roi_size_px,
                   focus_measure: str = UnitCalibrationConfig.focus_measure,
                   quadratic_significance: float = UnitCalibrationConfig.quadratic_significance,
                   poster_seed: int = UnitCalibrationConfig.poster_seed,
                   noise: SensorNoise | None = None) -> tuple[LensPositionModel, CalibrationFit]:
    """Calibrate ``unit`` (one phone of ``module``) from upward focus sweeps on a poster at ``distances_mm``.

    Returns (model, fit): the thin-lens-actuator model (quadratic term when significant), with its validity range
    widened to the module's AF search range, and the fit on the calibration sweeps (``fit.rms_position_residual``:
    the sweeps' scatter about it, in the unit's lens-position units). Positions are COMMANDED positions approached
    from below at pitch 0: the unit's hysteresis and gravity sag at that posture are inside the model, a use with
    another approach direction or posture is not (see :mod:`slamscale.sim.session` for the sigma of that).
    Raises CalibrationError when fewer than two distances give an accepted sweep peak.
    """
    if not isinstance(unit, ActuatorUnit):
        raise InvalidInputError(f"unit must be a slamscale.sim.actuator.ActuatorUnit, got {type(unit).__name__}")
    cfg = UnitCalibrationConfig(tuple(distances_mm), repetitions, tuple(roi_size_px), focus_measure,
                                quadratic_significance, poster_seed)
    study = _study_config(unit, cfg, noise if noise is not None else SensorNoise())
    rig = PhoneRig(0, module, Actuator.for_module(module, unit, rng), poster_texture(cfg.poster_seed),
                   make_roi(module, study), make_af_config(module, study))
    u, p, rejected = [], [], []
    for d in cfg.distances_mm:
        for rep in range(cfg.repetitions):
            m = measure_once(rig, d, rep, study, rng, af=False, sweep=True, measures=(cfg.focus_measure,))
            if math.isfinite(m.sweep_position):
                u.append(d)
                p.append(m.sweep_position)
            else:
                rejected.append(f"{d:g} mm: {m.sweep_status}")
    if rejected:
        log.info("calibration sweeps rejected: %s", "; ".join(rejected))
    if len(set(u)) < 2:
        raise CalibrationError(f"only {len(set(u))} calibration distance(s) gave an accepted sweep peak (rejected: "
                               f"{'; '.join(rejected) or 'none'}); need 2")
    fit, note = fit_ours(np.array(u), np.array(p), module.focal_length_mm, cfg.quadratic_significance)
    log.info("unit calibration: %s, rms %.3f %s over %d sweeps", note, fit.rms_position_residual,
             module.actuator.position_unit, len(u))
    return _widened_to_af_range(fit.model, module), fit


def use_position_sigma(calibration_rms: float, hysteresis_units: float, gravity_offset_units: float,
                       max_abs_pitch_deg: float, *, direction_differs: bool = True) -> float:
    """Lens-position sigma of reading a unit through its poster calibration in use (lens-position units).

    Three terms in quadrature: the calibration's residual RMS (sweep scatter about the fitted model); the actuator
    hysteresis, which the upward calibration sweeps fold into the model: a sample approached from ABOVE sits
    2 x ``hysteresis_units`` lower in commanded position for the same focus, so with ``direction_differs`` (a hunt's
    fine pass runs opposite to its coarse pass, so in use both directions occur) the term is that full 2h offset,
    taken as a bound; and the gravity sag, calibrated at pitch 0 but ``gravity_offset_units`` x sin(pitch) in use,
    bounded over the session by sin(``max_abs_pitch_deg``). h and g are the actuator model's datasheet values (the
    calibration cannot see them); both are per-session systematic offsets, so they do not average down over locks.
    """
    values = {"calibration_rms": calibration_rms, "hysteresis_units": hysteresis_units,
              "gravity_offset_units": gravity_offset_units}
    for name, value in values.items():
        if not (math.isfinite(value) and value >= 0):
            raise InvalidInputError(f"{name} must be finite and >= 0, got {value!r}")
    if not (math.isfinite(max_abs_pitch_deg) and 0 <= max_abs_pitch_deg <= 90):
        raise InvalidInputError(f"max_abs_pitch_deg must be in [0, 90], got {max_abs_pitch_deg!r}")
    hysteresis = 2.0 * hysteresis_units if direction_differs else 0.0
    gravity = gravity_offset_units * math.sin(math.radians(max_abs_pitch_deg))
    return math.sqrt(calibration_rms ** 2 + hysteresis ** 2 + gravity ** 2)
