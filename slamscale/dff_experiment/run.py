"""run_dff_experiment: the calibration session, the test session, every method, the summaries."""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass
from typing import Callable

import numpy as np

from slamscale.calibration import LensPositionModel
from slamscale.dff_experiment.config import DffExperimentConfig
from slamscale.dff_experiment.measure import Measurement, PhoneRig, make_af_config, make_roi, measure_once
from slamscale.dff_experiment.methods import read_all_methods, select_focus_measure, with_measure
from slamscale.dff_experiment.result import DffExperimentResult, breathing_table, summarise_method
from slamscale.errors import InvalidInputError, OutOfRangeError
from slamscale.sim.actuator import Actuator, ActuatorUnit, make_units
from slamscale.sim.cameras import nokia_n900
from slamscale.sim.textures import poster_texture

logger = logging.getLogger(__name__)

__all__ = ["run_dff_experiment"]

Progress = Callable[[str, int, int], None]
# runs a function over items, results in input order (e.g. a slamscale.batch.task_map on Dask)
TaskMap = Callable[..., list]


@dataclass(frozen=True)
class _PhoneSession:
    """One phone's share of a session: its actuator unit, its own random stream, the poster, and per stage the
    measurements it takes in order, as (index in the stage's plan, distance_mm, repetition), with the stage's
    sweep flag and focus measures. A phone's measurements depend on each other (its lens moves on from where the
    last one left it), the phones' do not: a session is one task per phone."""

    config: DffExperimentConfig
    phone: int
    unit: ActuatorUnit
    seed: np.random.SeedSequence
    poster_seed: int
    stages: tuple[tuple[tuple[tuple[int, float, int], ...], bool, tuple[str, ...]], ...]

    @property
    def n_measurements(self) -> int:
        return sum(len(plan) for plan, _, _ in self.stages)


def _run_phone(job: _PhoneSession, tick: Callable[[], None] | None = None) -> list[list[tuple[int, Measurement]]]:
    """Per stage, [(plan index, measurement)] of ``job``'s phone; ``tick()`` after each measurement."""
    config, module = job.config, nokia_n900()
    rng = np.random.default_rng(job.seed)
    rig = PhoneRig(job.phone, module, Actuator.for_module(module, job.unit, rng), poster_texture(job.poster_seed),
                   make_roi(module, config), make_af_config(module, config))
    out = []
    for plan, sweep, measures in job.stages:
        stage = []
        for i, u, rep in plan:
            stage.append((i, measure_once(rig, u, rep, config, rng, sweep=sweep, measures=measures)))
            if tick is not None:
                tick()
        out.append(stage)
    return out


def _session(name: str, config: DffExperimentConfig, units, seed: np.random.SeedSequence, poster_seed: int,
             stages: list[tuple[list[tuple[float, int, int]], bool, tuple[str, ...]]], progress: Progress | None,
             map_tasks: TaskMap | None) -> list[list[Measurement]]:
    """Every stage's measurements in its plan's order. ``stages``: (plan of (distance_mm, phone, repetition),
    sweep, measures); one task per phone (its random stream spawned from ``seed``), in this process when
    ``map_tasks`` is None (progress after each measurement) or through ``map_tasks`` (progress after each phone)."""
    jobs = [_PhoneSession(config, ph, unit, phone_seed, poster_seed,
                          tuple((tuple((i, u, r) for i, (u, p, r) in enumerate(plan) if p == ph), sweep, measures)
                                for plan, sweep, measures in stages))
            for ph, (unit, phone_seed) in enumerate(zip(units, seed.spawn(len(units))))]
    total = sum(job.n_measurements for job in jobs)
    if map_tasks is None:
        done = [0]

        def tick() -> None:
            done[0] += 1
            if progress is not None:
                progress(name, done[0], total)

        per_phone = [_run_phone(job, tick) for job in jobs]
    else:
        per_phone = map_tasks(_run_phone, jobs, progress=None if progress is None else
                              lambda d, t: progress(name, total * d // t, total))
    return [[m for _, m in sorted((pair for phone in per_phone for pair in phone[k]), key=lambda p: p[0])]
            for k in range(len(stages))]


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


def run_dff_experiment(config: DffExperimentConfig, *, progress: Progress | None = None,
                       map_tasks: TaskMap | None = None) -> DffExperimentResult:
    """Simulate the paper's N900 study (calibration session, then test session) and compare every method.

    Each session runs one task per phone (a phone's measurements follow each other, the phones' are independent,
    each with its own random stream): in this process, or through ``map_tasks(fn, items, progress=None) -> list``
    (e.g. ``slamscale.batch.task_map("dask", workers=2)``) with identical results. ``progress(stage, done, total)``
    counts measurements in the stages "calibration" and "test" (after each phone when run through ``map_tasks``).
    """
    if not isinstance(config, DffExperimentConfig):
        raise InvalidInputError(f"config must be a DffExperimentConfig, got {type(config).__name__}")
    t0 = time.perf_counter()
    module = nokia_n900()
    units = make_units(module.actuator, config.n_phones, np.random.default_rng(config.unit_seed), config.imperfections)
    cal_seed, test_seed = np.random.SeedSequence(config.seed).spawn(2)
    cal = _calibration_session(config, units, cal_seed, progress, map_tasks)
    t_cal = time.perf_counter() - t0
    n = config.n_phones
    plan_test = [(u, ph, r) for u in config.distances_mm for ph in range(n) for r in range(config.repetitions)]
    (test,) = _session("test", config, units, test_seed, config.poster_seed, [(plan_test, True, (cal.measure,))],
                       progress, map_tasks)
    t_test = time.perf_counter() - t0 - t_cal

    readouts = read_all_methods(config, module.focal_length_mm, cal.af, cal.reference, cal.sweep, test)
    u = np.array([m.distance_mm for m in test])
    phones = np.array([m.phone for m in test])
    methods = tuple(summarise_method(r, u, phones, n, config.ranges_mm, module.lens, module.sensor) for r in readouts)
    dists = sorted(set(config.distances_mm))
    counts = _counts(cal, test)
    total = time.perf_counter() - t0
    frames = counts["frames_calibration"] + counts["frames_test_af"] + counts["frames_test_sweep"]
    timing = {"total": round(total, 2), "calibration_session": round(t_cal, 2), "test_session": round(t_test, 2),
              "ms_per_frame": round(1e3 * (t_cal + t_test) / max(frames, 1), 3)}
    logger.info("DFF experiment: %d test measurements, %d frames, %.1f s", len(test), frames, total)
    return DffExperimentResult(config, module.focal_length_mm, u, phones, methods,
                               _lens_curves(test, readouts, n, dists), breathing_table(dists, module.lens), counts,
                               timing)


@dataclass(frozen=True)
class _Calibration:
    """The calibration session: AF locks at the calibration distances and at the one-step reference, the sweeps,
    and the focus measure chosen on them (with the statistics it was chosen by)."""

    af: list[Measurement]
    reference: list[Measurement]
    sweep: list[Measurement]
    measure: str
    measure_stats: dict


def _calibration_session(config: DffExperimentConfig, units, seed: np.random.SeedSequence,
                         progress: Progress | None, map_tasks: TaskMap | None) -> _Calibration:
    n = config.n_phones
    plan_af = [(u, ph, r) for u in config.af_calibration_distances_mm for ph in range(n)
               for r in range(config.af_calibration_repetitions)]
    plan_ref = [(config.one_step_reference_mm, ph, 0) for ph in range(n)]
    plan_sw = [(u, ph, r) for u in config.sweep_calibration_distances_mm for ph in range(n)
               for r in range(config.sweep_calibration_repetitions)]
    cal_af, cal_ref, cal_sweep = _session(
        "calibration", config, units, seed, config.calibration_poster_seed,
        [(plan_af, False, ()), (plan_ref, False, ()), (plan_sw, True, config.sweep.calibration_measures)],
        progress, map_tasks)
    if config.sweep.focus_measure != "auto":
        return _Calibration(cal_af, cal_ref, cal_sweep, config.sweep.focus_measure, {})
    chosen, measure_stats = select_focus_measure(cal_sweep)
    logger.info("focus measure chosen on the calibration sweeps: %s", chosen)
    return _Calibration(cal_af, cal_ref, with_measure(cal_sweep, chosen), chosen, measure_stats)


def _lens_curves(test: list[Measurement], readouts, n_phones: int, dists: list[float]) -> dict:
    """Mean lens positions per phone and distance, and each method's model over a distance grid (paper Fig. 2)."""
    grid = np.geomspace(min(dists), max(dists), 60)
    by_key = {r.key: r for r in readouts}
    return {
        "distances_mm": dists,
        "af_lock_mean_position_per_phone": _phone_means(test, "af_position", n_phones, dists),
        "sweep_peak_mean_position_per_phone": _phone_means(test, "sweep_position", n_phones, dists),
        "grid_mm": [round(float(g), 4) for g in grid],
        "mode1_position_per_phone": [_curve(m, grid) for m in by_key["paper_mode1"].models],
        "mode2_position": _curve(by_key["paper_mode2"].models[0], grid),
        "ours_position_per_phone": [_curve(m, grid) for m in by_key["ours"].models],
    }


def _counts(cal: _Calibration, test: list[Measurement]) -> dict:
    """What the study measured (frames, failures, statuses) and its diagnostics against the truth."""
    sw_err = np.array([m.sweep_position - m.truth_up_position for m in test])
    af_err = np.array([m.af_position - m.truth_up_position for m in test])
    calibration = cal.af + cal.reference + cal.sweep
    return {
        "test_measurements": len(test),
        "calibration_af_locks": len(cal.af) + len(cal.reference),
        "calibration_sweeps": len(cal.sweep),
        "frames_calibration": int(sum(m.af_frames + m.sweep_frames for m in calibration)),
        "frames_test_af": int(sum(m.af_frames for m in test)),
        "frames_test_sweep": int(sum(m.sweep_frames for m in test)),
        "focus_measure": {"chosen": cal.measure, "rule": "fewest rejected calibration sweeps, then the largest "
                          "5th-percentile curve contrast, on the calibration sweeps only",
                          "calibration_statistics": cal.measure_stats},
        "test_af_failures": int(sum(not m.af_ok for m in test)),
        "test_sweep_status": dict(Counter(m.sweep_status for m in test)),
        "calibration_sweep_status": dict(Counter(m.sweep_status for m in cal.sweep)),
        "diagnostic_sweep_position_error_ticks": {
            "description": "sweep peak - the exact-focus commanded position (upward approach, this pitch); "
                           "truth no method sees",
            "mean": round(float(np.nanmean(sw_err)), 4), "std": round(float(np.nanstd(sw_err)), 4),
            "max_abs": round(float(np.nanmax(np.abs(sw_err))), 4)},
        "diagnostic_af_lock_position_error_ticks": {
            "mean": round(float(np.nanmean(af_err)), 4), "std": round(float(np.nanstd(af_err)), 4),
            "max_abs": round(float(np.nanmax(np.abs(af_err))), 4)},
    }
