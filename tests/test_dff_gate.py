"""Tests for slamscale.dff_gate, slamscale.factors.reading_depth_factor and tracker.mapping.rescaled_values: the per-reading DFF factor, the reading-level gate, the metric rescale."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from slamscale.factors import focused_depth_factor
from slamscale.focused_plane import DffMetricObservation
from slamscale.dff_gate import DffReadingGate, implied_ratio_and_sigma
from slamscale.factors import RobustKernel, reading_depth_factor
from tracker.mapping import rescaled_values

X = gtsam.symbol("x", 0)


def _values(rng, n=6):
    v = gtsam.Values()
    v.insert(X, gtsam.Pose3(gtsam.Rot3.Rz(0.1) * gtsam.Rot3.Rx(0.05), np.array([0.01, 0.02, -0.03])))
    keys = []
    for i in range(n):
        keys.append(gtsam.symbol("l", i))
        v.insert(keys[-1], np.array([rng.normal() * 0.05, rng.normal() * 0.05, 0.25 + rng.normal() * 0.04]))
    return v, keys


def _numerical_jacobian(factor, values, keys, eps=1e-7):
    base = factor.unwhitenedError(values)
    cols = []
    for key in keys:
        for d in range(6 if key == X else 3):
            dv = gtsam.VectorValues()
            for kk in keys:
                z = np.zeros(6 if kk == X else 3)
                if kk == key:
                    z[d] = eps
                dv.insert(kk, z)
            cols.append((factor.unwhitenedError(values.retract(dv)) - base) / eps)
    return np.column_stack(cols)


@pytest.mark.parametrize("kernel", [RobustKernel.HUBER, RobustKernel.CAUCHY, None])
def test_reading_factor_matches_per_point_factors_and_numerical_jacobian(kernel, rng):
    values, keys = _values(rng)
    factor = reading_depth_factor(X, keys, 0.25, 0.01, kernel)
    per_point = [focused_depth_factor(X, k, 0.25, 0.01, kernel is not None, 1.345, kernel or RobustKernel.HUBER) for k in keys]
    assert factor.error(values) == pytest.approx(sum(f.error(values) for f in per_point), rel=1e-12)
    a, _ = factor.linearize(values).jacobian()
    numeric = _numerical_jacobian(factor, values, [X] + keys)
    assert np.abs(numeric - a).max() < 1e-5 * np.abs(a).max()


def test_reading_factor_recovers_a_known_depth_and_rejects_bad_input(rng):
    values, keys = _values(rng, 4)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X, values.atPose3(X), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
    for k in keys:  # points free along z only (weak prior on x, y)
        graph.add(gtsam.PriorFactorPoint3(k, values.atPoint3(k), gtsam.noiseModel.Diagonal.Sigmas([1e-6, 1e-6, 1e3])))
    graph.add(reading_depth_factor(X, keys, 0.3, 0.001, None))
    est = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    pose = est.atPose3(X)
    depths = [pose.transformTo(est.atPoint3(k))[2] for k in keys]
    np.testing.assert_allclose(depths, 0.3, atol=1e-6)
    with pytest.raises(ValueError, match="sigma_m"):
        reading_depth_factor(X, keys, 0.3, 0.0)


def _obs(distance_mm=250.0, n=16):
    dof = (0.92 * distance_mm, 1.09 * distance_mm)
    return DffMetricObservation(3, tuple(range(n)), distance_mm, 1.5, depth_of_field_mm=dof)


def test_gate_accepts_consistent_rejects_wrong_and_gives_way_after_a_streak():
    gate = DffReadingGate(4.0, 0.02, 2)
    depths_m = np.full(16, 0.25)
    ratio, sigma = implied_ratio_and_sigma(_obs(), depths_m, 0.02)
    assert ratio == pytest.approx(1.0) and 0.02 < sigma < 0.04
    assert len(gate.judge(_obs(255.0), depths_m)) == 1  # 2 %: inside 4 sigma
    wrong = [_obs(330.0), _obs(335.0)]
    assert gate.judge(wrong[0], depths_m) == [] and gate.judge(wrong[1], depths_m) == []
    assert [r.keyframe_id for r in gate.rejected] == [3, 3] and gate.rejected[0].implied_ratio == pytest.approx(1.32)
    third = _obs(332.0)
    assert gate.judge(third, depths_m) == wrong + [third]  # the streak is re-admitted
    assert gate.rejected == ()


def test_rescaled_values_scales_about_the_anchor_and_keeps_rotations(rng):
    values, keys = _values(rng, 3)
    anchor = np.array([0.01, 0.02, -0.03])
    out = rescaled_values(values, 2.0, anchor)
    np.testing.assert_allclose(out.atPose3(X).translation(), anchor)
    np.testing.assert_allclose(out.atPose3(X).rotation().matrix(), values.atPose3(X).rotation().matrix())
    for k in keys:
        np.testing.assert_allclose(out.atPoint3(k) - anchor, 2.0 * (values.atPoint3(k) - anchor))
