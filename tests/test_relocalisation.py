"""Re-localisation against every keyframe of the map (tracker.keyframe_index): after tracking is lost, a view of a
place the map saw long ago (not near the last keyframes) is found again on the existing map, with its pose."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slamscale.sequences import read_session
from slamscale.session_sim import simulate_session
from tracker.features import detect_features
from tracker.keyframe_index import KeyframeIndex, KeyframeIndexConfig, thumbnail
from tracker.tracker import Tracker, TrackerConfig, TrackerState, TrackingConfig


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    out = tmp_path_factory.mktemp("reloc") / "orbit"
    simulate_session(out, trajectory="orbit", duration_s=6.0, seed=3)
    return read_session(out)


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1))))


def test_index_ranks_the_same_view_first_and_matches_its_corners(orbit):
    index = KeyframeIndex()
    frames = [10, 60, 110, 160]
    for k, f in enumerate(frames):
        img = orbit.image(f)
        px = detect_features(img)
        index.add(k, img, np.arange(len(px)) + 1000 * k, px)
    for k, f in enumerate(frames):  # a frame next to each indexed one
        img = orbit.image(f + 2)
        assert index.candidates(img, 1) == [k]
        ids, px = index.match(k, index.frame_features(img, detect_features(img)))
        assert len(ids) >= 40 and np.all(ids // 1000 == k)
    assert thumbnail(orbit.image(10)).shape == (30, 40)
    assert abs(float(thumbnail(orbit.image(10)).mean())) < 1e-3


def test_a_view_seen_long_ago_is_found_again_on_the_existing_map(orbit):
    """Track the first 4 s, lose the view, then show frames from the first 1.3 s again (later timestamps): the
    tracker re-localises at the first of them against an early keyframe of the same map, and each pose matches the
    one tracked for that frame the first time. The re-localisation by KLT from the recent keyframes' images is
    switched off (no keyframe images kept), so only the index can find it."""
    config = TrackerConfig(tracking=TrackingConfig(relocalisation_keyframes=0))
    tracker = Tracker(orbit.camera.without_distortion(), config)
    poses = {}
    n = 120
    for i in range(n):
        r = tracker.process(orbit.image(i), float(orbit.timestamps_s[i]))
        if r.cam_from_world is not None:
            poses[i] = r.cam_from_world
    assert tracker.state is TrackerState.TRACKING
    generation = tracker.map.generation
    assert not tracker.map.recent_keyframes()
    t = float(orbit.timestamps_s[n - 1])
    # the lens sees something else for a moment (noise: nothing to track), so that tracking is lost: a blackout
    # alone is skipped frame by frame, and KLT from the last frame may then follow the jump back by itself
    rng = np.random.default_rng(0)
    for _ in range(5):
        t += 1 / 30
        lost = tracker.process(rng.integers(0, 256, orbit.image(0).shape, dtype=np.uint8), t)
    assert lost.state is TrackerState.LOST
    revisit = [r for r in range(30, 40) if r in poses]
    results = []
    for f in revisit:
        t += 1 / 30
        results.append((f, tracker.process(orbit.image(f), t)))
    f, first = results[0]
    assert first.state is TrackerState.TRACKING, first.reason
    assert "keyframe index" in first.reason
    kf = int(first.reason.split("keyframe ")[1].split()[0])
    assert tracker.map.keyframe_time(kf)[0] < 60  # one of the early keyframes
    assert tracker.map.generation == generation and not tracker.earlier_maps
    for f, r in results:
        assert r.cam_from_world is not None, (f, r.reason)
        depth = np.median(tracker.map.points_array()[1] @ poses[f][:3, :3].T + poses[f][:3, 3], axis=0)[2]
        assert _angle_deg(r.cam_from_world, poses[f]) < 1.0
        # the camera centre within 3 % of the scene depth of where it was tracked the first time
        c_now = -r.cam_from_world[:3, :3].T @ r.cam_from_world[:3, 3]
        c_then = -poses[f][:3, :3].T @ poses[f][:3, 3]
        assert np.linalg.norm(c_now - c_then) < 0.03 * depth, (f, np.linalg.norm(c_now - c_then), depth)


def test_config_is_checked():
    from slamscale.errors import InvalidInputError
    for bad in (dict(thumbnail_px=(2, 30)), dict(ratio=0.0), dict(candidates=0), dict(search_radius_px=0.0)):
        with pytest.raises(InvalidInputError):
            KeyframeIndexConfig(**bad)
