"""The tracker on rendered sessions of the scene simulator: pure rotation is refused, a planar scene chooses the
homography, a general 3D scene the essential matrix."""

from __future__ import annotations

from collections import Counter

import pytest

from slamscale.sequences import read_session
from slamscale.session_sim import simulate_session
from tracker.tracker import Tracker
from tracker.two_view import InitStatus, TwoViewModel


def _run(tmp_path, trajectory: str, duration_s: float, seed: int = 0):
    out = tmp_path / trajectory
    simulate_session(out, trajectory=trajectory, duration_s=duration_s, seed=seed)
    seq = read_session(out)
    tracker = Tracker(seq.camera.without_distortion())
    return [tracker.process(seq.image(i), float(seq.timestamps_s[i])) for i in range(len(seq))]


def test_pure_rotation_is_refused(tmp_path):
    results = _run(tmp_path, "rotation", 2.0)
    assert not any(r.init_status is InitStatus.OK for r in results)
    statuses = Counter(r.init_status for r in results if r.init_status is not None)
    # while the camera only rotates, the initialisation says so (or that parallax is too small)
    assert statuses[InitStatus.PURE_ROTATION] + statuses[InitStatus.TOO_LITTLE_PARALLAX] > 0, statuses


def test_planar_scene_chooses_the_homography(tmp_path):
    results = _run(tmp_path, "planar", 3.0)
    inits = [r for r in results if r.init_status is InitStatus.OK]
    assert inits, Counter(r.init_status for r in results)
    assert inits[0].init_model is TwoViewModel.HOMOGRAPHY


def test_general_scene_chooses_the_essential_matrix(tmp_path):
    results = _run(tmp_path, "orbit", 3.0)
    inits = [r for r in results if r.init_status is InitStatus.OK]
    assert inits, Counter(r.init_status for r in results)
    assert inits[0].init_model is TwoViewModel.ESSENTIAL
    later = results[results.index(inits[0]):]
    assert sum(r.cam_from_world is not None for r in later) >= 0.9 * len(later)
