"""The synthetic-focus sequence decorator: an AF hunt and lock synthesized from real depth (TUM fr1/xyz excerpt)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slamscale.camera import PinholeCamera
from slamscale.camera_api import AfState, FocusSource, FocusUnit
from slamscale.errors import InvalidInputError
from slamscale.focus_events import AfLockDetector
from slamscale.sequences import read_tum_rgbd
from slamscale.sequences.base import Sequence
from slamscale.sim.cameras import nokia_n900
from slamscale.sim.keyframe_focus import KeyframeFocusStatus, contrast_weighted_distance_mm
from slamscale.sim.synthetic_focus import SyntheticFocusConfig, SyntheticFocusSequence, with_synthetic_focus
from tests.conftest import shared_path

ON = SyntheticFocusConfig(enabled=True, lock_noise_units=0.0)


@pytest.fixture(scope="module")
def tum():
    return read_tum_rgbd(shared_path("tum_fr1_xyz_37"))


class _Flat(Sequence):
    """Five grey frames with a constant depth map (or none)."""

    def __init__(self, depth_m: float | None) -> None:
        super().__init__()
        self.name, self.camera = "flat", PinholeCamera(64, 48, 60.0, 60.0, 31.5, 23.5)
        self._depth = depth_m

    @property
    def timestamps_s(self) -> np.ndarray:
        return np.arange(5) / 30.0

    def _read(self, index: int, grey: bool) -> np.ndarray:
        return np.full((48, 64), 128, np.uint8)

    def depth_m(self, index: int):
        self._check_index(index)
        return None if self._depth is None else np.full((48, 64), self._depth)

    @property
    def has_depth(self) -> bool:
        return self._depth is not None


def test_disabled_is_the_sequence_itself_and_no_depth_is_refused(tum):
    assert with_synthetic_focus(tum, SyntheticFocusConfig()) is tum
    with pytest.raises(InvalidInputError, match="depth maps"):
        with_synthetic_focus(_Flat(None), ON)


@pytest.mark.parametrize("bad", [dict(start_frame=-1), dict(roi_fraction=0.0), dict(lock_noise_units=math.nan),
                                 dict(module="n9000")])
def test_config_refuses_bad_values(bad):
    with pytest.raises(InvalidInputError):
        SyntheticFocusConfig(enabled=True, **bad)


def test_a_hunt_then_a_lock_on_the_real_depth(tum):
    seq = with_synthetic_focus(tum, ON)
    lock = seq.lock
    assert lock.status is KeyframeFocusStatus.OK and lock.start_frame == 0
    n = len(lock.hunt_positions)
    assert lock.lock_frame == n >= 5  # coarse steps, fine steps, the move to the lock: one frame each
    states = [None if seq.focus(i) is None else seq.focus(i).af_state for i in range(len(seq))]
    assert states[:n] == [AfState.SCANNING] * n and set(states[n:]) == {AfState.LOCKED}
    reading = seq.focus(lock.lock_frame)
    assert reading.unit is FocusUnit.MOTOR_COUNT and reading.source is FocusSource.SIMULATOR
    assert reading.timestamp_s == tum.timestamps_s[lock.lock_frame]
    # the lock focuses the contrast-weighted AF-window depth of the hunt's last frame (noise-free here); the published
    # first-order map reads it as u - f (the module's docstring), within 0.1 % at ~1.2 m
    last = lock.lock_frame - 1
    true_mm = contrast_weighted_distance_mm(tum.image(last), tum.depth_m(last), seq.roi, math.nan)
    assert lock.true_distance_mm == pytest.approx(true_mm)
    read_mm = seq.focus_setup.calibration.object_distance_mm(reading.value)
    assert read_mm == pytest.approx(true_mm - nokia_n900().focal_length_mm, rel=1e-3)
    # one lock event for a host's detector, at the lock frame, with the hunt's positions
    detector = AfLockDetector()
    events = [e for i in range(len(seq)) if (e := detector.feed(i, float(seq.timestamps_s[i]), seq.focus(i)))]
    assert [e.frame_index for e in events] == [lock.lock_frame]
    assert events[0].hunt_positions[:-1] == lock.hunt_positions and all(seq.focus_fom(i) is None for i in range(9))


def test_everything_else_is_the_recording(tum):
    seq = with_synthetic_focus(tum, ON)
    assert isinstance(seq, SyntheticFocusSequence) and len(seq) == len(tum) and seq.name == tum.name
    np.testing.assert_array_equal(seq.timestamps_s, tum.timestamps_s)
    np.testing.assert_array_equal(seq.image(3), tum.image(3))
    np.testing.assert_array_equal(seq.image(3, grey=False, undistort=False), tum.image(3, grey=False, undistort=False))
    np.testing.assert_array_equal(seq.depth_m(3), tum.depth_m(3))
    assert seq.groundtruth is tum.groundtruth and seq.camera == tum.camera and seq.has_depth


def test_the_focus_setup_says_the_readings_are_synthesized(tum):
    setup = with_synthetic_focus(tum, ON).focus_setup
    assert "synthesized" in setup.synthesized and "1171 mm" in setup.synthesized
    assert setup.calibration == nokia_n900().published_calibration() and setup.calibration_sigma == 0.0
    assert setup.af_roi is not None and not tum.focus_setup.synthesized


def test_the_noise_is_seeded(tum):
    a = with_synthetic_focus(tum, SyntheticFocusConfig(enabled=True, seed=3)).lock.lock_position
    b = with_synthetic_focus(tum, SyntheticFocusConfig(enabled=True, seed=3)).lock.lock_position
    c = with_synthetic_focus(tum, SyntheticFocusConfig(enabled=True, seed=4)).lock.lock_position
    assert a == b != c


def test_no_lock_is_a_status_with_a_reason(tum):
    late = with_synthetic_focus(tum, SyntheticFocusConfig(enabled=True, start_frame=len(tum) - 3))
    assert late.lock.status is not KeyframeFocusStatus.OK and "ends during the AF hunt" in late.lock.reason
    assert late.focus(len(tum) - 1).af_state is AfState.SCANNING and "no AF lock" in late.focus_setup.synthesized
    flat = with_synthetic_focus(_Flat(0.0), ON)  # a depth map without a valid reading
    assert flat.lock.status is KeyframeFocusStatus.NO_VALID_DEPTH and flat.focus(0) is None
