"""The simulated N900 study (slamscale.dff_experiment): exact on an ideal, noise-free rig; structure and sanity of
the quick preset; the calibration session is independent of the test session; bad configs are refused."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from slamscale.dff_experiment import AfLockDesign, DffExperimentConfig, METHOD_LABELS, run_dff_experiment
from slamscale.dff_experiment.config import SweepDesign
from slamscale.errors import InvalidInputError
from slamscale.sim.actuator import ActuatorImperfections
from slamscale.sim.defocus import SensorNoise


def _ideal_config() -> DffExperimentConfig:
    return DffExperimentConfig(
        n_phones=2, distances_mm=(70.0, 150.0, 300.0), repetitions=1, pitch_range_deg=0.0,
        imperfections=ActuatorImperfections.ideal(), noise=SensorNoise(enabled=False),
        af=AfLockDesign(coarse_dioptres=0.5, fine_dioptres=0.1, final_pick="quadratic"),
        af_calibration_repetitions=1, sweep_calibration_distances_mm=(70.0, 150.0, 250.0, 400.0),
        sweep_calibration_repetitions=1, roi_size_px=(256, 192))


def _tiny_config(**kw) -> DffExperimentConfig:
    base = dict(n_phones=1, distances_mm=(100.0,), repetitions=1, af_calibration_repetitions=1,
                sweep_calibration_distances_mm=(70.0, 250.0), sweep_calibration_repetitions=1,
                roi_size_px=(256, 192))
    base.update(kw)
    return DffExperimentConfig(**base)


@pytest.fixture(scope="module")
def ideal_result():
    return run_dff_experiment(_ideal_config())


@pytest.fixture(scope="module")
def quick_result():
    return run_dff_experiment(DffExperimentConfig.quick())


def _max_abs(result, key) -> float:
    return float(np.nanmax(np.abs(result.method(key).relative_errors)))


def test_ideal_rig_every_calibrated_method_is_near_exact(ideal_result):
    # ideal actuator, no noise: the sweep methods read the exact thin lens; the AF-lock ones are limited by the
    # AF's parabolic pick (mode 1) and by the hyperbola not being the exact thin lens (mode 2)
    assert _max_abs(ideal_result, "ours") < 0.003
    assert _max_abs(ideal_result, "ours_2pt") < 0.003
    assert _max_abs(ideal_result, "paper_mode1") < 0.015
    assert _max_abs(ideal_result, "paper_mode2") < 0.02
    assert _max_abs(ideal_result, "paper_mode2_one_step") < 0.02
    assert not np.isnan(ideal_result.method("ours").relative_errors).any()


def test_ideal_rig_published_map_reads_u_minus_f(ideal_result):
    # the first-order dioptre map reads 1000/D = u - f: relative error -f/u (7.4 % at 70 mm), not a tuning artefact
    rel = ideal_result.method("fcam_published_map").relative_errors
    u = ideal_result.test_distances_mm
    np.testing.assert_allclose(rel, -ideal_result.focal_length_mm / u, atol=0.01)


def test_ideal_rig_sigma_and_scale_unit(ideal_result):
    ours = ideal_result.method("ours").summary
    assert ours["sigma_honesty"]["n"] == len(ideal_result.test_distances_mm)
    rng = ours["ranges"]["70-300mm"]
    # breathing-corrected eq. (2) is as good as the distance; the infinity-fov one is off by f/(u-f) (8 % at 70)
    assert rng["scale_unit_breathing_corrected"]["max_abs_rel_error_pct"] < 0.5
    assert rng["scale_unit_paper_infinity_fov"]["max_abs_rel_error_pct"] == pytest.approx(100 * 5.2 / 64.8, abs=0.5)


def test_quick_preset_structure_and_sanity(quick_result):
    r = quick_result
    assert {m.key for m in r.methods} == set(METHOD_LABELS)
    n = len(r.test_distances_mm)
    assert n == 2 * 5 * 3 and r.counts["test_measurements"] == n
    for m in r.methods:
        assert m.relative_errors.shape == (n,)
        assert m.calibration  # every method says what calibration data it used
        assert set(m.summary["ranges"]) == {"70-300mm", "300-500mm"}
    d = r.to_dict()
    json.dumps(d)  # JSON-ready
    assert set(d["methods"]) == set(METHOD_LABELS)
    table = r.table()
    for m in r.methods:
        assert m.label in table
    # realistic defaults: the AF-lock methods are not perfect, our sweep is well under a percent in the median
    assert r.method("paper_mode2").summary["ranges"]["70-300mm"]["max_abs_rel_error_pct"] > 2.0
    assert r.method("ours").summary["ranges"]["70-300mm"]["median_abs_rel_error_pct"] < 1.0
    curves = r.lens_curves
    assert len(curves["af_lock_mean_position_per_phone"]) == 2
    assert len(curves["mode2_position"]) == len(curves["grid_mm"])


def test_calibration_is_independent_of_the_test_session():
    # more test repetitions (different test draws) must leave every fitted calibration unchanged
    a = run_dff_experiment(_tiny_config(repetitions=1))
    b = run_dff_experiment(_tiny_config(repetitions=2))
    for ma, mb in zip(a.methods, b.methods):
        assert ma.models == mb.models, ma.key
    assert len(b.test_distances_mm) == 2 * len(a.test_distances_mm)


@pytest.mark.parametrize("kwargs", [dict(n_phones=0), dict(repetitions=0), dict(distances_mm=()),
                                    dict(distances_mm=(10.0,)), dict(pitch_range_deg=90.0),
                                    dict(mode1_distances_mm=(70.0, 300.0))])
def test_bad_config_is_refused(kwargs):
    with pytest.raises(InvalidInputError):
        dataclasses.replace(DffExperimentConfig.quick(), **kwargs)


def test_bad_sweep_design_and_config_type():
    with pytest.raises(InvalidInputError, match="step_ticks"):
        SweepDesign(step_ticks=0.0)
    with pytest.raises(InvalidInputError, match="focus measure"):
        SweepDesign(focus_measure="sharpness")
    with pytest.raises(InvalidInputError, match="DffExperimentConfig"):
        run_dff_experiment({"n_phones": 4})
    assert math.isclose(SweepDesign().n_samples, 17)


def test_phones_on_dask_workers_give_the_serial_result(dask_client):
    from slamscale.batch import task_map

    config = _tiny_config(n_phones=2)
    serial = run_dff_experiment(config)
    stages = []
    with task_map("dask", scheduler=dask_client.scheduler.address) as map_tasks:
        parallel = run_dff_experiment(config, map_tasks=map_tasks, progress=lambda *a: stages.append(a))
    strip = lambda d: {k: v for k, v in d.items() if k != "timing_s"}  # noqa: E731
    assert json.dumps(strip(parallel.to_dict()), sort_keys=True) == json.dumps(strip(serial.to_dict()), sort_keys=True)
    assert [s[0] for s in stages] == ["calibration", "calibration", "test", "test"] and stages[-1][1] == stages[-1][2]
