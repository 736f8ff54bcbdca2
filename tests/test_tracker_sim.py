"""The tracker on rendered sessions of the scene simulator: pure rotation is refused, a planar scene chooses the
homography, a general 3D scene the essential matrix; DFF readings get the poses of their hunts (or are rejected
when tracking was lost during the hunt)."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from slamscale.dff import DffObservation, DffSource, DffStatus
from slamscale.online_dff import DffReading, DffReadingStatus
from slamscale.sequences import read_session
from slamscale.session_sim import simulate_session
from tracker.local_mapping import BackendKind, LocalMappingConfig
from tracker.mapping_worker import MappingSpec, SynchronousMapping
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


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1))))


_READING = DffObservation(DffStatus.OK, "", 300.0, 3.0, 400.0, 0.5, DffSource.SWEEP)


def _recording_tracker(tmp_path, duration_s: float, seed: int):
    """(session, tracker, the keyframe messages it sends): an orbit session, a tracker mapping without optimisation."""
    out = tmp_path / "orbit"
    simulate_session(out, trajectory="orbit", duration_s=duration_s, seed=seed)
    seq = read_session(out)
    camera = seq.camera.without_distortion()
    sent = []

    class Recording(SynchronousMapping):
        def submit(self, message):
            sent.append(message)
            super().submit(message)

    tracker = Tracker(camera, mapping=Recording(MappingSpec(camera, LocalMappingConfig(backend=BackendKind.NONE))))
    return seq, tracker, sent


def test_readings_taken_during_the_initialisation_get_poses_in_the_new_map(tmp_path):
    """A reading locked while the tracker initialises gets a keyframe at its lock frame, placed by PnP against the
    two-view points; a hunt that began before the map existed gets its early frames' poses the same way. Both must
    agree with the ground truth's relative motion (rotation, and translation once the map's unit is removed)."""
    seq, tracker, sent = _recording_tracker(tmp_path, 3.0, 0)
    obs = _READING
    init_frame = None
    for i in range(len(seq)):
        if i == 6:
            assert tracker.state.value == "initialising", "the test needs a lock during the initialisation"
            tracker.request_keyframe(DffReading(6, obs, "sweep", measured_frames=(4, 5, 6)))
        if init_frame is not None and i == init_frame + 2:  # this hunt began before the map existed
            tracker.request_keyframe(DffReading(i, obs, "sweep", measured_frames=(init_frame - 3, init_frame - 2, i)))
        r = tracker.process(seq.image(i), float(seq.timestamps_s[i]))
        if r.init_status is InitStatus.OK:
            init_frame = i
    assert init_frame is not None and init_frame > 6
    with_reading = {m.frame_index: m for m in sent if m.dff is not None}
    assert set(with_reading) == {6, init_frame + 2}, sorted(with_reading)

    def truth_from_ref(f, ref):  # cam_f_from_cam_ref, metres
        return np.linalg.inv(seq.groundtruth_world_from_cam(f)) @ seq.groundtruth_world_from_cam(ref)

    kf0, kf1 = sent[0], sent[1]
    assert kf1.frame_index == init_frame and kf0.reference_keyframe_id == -1
    unit_m = (np.linalg.norm(truth_from_ref(init_frame, kf0.frame_index)[:3, 3])
              / np.linalg.norm(kf1.cam_from_reference[:3, 3]))

    def check(estimate, f, ref):
        truth = truth_from_ref(f, ref)
        assert _angle_deg(truth, estimate) < 0.5
        assert np.linalg.norm(estimate[:3, 3] * unit_m - truth[:3, 3]) < 0.1 * np.linalg.norm(truth[:3, 3]) + 1e-3

    placed = with_reading[6]
    assert placed.reference_keyframe_id == kf0.keyframe_id
    check(placed.cam_from_reference, 6, kf0.frame_index)
    late = with_reading[init_frame + 2]
    assert late.hunt_from_keyframe is not None and late.hunt_from_keyframe.shape == (3, 4, 4)
    for hunt_frame, hunt_from_kf in zip(late.dff.measured_frames, late.hunt_from_keyframe):
        check(hunt_from_kf, hunt_frame, late.frame_index)


def test_a_reading_whose_hunt_ran_while_tracking_was_lost_is_rejected(tmp_path):
    """An AF hunt over frames the tracker did not track (here: black frames) measured something other than the
    view of its keyframe: the reading is rejected with the reason, the keyframe is still made; a hunt over tracked
    frames goes to the mapper with its poses."""
    seq, tracker, sent = _recording_tracker(tmp_path, 4.0, 1)
    obs = _READING
    black = np.zeros_like(seq.image(0))
    for i in range(len(seq)):
        if i == 90:
            tracker.request_keyframe(DffReading(90, obs, "sweep", measured_frames=(82, 85, 90)))
        if i == 110:
            tracker.request_keyframe(DffReading(110, obs, "sweep", measured_frames=(104, 107, 110)))
        tracker.process(black if 82 <= i <= 86 else seq.image(i), float(seq.timestamps_s[i]))
    assert tracker.state.value == "tracking"
    lost = tracker.dff_records[90]
    assert lost.status is DffReadingStatus.REJECTED and "tracking was lost during the AF hunt" in lost.reason
    with_reading = {m.frame_index: m for m in sent if m.dff is not None}
    assert 90 not in with_reading and any(m.frame_index == 90 for m in sent)  # the keyframe itself was made
    assert with_reading[110].hunt_from_keyframe is not None
