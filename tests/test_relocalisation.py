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


def test_a_lost_tracker_follows_its_tracks_and_resumes_from_them(orbit):
    """A tracker lost for lack of map points (a mapper late with the points of a fast motion's keyframes) keeps
    following its tracks frame to frame, and resumes from them as soon as enough of them are points: the frame is
    placed where it was tracked before, and the candidates stay tracks (the mapper's points for them still come).
    The re-localisation against the recent keyframes' images and the index is switched off (no keyframe images,
    an empty index), so only the followed tracks can place the frame. (The deterministic reproduction on the
    rendered 300 s session: ``benchmarks.mapper_stall``.)"""
    camera = orbit.camera.without_distortion()
    reference = Tracker(camera, TrackerConfig())
    poses = [reference.process(orbit.image(i), float(orbit.timestamps_s[i])).cam_from_world for i in range(80)]
    tracker = Tracker(camera, TrackerConfig(tracking=TrackingConfig(relocalisation_keyframes=0)))
    for i in range(70):
        tracker.process(orbit.image(i), float(orbit.timestamps_s[i]))
    assert tracker._state is TrackerState.TRACKING
    n_tracks = len(tracker._tracks)
    tracker._index, tracker._index_due = tracker._new_index(), None  # nothing to re-localise against but the tracks
    tracker._lose(orbit.image(69), float(orbit.timestamps_s[69]), "lost in a test")
    assert tracker._state is TrackerState.LOST and len(tracker._following) == n_tracks
    r = tracker.process(orbit.image(70), float(orbit.timestamps_s[70]))
    assert r.state is TrackerState.TRACKING and r.reason.startswith("re-localised by the tracks followed"), r.reason
    assert len(tracker._tracks) > r.n_inliers  # the candidates too
    for i in range(71, 80):
        r = tracker.process(orbit.image(i), float(orbit.timestamps_s[i]))
        assert r.state is TrackerState.TRACKING
    c = lambda T: -T[:3, :3].T @ T[:3, 3]  # noqa: E731
    scale = np.linalg.norm(c(poses[79]) - c(poses[20])) or 1.0
    assert np.linalg.norm(c(r.cam_from_world) - c(poses[79])) < 0.02 * scale
    assert _angle_deg(r.cam_from_world, poses[79]) < 0.5


def test_the_following_stops_when_too_few_tracks_are_left(orbit):
    camera = orbit.camera.without_distortion()
    tracker = Tracker(camera, TrackerConfig(tracking=TrackingConfig(relocalisation_keyframes=0)))
    for i in range(60):
        tracker.process(orbit.image(i), float(orbit.timestamps_s[i]))
    tracker._index, tracker._index_due = tracker._new_index(), None
    tracker._lose(orbit.image(59), float(orbit.timestamps_s[59]), "lost in a test")
    assert len(tracker._following) > 0
    noise = np.random.default_rng(0).integers(0, 256, orbit.image(0).shape, dtype=np.uint8)
    r = tracker.process(noise, float(orbit.timestamps_s[60]))  # nothing of the view: KLT keeps no track
    assert r.state is TrackerState.LOST and len(tracker._following) == 0


def test_the_recent_keyframes_keep_their_candidate_tracks(orbit):
    """A recent keyframe keeps every track it had, the candidates too: when the mapper's points for them arrive
    after the tracker was lost, the re-localisation against that keyframe's image can use them."""
    tracker = Tracker(orbit.camera.without_distortion(), TrackerConfig())
    kept = []
    original = tracker.map.set_keyframe_points

    def record(kf, ids, px):
        kept.append((len(ids), int(tracker.map.is_point(ids).sum()), len(tracker._tracks)))
        original(kf, ids, px)

    tracker.map.set_keyframe_points = record
    for i in range(60):
        tracker.process(orbit.image(i), float(orbit.timestamps_s[i]))
    assert len(kept) > 3
    n_ids, n_points, n_tracks = np.array(kept[2:]).T  # (the initialisation's keyframes apart: all points)
    assert np.all(n_ids == n_tracks) and np.all(n_points < n_ids)
