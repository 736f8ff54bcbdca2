"""The tracker on 37 real TUM fr1/xyz frames: initialisation, tracking, ATE, bad input, mapper hand-off."""

from __future__ import annotations

import numpy as np
import pytest

from _tum_helpers import associate, ate_rmse_sim3, camera_positions, load_frames, read_groundtruth
from conftest import shared_path
from slamscale.errors import InvalidInputError
from tracker.local_mapping import BackendKind, LocalMappingConfig
from tracker.mapping_worker import MappingSpec, SynchronousMapping
from tracker.tracker import FrameStatus, Tracker, TrackerState
from tracker.triangulation import reprojection_px
from tracker.two_view import InitStatus

import cv2


@pytest.fixture(scope="module")
def tum():
    folder = shared_path("tum_fr1_xyz_37")
    cam, frames = load_frames(folder)
    return folder, cam, frames


@pytest.fixture(scope="module")
def run(tum):
    folder, cam, frames = tum
    cv2.setRNGSeed(0)
    tracker = Tracker(cam)
    results = [tracker.process(img, t) for t, img in frames]
    return tracker, results


def _ate(tracker, folder):
    ts, poses = tracker.trajectory()
    tg, pg = read_groundtruth(folder)
    i, j = associate(ts, tg, 0.01)
    return ate_rmse_sim3(camera_positions(poses[i]), pg[j]), len(i), poses[i], pg[j]


def test_initialises_early_and_tracks_every_later_frame(run):
    tracker, results = run
    init = [r.frame_index for r in results if r.init_status is InitStatus.OK]
    assert len(init) == 1 and init[0] < 15
    later = results[init[0]:]
    assert all(r.state is TrackerState.TRACKING and r.cam_from_world is not None for r in later)
    assert all(r.n_inliers >= 30 for r in later)
    assert sum(r.keyframe_created for r in results) >= 3
    ts, poses = tracker.trajectory()
    assert len(ts) == len(later) + 1  # plus the reference frame
    assert np.all(np.diff(ts) > 0)
    np.testing.assert_allclose(poses[:, 3], np.tile([0, 0, 0, 1.0], (len(ts), 1)))


def test_ate_below_1cm_after_sim3_alignment(run, tum):
    tracker, _ = run
    (rmse_m, scale), n, _, _ = _ate(tracker, tum[0])
    assert n >= 20
    assert rmse_m <= 0.01, f"ATE {rmse_m * 1000:.1f} mm"
    # map units: median depth 1 at initialisation, the desk is 0.6-1.2 m away
    assert 0.3 < scale < 3.0


def test_map_is_consistent(run):
    """The map points reproject onto the pixels the recent keyframes tracked them at."""
    tracker, _ = run
    m = tracker.map
    errs = []
    for kf in m.recent_keyframes():
        alive = m.is_point(kf.point_ids)
        e, _ = reprojection_px(tracker.camera.K, m.pose(kf.keyframe_id), m.positions(kf.point_ids[alive]),
                               kf.points_px[alive])
        errs.extend(e)
    assert len(errs) > 200
    assert np.median(errs) < 1.0 and np.percentile(errs, 95) < 3.0


def test_bad_frames_get_a_status_and_tracking_survives(tum):
    folder, cam, frames = tum
    tracker = Tracker(cam)
    for t, img in frames[:20]:
        tracker.process(img, t)
    assert tracker.state is TrackerState.TRACKING
    t_last = frames[19][0]
    checks = [
        (np.zeros((480, 640), np.uint8), t_last + 0.01, FrameStatus.BLANK_FRAME),
        (frames[20][1][:240, :320].copy(), t_last + 0.02, FrameStatus.WRONG_SIZE),
        (frames[20][1], t_last, FrameStatus.BAD_TIMESTAMP),
        (frames[20][1], t_last - 1.0, FrameStatus.BAD_TIMESTAMP),
        (frames[20][1], float("nan"), FrameStatus.BAD_TIMESTAMP),
        (frames[20][1].astype(np.float32), t_last + 0.03, FrameStatus.INVALID_IMAGE),
        ("not an image", t_last + 0.04, FrameStatus.INVALID_IMAGE),
    ]
    for img, t, want in checks:
        r = tracker.process(img, t)
        assert r.frame_status is want, r.reason
        assert r.cam_from_world is None and r.reason
        assert tracker.state is TrackerState.TRACKING
    # a colour frame is converted; tracking continues through the rest
    r = tracker.process(cv2.cvtColor(frames[20][1], cv2.COLOR_GRAY2BGR), frames[20][0])
    assert r.frame_status is FrameStatus.OK and r.state is TrackerState.TRACKING
    for t, img in frames[21:]:
        assert tracker.process(img, t).state is TrackerState.TRACKING


def test_sudden_jump_is_lost_or_tracked_then_recovers(tum):
    """Skip 15 frames at once (~0.15 m of motion): never a crash, and the tracker ends up TRACKING again."""
    folder, cam, frames = tum
    tracker = Tracker(cam)
    for t, img in frames[:18]:
        tracker.process(img, t)
    r = tracker.process(frames[34][1], frames[34][0])
    assert r.state in (TrackerState.TRACKING, TrackerState.LOST)
    for t, img in frames[35:]:
        r = tracker.process(img, t)
    # whether it re-localised or not, a foreign frame (noise) must not be "tracked"
    noise = np.random.default_rng(0).integers(0, 256, (480, 640), dtype=np.uint8)
    r2 = tracker.process(noise, frames[-1][0] + 0.5)
    assert r2.state is TrackerState.LOST and r2.cam_from_world is None
    # the camera is back where it was: re-localisation against the recent keyframes brings it back to TRACKING
    r3 = tracker.process(frames[-1][1], frames[-1][0] + 0.6)
    assert r3.state is TrackerState.TRACKING and "re-localised" in r3.reason
    np.testing.assert_allclose(r3.cam_from_world[:3, 3], r.cam_from_world[:3, 3], atol=0.02)
    assert tracker.process(frames[-2][1], frames[-1][0] + 0.63).state is TrackerState.TRACKING


class RecordingMapping(SynchronousMapping):
    """The deterministic transport (no optimisation), recording the messages and updates that cross it."""

    def __init__(self, camera):
        super().__init__(MappingSpec(camera, LocalMappingConfig(backend=BackendKind.NONE)))
        self.messages, self.updates = [], []

    def submit(self, message):
        self.messages.append(message)
        super().submit(message)

    def poll(self):
        out = super().poll()
        self.updates.extend(out)
        return out


def test_keyframes_go_to_the_mapper_and_its_points_come_back(tum):
    folder, cam, frames = tum
    mapping = RecordingMapping(cam)
    tracker = Tracker(cam, mapping=mapping)
    for t, img in frames:
        tracker.process(img, t)
    kf_ids = [m.keyframe_id for m in mapping.messages]
    assert kf_ids == tracker.map.keyframe_ids and len(kf_ids) >= 3
    assert mapping.messages[0].reference_keyframe_id == -1 and mapping.messages[1].new_points_world is not None
    for msg in mapping.messages[1:]:  # each keyframe is sent relative to a keyframe sent before it
        assert msg.reference_keyframe_id in kf_ids[:kf_ids.index(msg.keyframe_id)]
    made = {int(i) for u in mapping.updates for i in u.point_ids}
    init_ids = set(mapping.messages[1].new_points_world[0].tolist())
    pids, positions = tracker.map.points_array()
    assert set(pids.tolist()) <= made | init_ids and len(made - init_ids) > 50  # the mapper triangulated new points
    last = {}
    for u in mapping.updates:
        last.update(zip(u.point_ids.tolist(), u.points_world))
    for pid, X in zip(pids.tolist(), positions):  # the tracker holds the mapper's latest positions
        if pid in last:
            np.testing.assert_allclose(X, last[pid])
    versions = [u.version for u in mapping.updates]
    assert versions == sorted(versions) and len(set(versions)) == len(versions)


def test_distorted_camera_rejected(tum):
    from _tum_helpers import read_camera_yaml

    with pytest.raises(InvalidInputError, match="undistort"):
        Tracker(read_camera_yaml(tum[0] / "camera.yaml"))


def test_reinitialisation_keeps_the_earlier_map(tum):
    """Lost for longer than ``reinitialise_after_lost_frames``: the map is set aside with its trajectory and points
    (an EarlierMap, never dropped) and a new map initialises on the frames that follow."""
    from dataclasses import replace

    from tracker.tracker import TrackerConfig

    folder, cam, frames = tum
    config = TrackerConfig()
    config = replace(config, tracking=replace(config.tracking, reinitialise_after_lost_frames=3))
    tracker = Tracker(cam, config)
    for t, img in frames[:20]:
        tracker.process(img, t)
    assert tracker.state is TrackerState.TRACKING
    ts_before, poses_before = tracker.trajectory()
    points_before = len(tracker.map.points_array()[1])
    rng = np.random.default_rng(0)
    t0 = frames[19][0]
    states = [tracker.process(rng.integers(0, 256, (480, 640), dtype=np.uint8), t0 + 0.01 * (k + 1)).state
              for k in range(3)]
    assert states[:2] == [TrackerState.LOST] * 2 and states[2] is TrackerState.INITIALISING  # the 3rd lost frame
    (earlier,) = tracker.earlier_maps
    assert earlier.lost_at_frame == 20 and earlier.n_keyframes >= 2
    np.testing.assert_array_equal(earlier.timestamps_s, ts_before)
    np.testing.assert_allclose(earlier.cam_from_world, poses_before)
    assert len(earlier.points_world) == points_before > 0
    assert len(tracker.trajectory()[0]) == 0  # the new map starts empty
    for t, img in frames[20:]:
        tracker.process(img, t + 1.0)
    assert tracker.state is TrackerState.TRACKING and len(tracker.earlier_maps) == 1


class LaggingMapping(SynchronousMapping):
    """A mapper that is always behind: ``poll`` hands out nothing, ``wait`` everything it holds."""

    def poll(self):
        return []

    def wait(self, timeout_s):
        return super().poll()


def test_playback_waits_for_a_mapper_that_is_behind(tum):
    folder, cam, frames = tum
    tracker = Tracker(cam, mapping=LaggingMapping(MappingSpec(cam, LocalMappingConfig(backend=BackendKind.NONE))))
    for t, img in frames[:20]:
        tracker.process(img, t)
    before = tracker.mapping_stats
    assert before.keyframes_sent >= 2 and before.updates_applied == 0  # nothing came back while tracking
    assert tracker.wait_for_mapper(0, timeout_s=5.0) > 0
    after = tracker.mapping_stats
    assert after.updates_applied > 0 and tracker.wait_for_mapper(0, timeout_s=0.1) == 0
