"""The compared methods: each fits its calibration on the CALIBRATION session only, then reads the test session.

- ``paper_mode1``: per phone, AF-lock focusings at 70 and 250 mm -> two-point thin lens, nominal f (eq. 3).
- ``paper_mode2``: hyperbola m = a/u + b fitted on the pooled AF-lock calibration data of all phones up to 400 mm.
- ``paper_mode2_one_step``: pooled normalised fit dm = m_ref - m = a/u + c; each phone's user reference is ONE
  extra AF lock at 70 mm.
- ``fcam_published_map``: no calibration, the published FCam N900 dioptre map (a lower bound on effort).
- ``ours``: our sweep peak through a per-phone thin-lens-actuator model (gain + offset, plus the quadratic spring
  term when it is significant on the calibration data) fitted to calibration sweeps at several distances; sigma =
  peak-fit sigma (+) calibration residual RMS.
- ``ours_2pt``: our sweep peak through a per-phone two-parameter thin-lens-actuator model fitted to calibration
  sweeps at the paper's two mode-1 distances only (same calibration effort as mode 1).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from slamscale.calibration import (
    HyperbolicOneStepModel,
    LensPositionModel,
    LinearDioptreModel,
    fit_calibration,
    per_unit_reference_positions,
)
from slamscale.dff import observation_from_position
from slamscale.dff_experiment.config import DffExperimentConfig
from slamscale.dff_experiment.measure import Measurement
from slamscale.errors import InvalidInputError

__all__ = ["MethodReadout", "METHOD_LABELS", "read_all_methods", "select_focus_measure", "with_measure"]

METHOD_LABELS: dict[str, str] = {
    "paper_mode1": "paper mode 1 (2-point thin lens, AF lock)",
    "paper_mode2": "paper mode 2 (pooled hyperbola, AF lock)",
    "paper_mode2_one_step": "paper mode 2 + one-step (AF lock)",
    "fcam_published_map": "published FCam map (AF lock, no calibration)",
    "ours": "ours (sweep peak, per-phone thin-lens actuator)",
    "ours_2pt": "ours, 2-point calibration (sweep peak)",
}

_NEAR_MM, _FAR_MM = 60.0, 5000.0  # the widened validity range of every fitted model (reads up to 500 mm)


@dataclass(frozen=True)
class MethodReadout:
    """One method on the test session: distance (and sigma) per test measurement, NaN when rejected.

    distances_mm, sigmas_mm: (N,) float64 in the order of the test measurements; sigmas_mm is all NaN for the
    methods that state no uncertainty. models: per phone (or one pooled) model dicts. calibration: what data it used.
    """

    key: str
    label: str
    calibration: str
    distances_mm: np.ndarray
    sigmas_mm: np.ndarray
    models: tuple[dict, ...]
    notes: tuple[str, ...] = ()


def select_focus_measure(cal_sweeps: list[Measurement]) -> tuple[str, dict]:
    """The focus measure for the test session, chosen on the calibration sweeps only: fewest rejected sweeps, then
    the largest 5th-percentile curve contrast (max/median - 1). Returns (name, per-measure statistics)."""
    names = list(cal_sweeps[0].sweep_by_measure or {})
    if not names:
        raise InvalidInputError("the calibration sweeps carry no per-measure results to choose from")
    stats = {}
    for name in names:
        rows = [m.sweep_by_measure[name] for m in cal_sweeps]
        contrast = np.array([r[3] for r in rows], float)
        stats[name] = {"rejected": int(sum(r[2] != "ok" for r in rows)),
                       "contrast_p5": round(float(np.percentile(contrast, 5)), 5),
                       "contrast_median": round(float(np.median(contrast)), 5)}
    best = min(names, key=lambda k: (stats[k]["rejected"], -stats[k]["contrast_p5"]))
    return best, stats


def with_measure(ms: list[Measurement], name: str) -> list[Measurement]:
    """The measurements with their main sweep fields taken from focus measure ``name``."""
    out = []
    for m in ms:
        pos, sig, status, _ = m.sweep_by_measure[name]
        out.append(dataclasses.replace(m, sweep_position=pos, sweep_sigma=sig, sweep_status=status))
    return out


def _arrays(ms: list[Measurement], field: str) -> np.ndarray:
    return np.array([getattr(m, field) for m in ms], dtype=float)


def _widened(model: LensPositionModel) -> LensPositionModel:
    """The model with its validity range widened to 60..5000 mm (the fits default to the sampled range)."""
    if isinstance(model, HyperbolicOneStepModel):
        offsets = [model.a / u + model.c for u in (_NEAR_MM, _FAR_MM)]
        return dataclasses.replace(model, offset_range=(min(offsets), max(offsets)))
    ends = [model._position_from_inverse_distance(1.0 / u) for u in (_NEAR_MM, _FAR_MM)]
    return dataclasses.replace(model, position_range=(min(ends), max(ends)))


def _read(models_per_phone: list[LensPositionModel], phones: np.ndarray, positions: np.ndarray,
          position_sigmas: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    d = np.full(len(positions), math.nan)
    s = np.full(len(positions), math.nan)
    for i, (ph, p) in enumerate(zip(phones, positions)):
        if not math.isfinite(p):
            continue
        sig = 0.0 if position_sigmas is None else float(position_sigmas[i])
        obs = observation_from_position(float(p), sig, models_per_phone[int(ph)])
        if obs.ok:
            d[i] = obs.distance_mm
            s[i] = obs.sigma_mm if position_sigmas is not None else math.nan
    return d, s


def _ok(u: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.isfinite(p) & np.isfinite(u)


def fit_ours(u: np.ndarray, p: np.ndarray, f_mm: float, significance: float):
    """Per-phone sweep calibration: two-parameter thin-lens actuator, upgraded to the quadratic spring model when
    |q| / sigma_q >= ``significance`` on these calibration data (needs >= 4 distances). Returns (fit, note)."""
    fit2 = fit_calibration("thin-lens-actuator", u, p, focal_length_mm=f_mm)
    if np.unique(u).size < 4:
        return fit2, "2-parameter (fewer than 4 calibration distances)"
    fit3 = fit_calibration("thin-lens-actuator", u, p, focal_length_mm=f_mm, quadratic=True)
    q = fit3.model.quadratic_mm_per_position2
    sq = fit3.parameter_sigmas.get("quadratic_mm_per_position2", math.nan)
    if math.isfinite(sq) and sq > 0 and abs(q) / sq >= significance:
        return fit3, f"quadratic (|q|/sigma_q = {abs(q) / sq:.1f})"
    return fit2, f"2-parameter (quadratic not significant: |q|/sigma_q = {abs(q) / max(sq, 1e-300):.1f})"


def read_all_methods(config: DffExperimentConfig, f_mm: float, cal_af: list[Measurement],
                     cal_ref: list[Measurement], cal_sweep: list[Measurement],
                     test: list[Measurement]) -> tuple[MethodReadout, ...]:
    """Fit every method on the calibration measurements and read the test measurements through it."""
    n = config.n_phones
    t_ph, t_af = _arrays(test, "phone").astype(int), _arrays(test, "af_position")
    t_sw, t_sws = _arrays(test, "sweep_position"), _arrays(test, "sweep_sigma")
    a_ph, a_u, a_p = _arrays(cal_af, "phone").astype(int), _arrays(cal_af, "distance_mm"), _arrays(cal_af, "af_position")
    s_ph, s_u, s_p = (_arrays(cal_sweep, "phone").astype(int), _arrays(cal_sweep, "distance_mm"),
                      _arrays(cal_sweep, "sweep_position"))
    near, far = config.mode1_distances_mm
    out = []

    # mode 1: per phone, two AF-lock focusings (median of the calibration repetitions at each distance)
    m1 = []
    for ph in range(n):
        sel = (a_ph == ph) & _ok(a_u, a_p) & np.isin(a_u, (near, far))
        m1.append(_widened(fit_calibration("two-point", a_u[sel], a_p[sel], focal_length_mm=f_mm,
                                           near_distance_mm=near, far_distance_mm=far).model))
    d, s = _read(m1, t_ph, t_af)
    out.append(MethodReadout("paper_mode1", METHOD_LABELS["paper_mode1"],
                             f"per phone: AF locks at {near:g} and {far:g} mm (median of "
                             f"{config.af_calibration_repetitions} each), nominal f = {f_mm} mm",
                             d, s, tuple(m.to_dict() for m in m1)))

    # mode 2: pooled hyperbola up to the fit limit
    sel = _ok(a_u, a_p) & (a_u <= config.af_calibration_max_distance_mm)
    m2 = _widened(fit_calibration("hyperbolic", a_u[sel], a_p[sel]).model)
    d, s = _read([m2] * n, t_ph, t_af)
    out.append(MethodReadout("paper_mode2", METHOD_LABELS["paper_mode2"],
                             f"pooled AF locks of all {n} phones at {np.unique(a_u[sel]).size} distances "
                             f"<= {config.af_calibration_max_distance_mm:g} mm, {config.af_calibration_repetitions} "
                             "each", d, s, (m2.to_dict(),)))

    # mode 2 + one-step: pooled normalised fit, then each phone's single user AF lock at the reference distance
    ref_d = config.one_step_reference_mm
    refs = per_unit_reference_positions(a_u[sel], a_p[sel], a_ph[sel], reference_distance_mm=ref_d)
    pooled = _widened(fit_calibration("hyperbolic-one-step", a_u[sel], a_p[sel], reference_positions=refs,
                                      reference_distance_mm=ref_d).model)
    user = {m.phone: m.af_position for m in cal_ref if math.isfinite(m.af_position)}
    m3 = [pooled.with_user_reference(user[ph]) for ph in range(n)]
    d, s = _read(m3, t_ph, t_af)
    out.append(MethodReadout("paper_mode2_one_step", METHOD_LABELS["paper_mode2_one_step"],
                             f"pooled normalised fit on the mode-2 data (each phone normalised by its mean AF lock "
                             f"at {ref_d:g} mm); in use each phone's user reference = ONE separate AF lock at "
                             f"{ref_d:g} mm", d, s, tuple(m.to_dict() for m in m3)))

    pub = _widened(LinearDioptreModel.fcam_n900())
    d, s = _read([pub] * n, t_ph, t_af)
    out.append(MethodReadout("fcam_published_map", METHOD_LABELS["fcam_published_map"],
                             "none: FCam src/N900/Lens.cpp dioptres = 0.0315 (ticks - 227)", d, s, (pub.to_dict(),)))

    # ours: per-phone sweep calibration at several distances; and at the paper's two distances only
    for key, dists in (("ours", config.sweep_calibration_distances_mm), ("ours_2pt", (near, far))):
        models, rms, notes = [], [], []
        for ph in range(n):
            sel = (s_ph == ph) & _ok(s_u, s_p) & np.isin(s_u, dists)
            if key == "ours":
                fit, note = fit_ours(s_u[sel], s_p[sel], f_mm, config.quadratic_significance)
            else:
                fit, note = fit_calibration("thin-lens-actuator", s_u[sel], s_p[sel], focal_length_mm=f_mm), \
                    "2-parameter"
            models.append(_widened(fit.model))
            rms.append(fit.rms_position_residual)
            notes.append(f"phone {ph}: {note}, calibration rms {fit.rms_position_residual:.3f} ticks")
        extra = np.array([rms[ph] for ph in t_ph])
        d, s = _read(models, t_ph, t_sw, np.hypot(np.nan_to_num(t_sws), extra))
        dist_txt = ", ".join(f"{x:g}" for x in dists)
        out.append(MethodReadout(key, METHOD_LABELS[key],
                                 f"per phone: upward focus sweeps at {dist_txt} mm ({config.sweep_calibration_repetitions} "
                                 "each), thin-lens-actuator fit" + (" (quadratic term when significant)"
                                                                    if key == "ours" else ""),
                                 d, s, tuple(m.to_dict() for m in models), tuple(notes)))
    return tuple(out)
