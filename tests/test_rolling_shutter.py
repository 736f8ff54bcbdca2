"""The rolling-shutter correction (TrackerConfig.rolling_shutter_readout_s): tracks carry their image velocity, the
pixels that go to the geometry are moved to the centre row's time, and on the real TUM frames (a Kinect v1, rolling
shutter) the correction brings the mapped trajectory's ATE under that of the uncorrected one."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from _tum_helpers import associate, ate_rmse_sim3, camera_positions, load_frames, read_groundtruth
from conftest import shared_path
from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from tracker.local_mapping import BackendKind, LocalMappingConfig
from tracker.mapping_worker import MappingSpec, SynchronousMapping
from tracker.tracker import Tracker, TrackerConfig
from tracker.tracks import Tracks


def test_tracks_carry_the_velocity_of_their_last_step_and_of_their_first():
    t = Tracks.new(np.array([[10.0, 20.0], [30.0, 40.0]]), np.array([1, 2]), velocity_px_s=(5.0, 0.0))
    np.testing.assert_allclose(t.velocity_px_s, [[5, 0], [5, 0]])  # a new track: the others' median until it moves
    t = t.moved(np.array([[11.0, 20.0], [30.0, 42.0]]), 0.1)
    np.testing.assert_allclose(t.velocity_px_s, [[10, 0], [0, 20]])
    t = t.moved(np.array([[13.0, 20.0], [30.0, 42.0]]), 0.1).select(np.array([True, False]))
    np.testing.assert_allclose(t.velocity_px_s, [[20, 0]])
    np.testing.assert_allclose(t.origin_velocity_px_s, [[10, 0]])  # the velocity at origin_px
    assert t.steps.tolist() == [2]
    assert t.moved(np.array([[14.0, 20.0]])).steps.tolist() == [2]  # no time step: velocity unknown, kept


def test_a_row_below_the_centre_is_moved_back_along_the_motion_by_its_delay():
    cam = PinholeCamera(640, 480, 500.0, 500.0, 319.5, 239.5)
    tracker = Tracker(cam, TrackerConfig(rolling_shutter_readout_s=0.03))
    px = np.array([[100.0, 239.5], [100.0, 479.5], [100.0, -0.5]])
    v = np.tile([200.0, -50.0], (3, 1))
    # the bottom row is exposed 15 ms after the centre row: 3 px right, 0.75 px up since then
    np.testing.assert_allclose(tracker._geometric_px(px, v), [[100, 239.5], [97, 480.25], [103, -1.25]])
    assert tracker._geometric_px(px, v) is not px
    global_shutter = Tracker(cam, TrackerConfig())
    assert global_shutter._geometric_px(px, v) is px


@pytest.mark.parametrize("bad", [-0.01, 1.0, float("nan")])
def test_a_readout_out_of_range_is_refused(bad):
    with pytest.raises(InvalidInputError, match="rolling_shutter_readout_s"):
        TrackerConfig(rolling_shutter_readout_s=bad)


def _tum_ate(readout_s: float) -> float:
    folder = shared_path("tum_fr1_xyz_37")
    cam, frames = load_frames(folder)
    cv2.setRNGSeed(0)
    tracker = Tracker(cam, replace(TrackerConfig(), rolling_shutter_readout_s=readout_s),
                      SynchronousMapping(MappingSpec(cam, LocalMappingConfig(backend=BackendKind.INCREMENTAL))))
    for t, img in frames:
        tracker.process(img, t)
    tracker.finish()
    ts, poses = tracker.trajectory()
    tg, pg = read_groundtruth(folder)
    i, j = associate(ts, tg, 0.01)
    return ate_rmse_sim3(camera_positions(poses[i]), pg[j])[0]


def test_on_the_real_kinect_frames_the_correction_lowers_the_mapped_ate():
    """With 25 ms (the readout at which the graph's median reprojection error is smallest on these frames,
    benchmarks.rolling_shutter: a calibration without ground truth, on the same frames) the iSAM2 trajectory's ATE
    falls from ~5.3 mm to under 3.5 mm; with 10 ms, well short of that, it falls too: the gain does not hinge on
    the exact value."""
    without, with_25, with_10 = _tum_ate(0.0), _tum_ate(0.025), _tum_ate(0.010)
    assert without > 0.0045
    assert with_25 < 0.0035 and with_25 < 0.7 * without, (without, with_25)
    assert with_10 < without, (without, with_10)
