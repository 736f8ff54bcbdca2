"""slamscale.online_dff: the host-agnostic online DFF (motion correction, measured frames, attaching a reading)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slamscale.camera import PinholeCamera
from slamscale.dff import DffObservation, DffSource, DffStatus
from slamscale.focus import Roi
from slamscale.lens import ThinLens
from slamscale.online_dff import DffReading, DffReadingStatus, attach_reading, measured_frames, motion_corrected

CAM = PinholeCamera(640, 480, 600.0, 600.0, 319.5, 239.5)
ROI = Roi(240, 180, 160, 120)


def _pose_at_z(z: float) -> np.ndarray:
    """cam_from_world of a camera on the world z axis at -z looking along +z (the plane z=0 is z away)."""
    T = np.eye(4)
    T[2, 3] = z
    return T


def _setup(z_hunt: tuple[float, float, float], z_key: float, distance_mm: float = 200.0):
    rng = np.random.default_rng(0)
    px = np.column_stack([rng.uniform(250, 390, 40), rng.uniform(190, 290, 40)])
    points = CAM.unproject(px, z_key) - np.array([0, 0, z_key])  # on the plane z = 0
    obs = DffObservation(DffStatus.OK, "", distance_mm, 2.0, 400.0, 0.5, DffSource.SWEEP)
    reading = DffReading(14, obs, "test", measured_frames=(10, 11, 12))
    hunt = [_pose_at_z(z) for z in z_hunt]
    return reading, _pose_at_z(z_key), points, hunt


def test_reading_follows_the_camera_from_the_hunt_to_the_keyframe():
    # the hunt saw the plane at 1.00 map units (mid sample); the keyframe is 5 % closer
    reading, pose, points, hunt = _setup((1.01, 1.00, 0.99), 0.95)
    out = motion_corrected(reading, pose, points, hunt, CAM, ROI, 3)
    assert out.motion_correction == pytest.approx(0.95, rel=1e-9)
    assert out.observation.distance_mm == pytest.approx(190.0, rel=1e-9)
    # the 2 % depth change across the hunt widens the sigma: 0.95 * hypot(2, 200 * 0.0202 / sqrt 12)
    spread = abs(0.99 / 1.01 - 1) / math.sqrt(12)
    assert out.observation.sigma_mm == pytest.approx(math.hypot(2.0 * 0.95, 190.0 * spread), rel=1e-6)


def test_no_correction_without_hunt_poses_or_points_in_the_window_says_why():
    reading, pose, points, hunt = _setup((1.0, 1.0, 1.0), 0.9)
    cases = {"no poses": (points, None), "fewer than min_points": (points[:2], hunt),
             "no points": (np.zeros((0, 3)), hunt)}
    for case, (pts, poses) in cases.items():
        out = motion_corrected(reading, pose, pts, poses, CAM, ROI, 3)
        assert out.observation == reading.observation and out.motion_correction == 1.0, case
        assert "not motion-corrected" in out.how and out.how.startswith(reading.how), case
    assert "have no poses" in motion_corrected(reading, pose, points, None, CAM, ROI, 3).how


def test_attach_uses_the_focused_points_and_rejects_instead_of_raising():
    lens = ThinLens(5.2, 2.8)
    reading, pose, points, hunt = _setup((0.2, 0.2, 0.2), 0.2)
    ids = np.arange(len(points))
    used = attach_reading(reading, keyframe_id=3, cam_from_world=pose, point_ids=ids, points_world=points,
                          camera=CAM, roi_px=ROI, lens=lens, coc_mm=0.005, hunt_cam_from_world=hunt)
    assert used.reading.status is DffReadingStatus.USED and used.observation is not None
    assert used.reading.keyframe_id == 3 and used.reading.n_points == len(used.observation.point_ids) >= 3
    # focused beyond the hyperfocal distance (about 1.9 m for this lens): a rejected reading, not an exception
    far, _, _, _ = _setup((2.0, 2.0, 2.0), 2.0, distance_mm=5000.0)
    out = attach_reading(far, keyframe_id=4, cam_from_world=pose, point_ids=ids, points_world=points, camera=CAM,
                         roi_px=ROI, lens=lens, coc_mm=0.005)
    assert out.reading.status is DffReadingStatus.REJECTED and "hyperfocal" in out.reading.reason
    assert out.observation is None
    # no point in the AF window
    out = attach_reading(reading, keyframe_id=5, cam_from_world=pose, point_ids=ids[:0], points_world=points[:0],
                         camera=CAM, roi_px=ROI, lens=lens, coc_mm=0.005)
    assert out.reading.status is DffReadingStatus.REJECTED and "no_points_in_roi" in out.reading.reason
    # a reading that is not pending is returned as it is
    assert attach_reading(out.reading, keyframe_id=6, cam_from_world=pose, point_ids=ids, points_world=points,
                          camera=CAM, roi_px=ROI, lens=lens, coc_mm=0.005).reading is out.reading


def test_measured_frames_of_a_sweep_and_of_an_af_lock():
    from slamscale.focus_events import FocusLockEvent

    # coarse 300 -> 396 by 32, then fine steps back down by 8, then the lock frame at 388 (frame 20)
    positions = (300.0, 332.0, 364.0, 396.0, 388.0, 380.0, 372.0, 388.0)
    foms = (1.0, 2.0, 3.0, 3.9, 4.2, 3.8, 3.1, 4.1)
    event = FocusLockEvent(20, 0.7, 388.0, positions, foms)
    sweep = DffObservation(DffStatus.OK, "", 200.0, 2.0, 388.0, 0.5, DffSource.SWEEP)
    first, ref, last = measured_frames(event, sweep)
    assert first <= ref <= last <= 19 and last - first >= 2
    lock = DffObservation(DffStatus.OK, "", 200.0, 2.0, 388.0, 0.5, DffSource.AF_LOCK)
    # the AF chose 388 from the sample at hunt index 4 (frame 20 - 8 + 1 + 4 = 17); the whole hunt is its basis
    assert measured_frames(event, lock) == (13, 17, 19)
