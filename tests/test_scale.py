"""Tests for slamscale.scale: closed-form metric scale from DFF observations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slamscale.errors import InvalidInputError
from slamscale.scale import ScaleConfig, ScaleObservation, ScaleStatus, estimate_scale, metres_from_mm

TRUE_SCALE = 0.37  # metres per map unit


def _obs(rng, obs_id, distance_m=0.25, n=12, depth_noise=0.0, dff_sigma_m=0.005, dff_error_m=0.0):
    depths_m = distance_m * (1 + depth_noise * rng.standard_normal(n))
    return ScaleObservation(obs_id, tuple(range(100 * obs_id, 100 * obs_id + n)), tuple(depths_m / TRUE_SCALE),
                            distance_m + dff_error_m, dff_sigma_m)


def test_noise_free_single_observation_is_exact(rng):
    est = estimate_scale([_obs(rng, 1)])
    assert est.status is ScaleStatus.OK
    assert est.scale == pytest.approx(TRUE_SCALE, rel=1e-12)
    assert est.relative_sigma == pytest.approx(0.005 / 0.25)  # identical depths: only the DFF sigma remains
    assert est.sigma == pytest.approx(est.scale * est.relative_sigma)
    assert est.n_points == 12 and est.observations_used == (1,)


def test_convention_metric_is_scale_times_map_units(rng):
    o = _obs(rng, 1, distance_m=0.5)
    est = estimate_scale([o])
    assert est.metric_from_map(o.median_depth_map) == pytest.approx(0.5)
    # swapping s and 1/s must not pass silently
    assert abs(o.median_depth_map / est.scale - 0.5) > 0.1
    assert est.scale < 1.0  # the map is 1/0.37 times too big: fewer metres than map units


def test_noisy_observations_combine_within_sigma():
    rng = np.random.default_rng(3)
    obs = [_obs(rng, i, distance_m=d, depth_noise=0.02, dff_error_m=rng.normal(0, 0.005))
           for i, d in enumerate([0.15, 0.2, 0.25, 0.3])]
    est = estimate_scale(obs)
    assert est.status is ScaleStatus.OK and not est.observations_rejected
    assert abs(est.scale - TRUE_SCALE) < 4 * est.sigma
    assert abs(est.scale / TRUE_SCALE - 1) < 0.03


def test_sigma_is_calibrated_monte_carlo():
    rng = np.random.default_rng(11)
    z = []
    for _ in range(300):
        obs = [_obs(rng, i, depth_noise=0.03, dff_error_m=rng.normal(0, 0.005)) for i in range(3)]
        est = estimate_scale(obs, ScaleConfig(reject_sigma=10.0))
        z.append((math.log(est.scale) - math.log(TRUE_SCALE)) / est.relative_sigma)
    assert 0.75 < float(np.std(z)) < 1.3
    assert abs(float(np.mean(z))) < 0.25


def test_outlier_observation_is_rejected_and_reported(rng):
    obs = [_obs(rng, i, depth_noise=0.01) for i in range(4)]
    obs.append(_obs(rng, 9, dff_error_m=0.08))  # one autofocus reading 32 % wrong
    est = estimate_scale(obs)
    assert est.status is ScaleStatus.OK
    assert est.observations_rejected == (9,)
    assert "sigma" in est.rejection_reasons[9]
    assert est.scale == pytest.approx(TRUE_SCALE, rel=0.01)
    assert 900 not in est.point_ids_used


def test_two_disagreeing_observations_are_inconsistent(rng):
    est = estimate_scale([_obs(rng, 1), _obs(rng, 2, dff_error_m=0.1)])
    assert est.status is ScaleStatus.INCONSISTENT and "third" in est.reason
    assert math.isnan(est.scale)


def test_majority_of_outliers_is_inconsistent(rng):
    obs = [_obs(rng, 1), _obs(rng, 2, dff_error_m=0.1), _obs(rng, 3, dff_error_m=-0.1)]
    assert estimate_scale(obs).status is ScaleStatus.INCONSISTENT


def test_no_observations_and_too_few_points(rng):
    assert estimate_scale([]).status is ScaleStatus.NO_OBSERVATIONS
    est = estimate_scale([_obs(rng, 1, n=1)])
    assert est.status is ScaleStatus.TOO_FEW_POINTS and est.observations_rejected == (1,)
    # a 1-point observation is dropped, the others still give the scale
    est = estimate_scale([_obs(rng, 1, n=1), _obs(rng, 2)])
    assert est.ok and est.observations_rejected == (1,) and est.observations_used == (2,)


def test_malformed_input_is_rejected():
    with pytest.raises(InvalidInputError, match="depths_map"):
        ScaleObservation(1, (1, 2), (1.0, -2.0), 0.3, 0.01)
    with pytest.raises(InvalidInputError, match="NaN"):
        ScaleObservation(1, (1, 2), (1.0, float("nan")), 0.3, 0.01)
    with pytest.raises(InvalidInputError, match="point_ids"):
        ScaleObservation(1, (1,), (1.0, 2.0), 0.3, 0.01)
    with pytest.raises(InvalidInputError, match="distance_m"):
        ScaleObservation(1, (1, 2), (1.0, 2.0), 0.0, 0.01)
    with pytest.raises(InvalidInputError, match="ScaleObservation"):
        estimate_scale([(1.0, 2.0)])


def test_metres_from_mm():
    assert metres_from_mm(1234.0) == pytest.approx(1.234)
