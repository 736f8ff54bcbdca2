"""Tests for tracker.mapping: batch LM and iSAM2 recover a simulated session's trajectory and metric scale."""

from __future__ import annotations

import numpy as np
import pytest

from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from slamscale.factors import RobustKernel
from slamscale.focused_plane import DffMetricObservation
from slamscale.focused_plane import select_focused_points
from slamscale.focus import Roi
from slamscale.lens import ThinLens
from slamscale.sim.geometric import initial_map_estimate, simulate_session
from tracker.interfaces import KeyframeData, MapPointData
from tracker.mapping import (BatchMapper, BatchMapperConfig, IncrementalMapper, IncrementalMapperConfig, MapperConfig,
                            MappingState)

LENS = ThinLens(5.2, 2.8)
COC_MM = 0.005
ROI = Roi(220, 140, 200, 200)
MAPPERS = [BatchMapper, IncrementalMapper]


def _focus_distance_mm(session, k):
    """What the autofocus measures: the median true depth of the plane landmarks seen inside the ROI."""
    ids = [i for i in session.plane_point_ids if i in session.observations[k]]
    px = np.array([session.observations[k][i] for i in ids])
    inside = ROI.contains(px)
    return 1000.0 * float(np.median(session.depths_in(k, np.array(ids)[inside])))


def _dff(session, k, poses0, points0, distance_mm, sigma_mm):
    """The tracker's side: pick the focused-plane points in its own (map-unit) estimate of keyframe k."""
    sel = select_focused_points(
        keyframe_id=k, cam_from_world=poses0[k], points_world={i: points0[i] for i in session.observations[k]},
        camera=session.camera, roi_px=ROI, distance_mm=distance_mm, sigma_mm=sigma_mm,
        depth_of_field_mm=LENS.depth_of_field_mm(distance_mm, COC_MM))
    assert sel.ok, sel.reason
    return sel.observation


def _run(mapper, session, poses0, points0, dff_at=(), dff_factor=None, sigma_mm=1.0, rng=None, dff_of=None):
    """Feed the session keyframe by keyframe; a DFF observation of keyframe ``dff_of.get(k, k)`` arrives with each
    keyframe k in ``dff_at``; ``dff_factor[k]`` multiplies its true focus distance (bias/outlier)."""
    seen, states = set(), []
    for k in range(session.n_keyframes):
        new = [MapPointData(i, points0[i]) for i in session.observations[k] if i not in seen]
        seen |= set(session.observations[k])
        obs = []
        if k in dff_at:
            j = (dff_of or {}).get(k, k)
            d = _focus_distance_mm(session, j) * (dff_factor or {}).get(k, 1.0)
            if rng is not None:
                d += rng.normal(0.0, sigma_mm)
            obs = [_dff(session, j, poses0, points0, d, sigma_mm)]
        states.append(mapper.add_keyframe(KeyframeData(k, k, 0.1 * k, poses0[k], session.observations[k]), new, obs))
    return states


def _scale_and_errors(session, state):
    """(scale of the estimate w.r.t. truth, max camera-centre error m, median point error m). The first pose is
    anchored at the true one, so no alignment is needed."""
    ids = sorted(state.points_world)
    est, true = np.array([state.points_world[i] for i in ids]), session.landmarks_world[ids]
    scale = float(np.sum(est * true) / np.sum(true * true))
    centre = lambda t: -t[:3, :3].T @ t[:3, 3]  # noqa: E731
    cam_err = max(np.linalg.norm(centre(state.cam_from_world[k]) - centre(session.cam_from_world[k]))
                  for k in state.cam_from_world)
    return scale, cam_err, float(np.median(np.linalg.norm(est - true, axis=1)))


@pytest.fixture
def clean_session():
    rng = np.random.default_rng(5)
    session = simulate_session(rng, pixel_sigma_px=0.05, clutter_depth_range=(1.4, 2.0))  # no clutter in the DoF
    poses0, points0 = initial_map_estimate(session, rng, map_scale=0.37)
    return session, poses0, points0


@pytest.fixture
def noisy_session():
    rng = np.random.default_rng(6)
    session = simulate_session(rng, pixel_sigma_px=0.5)
    poses0, points0 = initial_map_estimate(session, rng, map_scale=0.37)
    return session, poses0, points0


@pytest.mark.parametrize("mapper_cls", MAPPERS)
def test_recovers_scale_and_trajectory_nearly_noise_free(mapper_cls, clean_session):
    session, poses0, points0 = clean_session
    mapper = mapper_cls(session.camera)
    states = _run(mapper, session, poses0, points0, dff_at=(0,))
    scale, cam_err, pt_err = _scale_and_errors(session, states[-1])
    assert mapper.is_metric
    assert abs(scale - 1) < 0.002
    assert cam_err < 1e-3 and pt_err < 1e-3


@pytest.mark.parametrize("mapper_cls", MAPPERS)
def test_recovers_scale_with_noisy_pixels_and_dff(mapper_cls, noisy_session):
    session, poses0, points0 = noisy_session
    states = _run(mapper_cls(session.camera), session, poses0, points0, dff_at=(0, 3, 6), sigma_mm=2.0,
                  rng=np.random.default_rng(1))
    scale, cam_err, pt_err = _scale_and_errors(session, states[-1])
    assert abs(scale - 1) < 0.03
    assert cam_err < 0.01 and pt_err < 0.01


def test_isam2_close_to_batch(noisy_session):
    session, poses0, points0 = noisy_session
    kw = dict(dff_at=(0, 3, 6), sigma_mm=2.0)
    batch = _run(BatchMapper(session.camera), session, poses0, points0, rng=np.random.default_rng(1), **kw)[-1]
    inc = _run(IncrementalMapper(session.camera), session, poses0, points0, rng=np.random.default_rng(1), **kw)[-1]
    assert set(batch.points_world) == set(inc.points_world)
    diffs = [np.linalg.norm(batch.points_world[i] - inc.points_world[i]) for i in batch.points_world]
    assert np.median(diffs) < 5e-4
    for k in batch.cam_from_world:
        assert np.abs(batch.cam_from_world[k] - inc.cam_from_world[k]).max() < 2e-3


@pytest.mark.parametrize("mapper_cls", MAPPERS)
def test_map_is_up_to_scale_until_dff_then_scale_comes_from_dff_only(mapper_cls, clean_session):
    session, poses0, points0 = clean_session
    mapper = mapper_cls(session.camera)
    last = session.n_keyframes - 1
    # a DFF reading of keyframe 0 (fronto-parallel plane), 10 % long, arriving only with the last keyframe
    states = _run(mapper, session, poses0, points0, dff_at=(last,), dff_factor={last: 1.10}, dff_of={last: 0})
    before, _, _ = _scale_and_errors(session, states[-2])
    after, _, _ = _scale_and_errors(session, states[-1])
    assert abs(before / 0.37 - 1) < 0.05  # still in the tracker's map units (gauge: first baseline)
    assert after == pytest.approx(1.10, rel=0.003)  # the gauge factor is gone: DFF alone sets the scale


@pytest.mark.parametrize("kernel", [RobustKernel.HUBER, RobustKernel.CAUCHY])
def test_wrong_dff_observation_is_down_weighted(kernel, clean_session):
    session, poses0, points0 = clean_session
    kw = dict(dff_at=(0, 2, 4, 7), dff_factor={7: 1.4})  # the last reading is 40 % long
    nocheck = dict(dff_consistency_check=False)  # the kernel alone (the reading-level check would reject it)
    plain = _run(BatchMapper(session.camera, BatchMapperConfig(MapperConfig(dff_robust=False, **nocheck))),
                 session, poses0, points0, **kw)[-1]
    robust = _run(BatchMapper(session.camera, BatchMapperConfig(MapperConfig(dff_kernel=kernel, **nocheck))),
                  session, poses0, points0, **kw)[-1]
    plain_err = abs(_scale_and_errors(session, plain)[0] - 1)
    robust_err = abs(_scale_and_errors(session, robust)[0] - 1)
    assert plain_err > 0.025  # measured 3.4 % (the wrong reading's wider DoF already lowers its weight)
    # Huber bounds each point's influence (measured 0.58 x); redescending Cauchy shrinks it (measured 0.26 x)
    assert robust_err < {RobustKernel.HUBER: 0.7, RobustKernel.CAUCHY: 0.4}[kernel] * plain_err


def test_single_view_points_wait_and_bad_input_is_rejected(clean_session):
    session, poses0, points0 = clean_session
    mapper = IncrementalMapper(session.camera, IncrementalMapperConfig())
    kf0 = KeyframeData(0, 0, 0.0, poses0[0], session.observations[0])
    state = mapper.add_keyframe(kf0, [MapPointData(i, points0[i]) for i in session.observations[0]])
    assert state.points_world == {} and set(state.cam_from_world) == {0}
    with pytest.raises(InvalidInputError, match="already added"):
        mapper.add_keyframe(kf0)
    with pytest.raises(InvalidInputError, match="DffMetricObservation"):
        mapper.add_keyframe(KeyframeData(1, 1, 0.1, poses0[1], session.observations[1]), (), [("not", "an obs")])
    with pytest.raises(InvalidInputError, match="dff_kernel"):
        MapperConfig(dff_kernel="l1")
    with pytest.raises(InvalidInputError, match="PinholeCamera"):
        BatchMapper("camera")


@pytest.mark.parametrize("mapper_cls", MAPPERS)
def test_wrong_reading_is_rejected_whole_once_the_map_is_metric(mapper_cls, clean_session, caplog):
    session, poses0, points0 = clean_session
    mapper = mapper_cls(session.camera)
    states = _run(mapper, session, poses0, points0, dff_at=(0, 2, 4, 7), dff_factor={7: 1.4})
    assert [r.keyframe_id for r in mapper.rejected_dff] == [7]
    assert mapper.rejected_dff[0].implied_ratio > 1.3  # 40 % long (its DoF-wide point selection differs a bit)
    assert "sigma from 1" in mapper.rejected_dff[0].reason and "rejected" in caplog.text
    assert (states[-1].n_dff_readings_accepted, states[-1].n_dff_readings_rejected) == (3, 1)
    assert abs(_scale_and_errors(session, states[-1])[0] - 1) < 0.002  # as if the wrong reading never came


def test_consistent_readings_pass_and_repeated_disagreement_is_finally_accepted(noisy_session, clean_session, caplog):
    session, poses0, points0 = noisy_session
    mapper = IncrementalMapper(session.camera)
    _run(mapper, session, poses0, points0, dff_at=(0, 3, 6), sigma_mm=2.0, rng=np.random.default_rng(1))
    assert mapper.rejected_dff == ()
    session, poses0, points0 = clean_session
    cfg = BatchMapperConfig(MapperConfig(dff_max_consecutive_rejections=2))
    mapper = BatchMapper(session.camera, cfg)
    # the first reading is 15 % short, the later ones are right: after two rejections the map gives way and the
    # rejected readings are re-admitted, so the last one agrees with the map again
    state = _run(mapper, session, poses0, points0, dff_at=(0, 2, 4, 6, 7), dff_factor={0: 0.85})[-1]
    assert caplog.text.count("rejected: implied") == 2 and "re-admitting" in caplog.text
    assert mapper.rejected_dff == ()
    assert state.n_dff_readings_accepted == 5
    assert abs(_scale_and_errors(session, state)[0] - 1) < 0.04  # 4 right readings, 1 wrong, all in the graph
    with pytest.raises(InvalidInputError, match="dff_max_consecutive_rejections"):
        MapperConfig(dff_max_consecutive_rejections=0)


# ---- degenerate systems ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("mapper_cls", MAPPERS)
def test_an_unconstrained_point_and_pose_are_removed_or_held_and_the_update_goes_on(mapper_cls, clean_session):
    """Keyframe 8 sees only one new point, which keyframe 7 also sees: 3 + 6 unknowns, 4 measurements. GTSAM
    raises IndeterminantLinearSystemException (iSAM2); the mapper removes the point / holds the pose with a weak
    prior, says so, and the rest of the map is as good as before."""
    session, poses0, points0 = clean_session
    mapper = mapper_cls(session.camera)
    before = _run(mapper, session, poses0, points0, dff_at=(0,))[-1]
    bad_id = 10_000
    pose = before.cam_from_world[7]  # the map is metric now: the point and the pose in its unit
    X = before.points_world[0] + np.array([0.0, 0.0, 0.05])
    px = session.camera.project((X @ pose[:3, :3].T + pose[:3, 3])[None])[0]
    pose8 = pose.copy()
    pose8[0, 3] += 0.01
    px8 = session.camera.project((X @ pose8[:3, :3].T + pose8[:3, 3])[None])[0]
    mapper.ingest(KeyframeData(8, 8, 0.8, pose8, {bad_id: tuple(px8)}), [MapPointData(bad_id, X, {7: tuple(px)})])
    mapper.solve()
    state = mapper.state()
    if mapper_cls is IncrementalMapper:
        assert mapper.n_recoveries >= 1
    assert set(mapper.take_removed_points()) <= {bad_id} and mapper.take_removed_points() == []
    real = state.point_ids != bad_id
    scale, cam_err, pt_err = _scale_and_errors(session, MappingState(
        state.keyframe_ids[:-1], state.poses[:-1], state.point_ids[real], state.positions[real]))
    assert abs(scale - 1) < 0.002 and pt_err < 1e-3  # the rest of the map as good as before
    assert np.all(np.isfinite(state.cam_from_world[8]))


@pytest.mark.parametrize("mapper_cls", MAPPERS)
def test_a_keyframe_that_sees_nothing_is_not_fatal(mapper_cls, clean_session):
    session, poses0, points0 = clean_session
    mapper = mapper_cls(session.camera)
    _run(mapper, session, poses0, points0, dff_at=(0,))
    mapper.ingest(KeyframeData(8, 8, 0.8, poses0[-1], {}))
    mapper.solve()
    state = mapper.state()
    np.testing.assert_allclose(state.cam_from_world[8], poses0[-1], atol=1e-6)  # it stays where it was put


# ---- a graph that stays small ------------------------------------------------------------------------------------
def exploring_session(mapper, rng):
    """A 30-keyframe exploring table-top session fed to ``mapper`` (noisy pixels, exact initial poses, points
    perturbed by 0.1 mm), metric from a DFF-like reading of keyframe 0. Returns (the simulated session, true
    cam_from_world)."""
    from slamscale.sim.geometric import ExploringSceneConfig, simulate_exploring_session
    from slamscale.sim.trajectories import orbit_trajectory

    cam_from_world = np.linalg.inv(orbit_trajectory(6.0, 5.0, 0).world_from_cam())
    camera = PinholeCamera(640, 480, 500.0, 500.0, 319.5, 239.5)
    session = simulate_exploring_session(rng, cam_from_world, camera, ExploringSceneConfig())
    seen = set()
    for k in range(session.n_keyframes):
        obs = session.observations[k]
        new = [MapPointData(i, session.landmarks_world[i] + rng.normal(0, 1e-4, 3)) for i in obs if i not in seen]
        seen |= set(obs)
        metric = []
        if k == 0:
            z = session.depths_in(0, list(obs))
            metric = [DffMetricObservation(0, tuple(obs), 1000.0 * float(np.median(z)), 0.5)]
        mapper.add_keyframe(KeyframeData(k, k, 0.2 * k, cam_from_world[k], obs), new, metric)
    return session, cam_from_world


def _exploring_run(mapper):
    """``exploring_session`` with seed 4. Returns (mapper state, true cam_from_world)."""
    _, cam_from_world = exploring_session(mapper, np.random.default_rng(4))
    return mapper.state(), cam_from_world


def _centre_errors(state, cam_from_world) -> np.ndarray:
    centres = lambda T: -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])  # noqa: E731
    return np.linalg.norm(centres(state.poses) - centres(cam_from_world[state.keyframe_ids]), axis=1)


@pytest.mark.parametrize("mapper_cls,config_cls", [(BatchMapper, BatchMapperConfig),
                                                    (IncrementalMapper, IncrementalMapperConfig)])
def test_old_keyframes_freeze_and_the_map_keeps_them(mapper_cls, config_cls):
    """With a 10-keyframe window the oldest keyframes and the points only they see leave the optimisation, keep
    their estimates in the state, and the trajectory is about as good as with every keyframe kept."""
    windowed = mapper_cls(PinholeCamera(640, 480, 500.0, 500.0, 319.5, 239.5),
                          config_cls(mapper=MapperConfig(active_keyframes=10, freeze_every=5)))
    state, truth = _exploring_run(windowed)
    frozen_kfs, frozen_points = windowed.n_frozen
    assert frozen_kfs >= 15 and frozen_points > 0 and windowed.n_keyframes <= 15
    assert set(state.cam_from_world) == set(range(len(truth)))  # frozen keyframes are still in the map
    full_state, _ = _exploring_run(mapper_cls(PinholeCamera(640, 480, 500.0, 500.0, 319.5, 239.5)))
    windowed_err, full_err = _centre_errors(state, truth), _centre_errors(full_state, truth)
    assert np.median(windowed_err) < 1.5 * np.median(full_err) + 1e-4
    assert np.max(windowed_err) < 1.5 * np.max(full_err) + 1e-3


def test_batch_local_windows_stop_when_converged_not_at_their_cap(noisy_session):
    """The local windows stop once an LM iteration lowers the error by less than ``local_relative_error_tol`` of it
    (GTSAM's 1e-5), instead of always running ``local_max_iterations``; the map stays as accurate."""
    session, poses0, points0 = noisy_session
    runs = {}
    for tol in (1e-5, 1e-15):
        mapper = BatchMapper(session.camera, BatchMapperConfig(local_window=3, local_relative_error_tol=tol,
                                                               global_every_n_keyframes=0))
        iterations, seen = [], set()
        for k in range(session.n_keyframes):
            new = [MapPointData(i, points0[i]) for i in session.observations[k] if i not in seen]
            seen |= set(session.observations[k])
            obs = [_dff(session, 0, poses0, points0, _focus_distance_mm(session, 0), 1.0)] if k == 0 else []
            state = mapper.add_keyframe(KeyframeData(k, k, 0.1 * k, poses0[k], session.observations[k]), new, obs)
            if k >= 6:  # local windows from here on (3 + 2 keyframes, and the first metric solve is global)
                iterations.append(mapper.last_iterations)
        runs[tol] = (iterations, _scale_and_errors(session, state))
    fast, full = runs[1e-5], runs[1e-15]
    assert max(fast[0]) < BatchMapperConfig().local_max_iterations <= max(full[0])
    assert sum(fast[0]) < 0.6 * sum(full[0])
    assert abs(fast[1][0] - full[1][0]) < 0.01 and fast[1][1] < 0.01


@pytest.mark.parametrize("mapper_cls", MAPPERS)
def test_two_new_keyframes_that_share_only_their_own_points_do_not_fail_the_mapper(mapper_cls, clean_session):
    """Two keyframes taken in by one update that observe nothing but 60 points seen by the two of them only: an island
    of the graph, free in scale (a prior on the pose GTSAM names fixes 6 of its 7 degrees of freedom). The recovery
    holds the other keyframe of the island; before, iSAM2 named the same pose 21 times and the mapper failed."""
    from slamscale.geometry import transform_points
    session, poses0, points0 = clean_session
    mapper = mapper_cls(session.camera)
    _run(mapper, session, poses0, points0)
    a, b = 100, 101
    pose_a = poses0[session.n_keyframes - 1].copy()
    pose_b = pose_a.copy()
    pose_b[:3, 3] += np.array([0.05, 0.0, 0.0])
    rng = np.random.default_rng(1)
    depth = np.median(transform_points(pose_a, points0)[:, 2])
    cam_pts = np.c_[rng.uniform(-0.3, 0.3, (60, 2)) * depth, rng.uniform(0.8, 1.2, 60) * depth]
    world = transform_points(np.linalg.inv(pose_a), cam_pts)
    ids = list(range(10_000, 10_060))
    px_a = session.camera.project(transform_points(pose_a, world))
    px_b = session.camera.project(transform_points(pose_b, world))
    mapper.ingest(KeyframeData(a, a, 10.0, pose_a, dict(zip(ids, map(tuple, px_a)))),
                  [MapPointData(i, X) for i, X in zip(ids, world)])
    mapper.ingest(KeyframeData(b, b, 10.1, pose_b, dict(zip(ids, map(tuple, px_b)))))
    mapper.solve()
    state = mapper.state()
    assert a in state.cam_from_world and b in state.cam_from_world
    np.testing.assert_allclose(state.cam_from_world[b][:3, 3], pose_b[:3, 3], atol=1e-3 * depth)
