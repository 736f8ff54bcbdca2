"""The per-phone calibration of ONE actuator unit, with the DFF study's procedure (method "ours").

The user (or the factory) holds the phone square to the A3 poster on a wall (pitch 0) at a few known distances; at
each, the phone's AF locks and then our upward focus sweep runs around the lock (:func:`measure.measure_once`, the
study's renderer and actuator); the sub-step sweep peaks are fitted with the thin-lens-actuator model, upgraded to
the quadratic spring term when it is significant on these data (:func:`methods.fit_ours`). Nothing is copied from
the study: this module only chooses a one-phone configuration of it.

:func:`calibrate_unit_with_compensation` also MEASURES the actuator's two systematic offsets that a pitch-0
upward-only calibration folds into its model: every distance is swept upward and downward (hysteresis = half the
difference of the two peaks) with the poster on a wall (pitch 0) and flat on a table with the phone looking down
(pitch -90; gravity sensitivity = the difference of the direction-averaged peaks over the difference of the sines).
The model is then fitted on the NEUTRAL positions (:class:`slamscale.actuator_compensation.ActuatorCompensation`),
so a reading in use is compensated for its own approach direction and pitch before the model reads it.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np

from slamscale.actuator_compensation import ActuatorCompensation
from slamscale.calibration import CalibrationFit, LensPositionModel
from slamscale.dff_experiment.config import DffExperimentConfig, SweepDesign
from slamscale.dff_experiment.measure import PhoneRig, make_af_config, make_roi, measure_once, prefocused_probe
from slamscale.dff_experiment.methods import fit_ours
from slamscale.errors import CalibrationError, InvalidInputError
from slamscale.focus import FOCUS_MEASURES, focus_measure
from slamscale.sim.actuator import Actuator, ActuatorUnit
from slamscale.sim.autofocus import hill_climb_autofocus
from slamscale.sim.cameras import CameraModule
from slamscale.sim.defocus import SensorNoise
from slamscale.sim.textures import poster_texture
from slamscale.sweep import FocusCurve, PeakFitConfig, find_peak

__all__ = ["UnitCalibrationConfig", "UnitCalibration", "calibrate_unit", "calibrate_unit_with_compensation",
           "use_position_sigma"]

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
    another approach direction or posture is not (see :mod:`slamscale.session_sim` for the sigma of that).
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


@dataclass(frozen=True)
class UnitCalibration:
    """Result of :func:`calibrate_unit_with_compensation`.

    model: the lens-position model of NEUTRAL positions (read a commanded position through
    ``compensation.corrected_position`` first); fit: its fit on the calibration sweeps' neutral positions
    (``fit.rms_position_residual``: the scatter left after compensation); compensation: the measured hysteresis and
    gravity sensitivity; sweeps: (distance_mm, pitch_deg, direction, commanded peak position) of every accepted
    sweep; n_rejected: sweeps whose peak was rejected.
    """

    model: LensPositionModel
    fit: CalibrationFit
    compensation: ActuatorCompensation
    sweeps: tuple[tuple[float, float, int, float], ...]
    n_rejected: int


def _directed_sweep_peak(rig: PhoneRig, study: DffExperimentConfig, distance_mm: float, pitch_deg: float,
                         direction: int, rng: np.random.Generator, measure: str) -> float:
    """One measurement at ``pitch_deg``: random pre-focus, AF lock, then a focus sweep around the lock with every
    sample approached from ``direction`` (+1: pre-positioned below and stepping up; -1: above, stepping down),
    repeated once about the sampled maximum when it is near an end. Returns the commanded peak position (nan when
    the peak fit rejects the curve)."""
    module, act, design = rig.module, rig.actuator, study.sweep
    spec = module.actuator
    lo, hi = spec.af_range
    render, measure_at = prefocused_probe(rig, distance_mm, pitch_deg, study.aim_range_mm, study.noise, rng)

    center = float(hill_climb_autofocus(measure_at, spec.af_range, rig.af_config,
                                        start_position=act.commanded_position).locked_position)
    curve = None
    for _attempt in range(2):
        start = math.floor(center - design.half_width_ticks + 0.5)
        positions = start + design.step_ticks * np.arange(design.n_samples)
        positions = positions[(positions >= lo) & (positions <= hi)]
        if direction < 0:
            positions = positions[::-1]
        approach = float(positions[0]) - direction * design.approach_ticks
        act.move_to(float(np.clip(approach, spec.position_min, spec.position_max)))
        values = []
        for p in positions:
            act.move_to(float(p))
            values.append(focus_measure(render(), None, measure))
        curve = FocusCurve.from_samples(positions, values)
        i_max = int(np.argmax(curve.focus_values))
        if design.edge_margin_samples <= i_max <= len(curve) - 1 - design.edge_margin_samples:
            break
        center = float(curve.lens_positions[i_max])
    peak = find_peak(curve, PeakFitConfig(window_half_width=design.peak_window_half_width, model=design.peak_model))
    return float(peak.peak_position) if peak.ok else math.nan


def _estimate_compensation(sweeps) -> ActuatorCompensation:
    """Least squares over all sweeps: peak = a(distance) + h * direction + g * sin(pitch) (one intercept per
    distance); standard errors from the residuals."""
    distances = sorted({s[0] for s in sweeps})
    a = np.zeros((len(sweeps), len(distances) + 2))
    b = np.empty(len(sweeps))
    for i, (d, pitch, direction, position) in enumerate(sweeps):
        a[i, distances.index(d)] = 1.0
        a[i, -2] = direction
        a[i, -1] = math.sin(math.radians(pitch))
        b[i] = position
    dof = len(sweeps) - a.shape[1]
    if np.linalg.matrix_rank(a) < a.shape[1] or dof < 1:
        raise CalibrationError("the accepted calibration sweeps cannot separate hysteresis and gravity: need both "
                               "sweep directions and two pitches at the same distances, with redundancy "
                               f"({len(sweeps)} sweeps over {len(distances)} distances)")
    x, *_ = np.linalg.lstsq(a, b, rcond=None)
    s2 = float(np.sum((b - a @ x) ** 2)) / dof
    cov = s2 * np.linalg.inv(a.T @ a)
    return ActuatorCompensation(float(x[-2]), float(x[-1]), math.sqrt(max(cov[-2, -2], 0.0)),
                                math.sqrt(max(cov[-1, -1], 0.0)))


def calibrate_unit_with_compensation(
        module: CameraModule, unit: ActuatorUnit, rng: np.random.Generator, *,
        distances_mm: tuple[float, ...] = UnitCalibrationConfig.distances_mm, repetitions: int = 1,
        pitches_deg: tuple[float, ...] = (0.0, -90.0),
        roi_size_px: tuple[int, int] = UnitCalibrationConfig.roi_size_px,
        focus_measure: str = UnitCalibrationConfig.focus_measure,
        quadratic_significance: float = UnitCalibrationConfig.quadratic_significance,
        poster_seed: int = UnitCalibrationConfig.poster_seed, noise: SensorNoise | None = None) -> UnitCalibration:
    """Calibrate ``unit`` AND measure its hysteresis and gravity sensitivity.

    At every distance and pitch in ``pitches_deg`` (default: the poster on a wall, pitch 0, and flat on a table
    under the phone, pitch -90), ``repetitions`` sweeps upward and as many downward. The compensation comes from
    all sweeps (:func:`_estimate_compensation`); the model is fitted on the sweeps' neutral positions
    (``compensation.corrected_position(peak, direction, pitch)``) and widened to the AF range. 4 x the sweeps of
    :func:`calibrate_unit` at ``repetitions=1`` with the default pitches (~5 s for the N900 defaults).
    Raises CalibrationError when the accepted sweeps cannot determine the compensation or the model.
    """
    if not isinstance(unit, ActuatorUnit):
        raise InvalidInputError(f"unit must be a slamscale.sim.actuator.ActuatorUnit, got {type(unit).__name__}")
    cfg = UnitCalibrationConfig(tuple(distances_mm), repetitions, tuple(roi_size_px), focus_measure,
                                quadratic_significance, poster_seed)
    pitches = tuple(float(p) for p in pitches_deg)
    if any(not (math.isfinite(p) and -90.0 <= p <= 90.0) for p in pitches) or \
            len({round(math.sin(math.radians(p)), 6) for p in pitches}) < 2:
        raise InvalidInputError(f"pitches_deg needs >= 2 pitches in [-90, 90] deg with different sines, got "
                                f"{pitches_deg!r}")
    study = _study_config(unit, cfg, noise if noise is not None else SensorNoise())
    rig = PhoneRig(0, module, Actuator.for_module(module, unit, rng), poster_texture(cfg.poster_seed),
                   make_roi(module, study), make_af_config(module, study))
    sweeps, rejected = [], 0
    for d in cfg.distances_mm:
        for pitch in pitches:
            for direction in (1, -1):
                for _rep in range(cfg.repetitions):
                    p = _directed_sweep_peak(rig, study, d, pitch, direction, rng, cfg.focus_measure)
                    if math.isfinite(p):
                        sweeps.append((d, pitch, direction, p))
                    else:
                        rejected += 1
    if rejected:
        log.info("%d of %d calibration sweeps rejected", rejected, rejected + len(sweeps))
    compensation = _estimate_compensation(sweeps)
    u = np.array([s[0] for s in sweeps])
    neutral = np.array([compensation.corrected_position(p, direction, pitch) for _, pitch, direction, p in sweeps])
    if np.unique(u).size < 2:
        raise CalibrationError(f"only {np.unique(u).size} calibration distance(s) gave accepted sweeps; need 2")
    fit, note = fit_ours(u, neutral, module.focal_length_mm, cfg.quadratic_significance)
    log.info("unit calibration with compensation: %s, rms %.3f after compensation (hysteresis %.2f +- %.2f, "
             "gravity %.2f +- %.2f per sin(pitch)) over %d sweeps", note, fit.rms_position_residual,
             compensation.hysteresis_units, compensation.hysteresis_sigma_units,
             compensation.gravity_units_per_sin_pitch, compensation.gravity_sigma_units, len(sweeps))
    return UnitCalibration(_widened_to_af_range(fit.model, module), fit, compensation, tuple(sweeps), rejected)
