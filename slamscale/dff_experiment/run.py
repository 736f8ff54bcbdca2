"""run_dff_experiment: the calibration session, the test session, every method, the summaries."""

from __future__ import annotations

import logging
import time
from collections import Counter
from typing import Callable

import numpy as np

from slamscale.calibration import LensPositionModel
from slamscale.dff_experiment.config import DffExperimentConfig
from slamscale.dff_experiment.measure import Measurement, PhoneRig, make_af_config, make_roi, measure_once
from slamscale.dff_experiment.methods import read_all_methods, select_focus_measure, with_measure
from slamscale.dff_experiment.result import DffExperimentResult, breathing_table, summarise_method
from slamscale.errors import InvalidInputError, OutOfRangeError
from slamscale.sim.actuator import Actuator, make_units
from slamscale.sim.cameras import nokia_n900
from slamscale.sim.textures import poster_texture

logger = logging.getLogger(__name__)

__all__ = ["run_dff_experiment"]

Progress = Callable[[str, int, int], None]


def _session(rigs: list[PhoneRig], plan: list[tuple[float, int, int]], config: DffExperimentConfig,
             rng: np.random.Generator, name: str, progress: Progress | None, *, sweep: bool,
             measures: tuple[str, ...] = ()) -> list[Measurement]:
    """``plan``: (distance_mm, phone, repetition) in the order they are taken."""
    out = []
    for i, (u, ph, rep) in enumerate(plan):
        out.append(measure_once(rigs[ph], u, rep, config, rng, sweep=sweep, measures=measures))
        if progress is not None:
            progress(name, i + 1, len(plan))
    return out


def _curve(model_dict: dict, grid: np.ndarray) -> list[float | None]:
    model = LensPositionModel.from_dict(model_dict)
    vals = []
    for u in grid:
        try:
            vals.append(round(model.lens_position(float(u)), 4))
        except OutOfRangeError:
            vals.append(None)
    return vals


def _phone_means(ms: list[Measurement], field: str, n: int, distances) -> list[list[float | None]]:
    rows = []
    for ph in range(n):
        row = []
        for u in distances:
            x = np.array([getattr(m, field) for m in ms if m.phone == ph and m.distance_mm == u], float)
            x = x[np.isfinite(x)]
            row.append(round(float(x.mean()), 4) if x.size else None)
        rows.append(row)
    return rows


def run_dff_experiment(config: DffExperimentConfig, *, progress: Progress | None = None) -> DffExperimentResult:
    """Simulate the paper's N900 study (calibration session, then test session) and compare every method.

    ``progress(stage, done, total)`` is called after each measurement (stages "calibration AF", "calibration
    reference", "calibration sweeps", "test").
    """
    if not isinstance(config, DffExperimentConfig):
        raise InvalidInputError(f"config must be a DffExperimentConfig, got {type(config).__name__}")
    t0 = time.perf_counter()
    module = nokia_n900()
    f_mm = module.focal_length_mm
    units = make_units(module.actuator, config.n_phones, np.random.default_rng(config.unit_seed), config.imperfections)
    cal_rng, test_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(config.seed).spawn(2))
    roi, af_cfg = make_roi(module, config), make_af_config(module, config)

    def rigs(rng, seed):
        tex = poster_texture(seed)
        return [PhoneRig(i, module, Actuator.for_module(module, unit, rng), tex, roi, af_cfg)
                for i, unit in enumerate(units)]

    n, reps = config.n_phones, config.repetitions
    cal_rigs = rigs(cal_rng, config.calibration_poster_seed)
    plan_af = [(u, ph, r) for u in config.af_calibration_distances_mm for ph in range(n)
               for r in range(config.af_calibration_repetitions)]
    cal_af = _session(cal_rigs, plan_af, config, cal_rng, "calibration AF", progress, sweep=False)
    cal_ref = _session(cal_rigs, [(config.one_step_reference_mm, ph, 0) for ph in range(n)], config, cal_rng,
                       "calibration reference", progress, sweep=False)
    plan_sw = [(u, ph, r) for u in config.sweep_calibration_distances_mm for ph in range(n)
               for r in range(config.sweep_calibration_repetitions)]
    cal_measures = config.sweep.calibration_measures
    cal_sweep = _session(cal_rigs, plan_sw, config, cal_rng, "calibration sweeps", progress, sweep=True,
                         measures=cal_measures)
    if config.sweep.focus_measure == "auto":
        chosen, measure_stats = select_focus_measure(cal_sweep)
        cal_sweep = with_measure(cal_sweep, chosen)
        logger.info("focus measure chosen on the calibration sweeps: %s", chosen)
    else:
        chosen, measure_stats = config.sweep.focus_measure, {}
    t_cal = time.perf_counter() - t0

    test_rigs = rigs(test_rng, config.poster_seed)
    plan_test = [(u, ph, r) for u in config.distances_mm for ph in range(n) for r in range(reps)]
    test = _session(test_rigs, plan_test, config, test_rng, "test", progress, sweep=True, measures=(chosen,))
    t_test = time.perf_counter() - t0 - t_cal

    readouts = read_all_methods(config, f_mm, cal_af, cal_ref, cal_sweep, test)
    u = np.array([m.distance_mm for m in test])
    phones = np.array([m.phone for m in test])
    methods = tuple(summarise_method(r, u, phones, n, config.ranges_mm, module.lens, module.sensor) for r in readouts)

    dists = sorted(set(config.distances_mm))
    grid = np.geomspace(min(dists), max(dists), 60)
    by_key = {r.key: r for r in readouts}
    lens_curves = {
        "distances_mm": dists,
        "af_lock_mean_position_per_phone": _phone_means(test, "af_position", n, dists),
        "sweep_peak_mean_position_per_phone": _phone_means(test, "sweep_position", n, dists),
        "grid_mm": [round(float(g), 4) for g in grid],
        "mode1_position_per_phone": [_curve(m, grid) for m in by_key["paper_mode1"].models],
        "mode2_position": _curve(by_key["paper_mode2"].models[0], grid),
        "ours_position_per_phone": [_curve(m, grid) for m in by_key["ours"].models],
    }
    sw_err = np.array([m.sweep_position - m.truth_up_position for m in test])
    af_err = np.array([m.af_position - m.truth_up_position for m in test])
    counts = {
        "test_measurements": len(test),
        "calibration_af_locks": len(cal_af) + len(cal_ref),
        "calibration_sweeps": len(cal_sweep),
        "frames_calibration": int(sum(m.af_frames + m.sweep_frames for m in cal_af + cal_ref + cal_sweep)),
        "frames_test_af": int(sum(m.af_frames for m in test)),
        "frames_test_sweep": int(sum(m.sweep_frames for m in test)),
        "focus_measure": {"chosen": chosen, "rule": "fewest rejected calibration sweeps, then the largest "
                          "5th-percentile curve contrast, on the calibration sweeps only",
                          "calibration_statistics": measure_stats},
        "test_af_failures": int(sum(not m.af_ok for m in test)),
        "test_sweep_status": dict(Counter(m.sweep_status for m in test)),
        "calibration_sweep_status": dict(Counter(m.sweep_status for m in cal_sweep)),
        "diagnostic_sweep_position_error_ticks": {
            "description": "sweep peak - the exact-focus commanded position (upward approach, this pitch); "
                           "truth no method sees",
            "mean": round(float(np.nanmean(sw_err)), 4), "std": round(float(np.nanstd(sw_err)), 4),
            "max_abs": round(float(np.nanmax(np.abs(sw_err))), 4)},
        "diagnostic_af_lock_position_error_ticks": {
            "mean": round(float(np.nanmean(af_err)), 4), "std": round(float(np.nanstd(af_err)), 4),
            "max_abs": round(float(np.nanmax(np.abs(af_err))), 4)},
    }
    total = time.perf_counter() - t0
    frames = counts["frames_calibration"] + counts["frames_test_af"] + counts["frames_test_sweep"]
    timing = {"total": round(total, 2), "calibration_session": round(t_cal, 2), "test_session": round(t_test, 2),
              "ms_per_frame": round(1e3 * (t_cal + t_test) / max(frames, 1), 3)}
    logger.info("DFF experiment: %d test measurements, %d frames, %.1f s", len(test), frames, total)
    return DffExperimentResult(config, f_mm, u, phones, methods, lens_curves, breathing_table(dists, module.lens),
                               counts, timing)
