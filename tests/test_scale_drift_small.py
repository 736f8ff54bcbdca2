"""A tiny, fast version of benchmarks/scale_drift.py: the exploring-scene simulator and the per-session logic."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.scale_drift import SessionConfig, _dff_reading_mm, init_keyframe, n900_tracking_camera, run_session
from slamscale.errors import InvalidInputError
from slamscale.sim.geometric import ExploringSceneConfig, simulate_exploring_session
from slamscale.sim.trajectories import orbit_trajectory

SMALL_SCENE = ExploringSceneConfig(target_tracked_points=90, max_new_points_per_keyframe=50)


def _orbit_session(rng, seconds=6.0, config=SMALL_SCENE):
    traj = orbit_trajectory(seconds, fps=2.5, seed=3)
    return simulate_exploring_session(rng, traj.cam_from_world(), n900_tracking_camera(), config)


def test_exploring_session_tracks_are_contiguous_bounded_and_on_the_scene(rng):
    cfg = ExploringSceneConfig(pixel_sigma_px=0.0, target_tracked_points=60, max_new_points_per_keyframe=30,
                               track_length_keyframes=(3, 6), clutter_fraction=0.3)
    s = _orbit_session(rng, config=cfg)
    seen = {}
    for k, obs in enumerate(s.observations):
        assert len(obs) <= 60
        for i, px in obs.items():
            seen.setdefault(i, []).append(k)
            pc = s.cam_from_world[k, :3, :3] @ s.landmarks_world[i] + s.cam_from_world[k, :3, 3]
            assert pc[2] > 0
            np.testing.assert_allclose(s.camera.project(pc[None])[0], px, atol=1e-9)  # noise-free
    for i, ks in seen.items():
        assert ks == list(range(ks[0], ks[0] + len(ks))), "a track must not resume once lost"
        assert len(ks) <= 6 and ks[0] == s.first_keyframe[i]
    z = s.landmarks_world[:, 2]
    np.testing.assert_allclose(z[~s.is_clutter], 0.0, atol=1e-12)  # the table top
    assert np.all((z[s.is_clutter] >= 0.01) & (z[s.is_clutter] <= 0.08))
    assert 0.15 < s.is_clutter.mean() < 0.45
    depths = np.concatenate([s.depths_in(k, list(o)) for k, o in enumerate(s.observations)])
    assert 0.1 < np.median(depths) < 0.3  # a table-top scene at N900 close-focus distances
    noisy = _orbit_session(np.random.default_rng(0), config=ExploringSceneConfig(pixel_sigma_px=1.0))
    k, i = 2, next(iter(noisy.observations[2]))
    pc = noisy.cam_from_world[k, :3, :3] @ noisy.landmarks_world[i] + noisy.cam_from_world[k, :3, 3]
    assert 0 < np.linalg.norm(noisy.camera.project(pc[None])[0] - noisy.observations[k][i]) < 6


def test_exploring_session_rejects_bad_input(rng):
    with pytest.raises(InvalidInputError, match="track_length_keyframes"):
        ExploringSceneConfig(track_length_keyframes=(1, 4))
    with pytest.raises(InvalidInputError, match="clutter_fraction"):
        ExploringSceneConfig(clutter_fraction=1.5)
    with pytest.raises(InvalidInputError, match="cam_from_world"):
        simulate_exploring_session(rng, np.eye(4)[None], n900_tracking_camera())
    with pytest.raises(InvalidInputError, match="cam_from_world"):
        simulate_exploring_session(rng, np.full((3, 4, 4), np.nan), n900_tracking_camera())


def test_dff_reading_error_follows_the_n900_tick_model():
    rng = np.random.default_rng(4)
    u_true = 250.0
    readings = np.array([_dff_reading_mm(u_true, 0.75, rng)[0] for _ in range(4000)])
    sigma_expected = u_true * (u_true / 1000.0) * 0.0315 * 0.75  # sigma_u / u = u[m] * 0.0315 * sigma_ticks
    assert _dff_reading_mm(u_true, 0.75, rng)[1] == pytest.approx(sigma_expected, rel=0.02)
    assert np.std(readings) == pytest.approx(sigma_expected, rel=0.06)
    assert abs(np.mean(readings) - u_true) < 0.1
    assert _dff_reading_mm(u_true, 1e-9, rng)[0] == pytest.approx(u_true, rel=1e-9)


def test_init_keyframe_waits_for_parallax(rng):
    s = _orbit_session(rng)
    j = init_keyframe(s, 1.0)
    assert j is not None and j >= 1
    assert init_keyframe(s, 89.0) is None  # impossible parallax: no initialisation
    assert init_keyframe(s, 4.0) >= j


def _small(name, **kw):
    return SessionConfig(name, "orbit", seed=5, duration_s=10.0, scene=SMALL_SCENE, batch_solve_every=5, **kw)


@pytest.fixture(scope="module")
def small_run():
    return run_session(_small("small"))


def test_run_session_noisy_tier(small_run):
    v = small_run["variants"]
    assert set(v) == {"isam2/init", "batch/init", "isam2/refocus", "batch/refocus"}
    for run in v.values():
        assert run["status"] == "ok", run["status"]
        assert abs(run["init_scale_error"]) < 0.08 and abs(run["final_scale_error"]) < 0.08
        assert run["curve"] and all(math.isfinite(c["scale_error"]) for c in run["curve"])
    assert v["isam2/init"]["n_readings_ok"] == 1
    assert v["isam2/refocus"]["n_readings_ok"] >= 2  # the orbit's distance sway makes the autofocus refocus
    for mode in ("init", "refocus"):  # batch replays the same stream: same optimum up to convergence
        a, b = v[f"isam2/{mode}"]["final_scale_error"], v[f"batch/{mode}"]["final_scale_error"]
        assert abs((1 + a) / (1 + b) - 1) < 0.01


def test_run_session_nearly_noise_free_tier_recovers_the_scale():
    clean = ExploringSceneConfig(pixel_sigma_px=0.02, target_tracked_points=90, max_new_points_per_keyframe=50,
                                 clutter_fraction=0.0)
    cfg = SessionConfig("clean", "orbit", seed=5, duration_s=8.0, scene=clean, sigma_ticks=1e-6,
                        mappers=("isam2",), dff_modes=("init",))
    run = run_session(cfg)["variants"]["isam2/init"]
    assert run["status"] == "ok"
    # no pixel noise, an exact reading, no clutter: what is left is the focused-plane selection (a band of the
    # tilted table as deep as the depth of field) and, right at initialisation, the two-view map's distortion
    assert abs(run["init_scale_error"]) < 0.03
    settled = run["curve"][2]["scale_error"]  # three keyframes in the map
    assert abs(run["final_scale_error"] - settled) < 0.005  # no drift without noise
