"""Tests for slamscale.evaluation: Umeyama, association, ATE/RPE, scale error sign, scale drift, real data vs evo."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from conftest import shared_path
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.evaluation import (
    ScaleDriftStatus, align, associate, ate, ate_rmse, format_table, matched, rpe, run_eval, scale_drift,
    scale_error, umeyama_alignment,
)
from slamscale.trajectory import Trajectory


def _curve(n=200, length_s=20.0):
    """A smooth 3D camera path with turning orientation, timestamps 0..length_s."""
    t = np.linspace(0, length_s, n)
    p = np.column_stack([np.cos(0.3 * t) * 2, np.sin(0.2 * t) * 1.5, 0.1 * t])
    q = Rotation.from_euler("xyz", np.column_stack([0.1 * t, 0.05 * t, np.sin(t)])).as_quat()
    return Trajectory(t, p, q)


def _similar(traj, r, t, s, time_offset=0.0):
    """Trajectory expressed in another frame: est = (1/s) R^T (gt - t), so gt = s R est + t."""
    p = (traj.positions_m - t) @ r / s
    q = (Rotation.from_matrix(r.T) * Rotation.from_quat(traj.quaternions_xyzw)).as_quat()
    return Trajectory(traj.timestamps_s + time_offset, p, q)


R0 = Rotation.from_euler("zyx", [30, -20, 10], degrees=True).as_matrix()
T0 = np.array([0.5, -1.0, 2.0])


def test_umeyama_noise_free(rng):
    src = rng.normal(size=(50, 3))
    dst = 2.5 * src @ R0.T + T0
    r, t, s = umeyama_alignment(src, dst, with_scale=True)
    np.testing.assert_allclose(r, R0, atol=1e-9)
    np.testing.assert_allclose(t, T0, atol=1e-9)
    assert s == pytest.approx(2.5, abs=1e-9)
    r, t, s = umeyama_alignment(src, src @ R0.T + T0, with_scale=False)
    assert s == 1.0
    np.testing.assert_allclose(r, R0, atol=1e-9)


def test_umeyama_noisy(rng):
    src = rng.normal(size=(500, 3))
    dst = 0.7 * src @ R0.T + T0 + rng.normal(scale=0.01, size=src.shape)
    r, t, s = umeyama_alignment(src, dst, with_scale=True)
    assert s == pytest.approx(0.7, abs=5e-3)
    assert np.degrees(Rotation.from_matrix(r.T @ R0).magnitude()) < 0.5


def test_umeyama_rejects_reflection_and_degenerate(rng):
    src = rng.normal(size=(20, 3))
    mirrored = src * [1, 1, -1]
    r, _, _ = umeyama_alignment(src, mirrored, with_scale=True)
    assert np.linalg.det(r) == pytest.approx(1.0)
    with pytest.raises(InvalidInputError, match="do not move"):
        umeyama_alignment(np.ones((5, 3)), rng.normal(size=(5, 3)), with_scale=True)
    with pytest.raises(InvalidInputError, match="at least 3"):
        umeyama_alignment(src[:2], src[:2], with_scale=True)
    with pytest.raises(InvalidInputError, match="shape"):
        umeyama_alignment(src, src[:5], with_scale=True)


def test_associate_one_to_one_nearest():
    q = np.tile([0, 0, 0, 1.0], (5, 1))
    gt = Trajectory(np.array([0.0, 0.1, 0.2, 0.3, 0.4]), np.zeros((5, 3)), q)
    est = Trajectory(np.array([0.004, 0.097, 0.1, 0.35, 0.395]), np.zeros((5, 3)), q)
    a = associate(gt, est, 0.01)
    # 0.1 matches the exact 0.1 (not 0.097); 0.35 has nothing within 10 ms; 0.395 -> 0.4
    assert a.gt_indices.tolist() == [0, 1, 4]
    assert a.est_indices.tolist() == [0, 2, 4]
    far = Trajectory(est.timestamps_s + 100, est.positions_m, q)
    with pytest.raises(InvalidInputError, match="no timestamps match"):
        associate(gt, far, 0.01)


def test_sim3_alignment_noise_free_and_scale_sign():
    gt = _curve()
    est = _similar(gt, R0, T0, 2.0, time_offset=0.002)
    g, e = matched(gt, est, 0.01)
    assert len(g) == len(gt)
    al = align(g, e, "sim3")
    assert al.scale == pytest.approx(2.0, abs=1e-9)
    aligned = al.apply(e)
    assert ate_rmse(g, aligned) < 1e-9
    np.testing.assert_allclose(aligned.world_from_cam(), g.world_from_cam(), atol=1e-9)
    # SE(3) cannot absorb the scale
    assert ate_rmse(g, align(g, e, "se3").apply(e)) > 0.1
    # est 10 % too small -> scale 1/0.9, positive error; s vs 1/s confusion must fail
    small = _similar(gt, np.eye(3), np.zeros(3), 1 / 0.9)
    err = scale_error(gt, small)
    assert err == pytest.approx(1 / 0.9 - 1, abs=1e-9)
    assert abs(err - (0.9 - 1)) > 0.1


def test_alignment_noisy(rng):
    gt = _curve()
    est = _similar(gt, R0, T0, 0.5)
    est = Trajectory(est.timestamps_s, est.positions_m + rng.normal(scale=0.005, size=est.positions_m.shape),
                     est.quaternions_xyzw)
    al = align(gt, est, "sim3")
    assert al.scale == pytest.approx(0.5, rel=0.01)
    stats = ate(gt, al.apply(est))
    assert 0.002 < stats.rmse < 0.006  # noise 0.005 per axis in est units * 0.5 -> ~0.0043 m


def test_rpe():
    gt = _curve()
    est = _similar(gt, R0, T0, 3.0)
    aligned = align(gt, est).apply(est)
    res = rpe(gt, aligned, 1, "frames")
    assert res.translation_m.rmse < 1e-9 and res.rotation_deg.rmse < 1e-6
    assert res.translation_m.count == len(gt) - 1
    # one displaced pose: RPE with delta 1 sees it twice
    p = aligned.positions_m.copy()
    p[50] += [0.01, 0, 0]
    bumped = Trajectory(aligned.timestamps_s, p, aligned.quaternions_xyzw)
    res = rpe(gt, bumped, 1, "frames")
    assert res.translation_m.max == pytest.approx(0.01, abs=1e-9)
    res_m = rpe(gt, aligned, 1.0, "m")
    d = gt.cumulative_distance_m()
    assert res_m.translation_m.count == int(np.sum(d + 1.0 <= d[-1]))
    with pytest.raises(InvalidInputError, match="delta_unit"):
        rpe(gt, aligned, 1, "km")
    with pytest.raises(InvalidInputError, match="integer"):
        rpe(gt, aligned, 1.5, "frames")


def _drifting(gt, k_per_m):
    """est whose local scale (est -> gt) is s(d) = 1 + k d: est increments = gt increments / s(d)."""
    d = gt.cumulative_distance_m()
    steps = np.diff(gt.positions_m, axis=0) / (1 + k_per_m * 0.5 * (d[1:] + d[:-1]))[:, None]
    p = np.vstack([gt.positions_m[:1], gt.positions_m[0] + np.cumsum(steps, axis=0)])
    return Trajectory(gt.timestamps_s, p, gt.quaternions_xyzw)


def test_scale_drift_recovered():
    gt = _curve(n=600, length_s=40.0)
    constant = _similar(gt, R0, T0, 1.5)
    res = scale_drift(gt, constant, 2.0)
    assert res.status is ScaleDriftStatus.OK
    np.testing.assert_allclose(res.scales, 1.5, atol=1e-9)
    assert abs(res.drift_percent_per_m) < 1e-7
    k = 0.02  # 2 % per metre
    res = scale_drift(gt, _drifting(gt, k), 2.0)
    assert res.status is ScaleDriftStatus.OK and res.scales.size >= 5
    assert res.slope_per_m == pytest.approx(k, rel=0.05)
    assert res.drift_percent_per_m == pytest.approx(100 * res.slope_per_m / res.intercept, rel=1e-12)
    assert res.drift_percent_per_m == pytest.approx(100 * k, rel=0.05)
    assert res.intercept == pytest.approx(1.0, abs=0.01)
    res_t = scale_drift(gt, _drifting(gt, k), 8.0, window_unit="s")
    assert res_t.slope_per_m == pytest.approx(k, rel=0.05)
    short = scale_drift(gt, constant, 1e3)
    assert short.status is ScaleDriftStatus.TOO_FEW_WINDOWS and "too short" in short.reason


def _evo_numbers(gt_path, est_path):
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D

    def load(path):
        a = np.loadtxt(path, comments="#")
        return PoseTrajectory3D(a[:, 1:4], a[:, [7, 4, 5, 6]], a[:, 0])

    ref, est = sync.associate_trajectories(load(gt_path), load(est_path), max_diff=0.01)
    _, _, s = est.align(ref, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return s, ape.get_statistic(metrics.StatisticsType.rmse), ref.num_poses


def test_real_fr1_xyz_matches_evo():
    gt_path = shared_path("trajectories", "freiburg1_xyz-groundtruth.txt")
    est_path = shared_path("trajectories", "freiburg1_xyz-ORB_kf_mono.txt")
    result = run_eval(gt_path, est_path, max_difference_s=0.01, align="sim3")
    assert result.sim3_scale == pytest.approx(1.106, abs=0.002)
    assert 0.008 < result.ate_m.rmse < 0.012
    s_evo, rmse_evo, n_evo = _evo_numbers(gt_path, est_path)
    assert result.n_matched == n_evo
    assert result.sim3_scale == pytest.approx(s_evo, abs=1e-6)
    assert result.ate_m.rmse == pytest.approx(rmse_evo, abs=1e-6)
    json.dumps(result.to_dict())
    table = format_table(result)
    assert "1.1056" in table and "ATE RMSE" in table


def test_run_eval_errors(tmp_path):
    good = tmp_path / "gt.txt"
    _curve().write_tum(good)
    bad = tmp_path / "bad.txt"
    bad.write_text("0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 1\n")
    with pytest.raises(DataFormatError, match=r"bad.txt:2"):
        run_eval(good, bad)
    late = tmp_path / "late.txt"
    _similar(_curve(), np.eye(3), np.zeros(3), 1.0, time_offset=1000).write_tum(late)
    with pytest.raises(InvalidInputError, match="no timestamps match"):
        run_eval(good, late)
    with pytest.raises(InvalidInputError, match="sim3"):
        run_eval(good, good, align="affine")


def _tum_associate(tg, te, max_d):
    """TUM associate.py's rule, written plainly: every candidate pair, closest first, each pose used once."""
    cand = sorted((abs(a - b), i, j) for i, a in enumerate(tg) for j, b in enumerate(te) if abs(a - b) < max_d)
    used_g, used_e, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_g and j not in used_e:
            used_g.add(i)
            used_e.add(j)
            pairs.append((i, j))
    return pairs


@settings(max_examples=200, deadline=None)
@given(tg=st.lists(st.integers(0, 200), min_size=1, max_size=25, unique=True),
       te=st.lists(st.integers(0, 200), min_size=1, max_size=25, unique=True),
       grid=st.sampled_from([1e-3, 2.5e-3]), max_d=st.sampled_from([2e-3, 5e-3, 1e-2, 3e-2]))
def test_streaming_association_matches_the_tum_rule(tg, te, grid, max_d):
    """Times on a grid make ties common: the matched poses are TUM's, paired in time order, all within max_d."""
    tg, te = np.sort(np.array(tg) * grid), np.sort(np.array(te) * grid)
    pairs = _tum_associate(tg, te, max_d)

    def traj(t):
        return Trajectory(t, np.zeros((len(t), 3)), np.tile([0.0, 0.0, 0.0, 1.0], (len(t), 1)))

    if not pairs:
        with pytest.raises(InvalidInputError, match="no timestamps match"):
            associate(traj(tg), traj(te), max_d)
        return
    a = associate(traj(tg), traj(te), max_d)
    assert a.gt_indices.tolist() == sorted(p[0] for p in pairs)
    assert a.est_indices.tolist() == sorted(p[1] for p in pairs)
    assert np.all(np.abs(tg[a.gt_indices] - te[a.est_indices]) < max_d)
