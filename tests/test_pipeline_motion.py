"""The hunt-to-keyframe motion correction of a DFF reading (tracker.pipeline._DffMapper)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slamscale.camera import PinholeCamera
from slamscale.dff import DffObservation, DffSource, DffStatus
from tracker.interfaces import KeyframeData, NullMapper
from tracker.pipeline import DffUse, _DffMapper

CAM = PinholeCamera(640, 480, 600.0, 600.0, 319.5, 239.5)
ROI = (240.0, 180.0, 160.0, 120.0)


def _pose_at_z(z: float) -> np.ndarray:
    """cam_from_world of a camera on the world z axis at -z looking along +z (the plane z=0 is z away)."""
    T = np.eye(4)
    T[2, 3] = z
    return T


def _setup(z_hunt: tuple[float, float, float], z_key: float, epoch_ok: bool = True):
    rng = np.random.default_rng(0)
    px = np.column_stack([rng.uniform(250, 390, 40), rng.uniform(190, 290, 40)])
    points = {i: p for i, p in enumerate(CAM.unproject(px, z_key) - np.array([0, 0, z_key]))}  # plane z = 0
    mapper = _DffMapper(NullMapper(), CAM, None, 0.005, ROI, 3)
    for frame, z in zip((10, 11, 12), z_hunt):
        mapper.frame_poses[frame] = (0 if epoch_ok else 1, _pose_at_z(z))
    obs = DffObservation(DffStatus.OK, "", 200.0, 2.0, 400.0, 0.5, DffSource.SWEEP)
    use = DffUse(14, obs, "test", measured_frames=(10, 11, 12))
    kf = KeyframeData(3, 14, 1.0, _pose_at_z(z_key), {i: (0.0, 0.0) for i in points})
    return mapper, use, kf, points


def test_reading_follows_the_camera_from_the_hunt_to_the_keyframe():
    # the hunt saw the plane at 1.00 map units (mid sample); the keyframe is 5 % closer
    mapper, use, kf, points = _setup((1.01, 1.00, 0.99), 0.95)
    out = mapper._motion_corrected(use, kf, points)
    assert out.motion_correction == pytest.approx(0.95, rel=1e-9)
    assert out.observation.distance_mm == pytest.approx(190.0, rel=1e-9)
    # the 2 % depth change across the hunt widens the sigma: 0.95 * hypot(2, 200 * 0.0202 / sqrt 12)
    spread = abs(0.99 / 1.01 - 1) / math.sqrt(12)
    assert out.observation.sigma_mm == pytest.approx(math.hypot(2.0 * 0.95, 190.0 * spread), rel=1e-6)


def test_no_correction_across_a_change_of_map_unit_or_without_poses():
    mapper, use, kf, points = _setup((1.0, 1.0, 1.0), 0.9, epoch_ok=False)
    assert mapper._motion_corrected(use, kf, points) is use
    mapper, use, kf, points = _setup((1.0, 1.0, 1.0), 0.9)
    del mapper.frame_poses[11]
    assert mapper._motion_corrected(use, kf, points) is use


def test_measured_frames_of_a_sweep_and_of_an_af_lock():
    from slamscale.focus_events import FocusLockEvent
    from tracker.pipeline import _measured_frames

    # coarse 300 -> 396 by 32, then fine steps back down by 8, then the lock frame at 388 (frame 20)
    positions = (300.0, 332.0, 364.0, 396.0, 388.0, 380.0, 372.0, 388.0)
    foms = (1.0, 2.0, 3.0, 3.9, 4.2, 3.8, 3.1, 4.1)
    event = FocusLockEvent(20, 0.7, 388.0, positions, foms)
    sweep = DffObservation(DffStatus.OK, "", 200.0, 2.0, 388.0, 0.5, DffSource.SWEEP)
    first, ref, last = _measured_frames(event, sweep, 20)
    assert first <= ref <= last <= 19 and last - first >= 2
    lock = DffObservation(DffStatus.OK, "", 200.0, 2.0, 388.0, 0.5, DffSource.AF_LOCK)
    # the AF chose 388 from the sample at hunt index 4 (frame 20 - 8 + 1 + 4 = 17); the whole hunt is its basis
    assert _measured_frames(event, lock, 20) == (13, 17, 19)
