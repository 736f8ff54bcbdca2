"""The tracker on 37 real TUM fr1/xyz frames: initialisation, tracking, ATE, bad input, mapper hand-off."""

from __future__ import annotations

import numpy as np
import pytest

from _tum_helpers import associate, ate_rmse_sim3, camera_positions, load_frames, read_groundtruth
from conftest import shared_path
from slamscale.errors import InvalidInputError
from tracker.interfaces import MapperState, NullMapper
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
    tracker, _ = run
    m = tracker.map
    kf_ids, pids, px = m.observations()
    assert len(pids) > 200 and set(kf_ids) <= set(m.keyframes) and set(pids) <= set(m.points)
    errs = []
    for k, p, xy in zip(kf_ids, pids, px):
        e, _ = reprojection_px(tracker.camera.K, m.keyframes[k].cam_from_world,
                               m.points[p].position_world[None], xy[None])
        errs.append(e[0])
    assert np.median(errs) < 1.0 and np.percentile(errs, 95) < 3.0
    assert all(len(p.observations) >= 2 for p in m.points.values())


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


class RecordingMapper(NullMapper):
    """A mapper that records the hand-off and 'optimises' by nudging every point, to check adoption."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def add_keyframe(self, keyframe, new_points=(), metric_observations=()):
        self.calls.append((keyframe, list(new_points)))
        state = super().add_keyframe(keyframe, new_points, metric_observations)
        self._points = {k: v + 1e-3 for k, v in self._points.items()}
        return MapperState(state.cam_from_world, dict(self._points))


def test_keyframes_and_points_go_to_the_mapper_and_come_back(tum):
    folder, cam, frames = tum
    mapper = RecordingMapper()
    tracker = Tracker(cam, mapper=mapper)
    for t, img in frames:
        tracker.process(img, t)
    kf_ids = [kf.keyframe_id for kf, _ in mapper.calls]
    assert kf_ids == sorted(tracker.map.keyframes) and len(kf_ids) >= 3
    sent = [p.point_id for _, pts in mapper.calls for p in pts]
    assert len(sent) == len(set(sent)) and set(tracker.map.points) <= set(sent)
    for kf, _ in mapper.calls:  # every observation refers to a point the mapper already knows
        assert set(kf.observations) <= set(sent)
    pid = next(iter(tracker.map.points))
    np.testing.assert_allclose(tracker.map.points[pid].position_world, mapper.state().points_world[pid])


def test_distorted_camera_rejected(tum):
    from _tum_helpers import read_camera_yaml

    with pytest.raises(InvalidInputError, match="undistort"):
        Tracker(read_camera_yaml(tum[0] / "camera.yaml"))
