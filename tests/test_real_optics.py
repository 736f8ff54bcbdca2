"""Real optics from ../shared/data: the webcam sweep (region peaks, refusals, focus breathing) and the DSLR focal
stacks (each object's peak at its own plane, in the right order). Regions and planes as in benchmarks.real_optics,
which reports the numbers."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.real_optics import DSLR_STACKS, WEBCAM_GRID, dslr_stack
from conftest import shared_path
from slamscale.breathing import measure_breathing
from slamscale.sweep import PeakStatus
from slamscale.sweep_io import read_sweep_dir
from slamscale.sweep_regions import region_peaks


@pytest.fixture(scope="module")
def webcam():
    return read_sweep_dir(shared_path("webcam_focus_sweep_v4l2"))


def test_webcam_regions_near_have_sub_step_peaks_far_are_refused(webcam):
    cells = {(c.row, c.col): c.peak for c in region_peaks(webcam.frames, webcam.lens_positions, *WEBCAM_GRID)}
    rows, cols = WEBCAM_GRID
    # top row: curtain and window, beyond what the lens focuses: the maximum is at focus 0 or on the flat stretch
    # where the lens does not move yet (0..35) -- no peak
    for c in range(cols):
        assert cells[(0, c)].status is PeakStatus.PEAK_AT_EDGE, cells[(0, c)].reason
    # the table top, book, note and sponge (bottom half): peaks inside the range with sub-step sigma
    for r in (2, 3):
        for c in range(cols):
            peak = cells[(r, c)]
            assert peak.ok, peak.reason
            assert 40.0 < peak.peak_position < 100.0 and peak.peak_sigma < 0.5 * 5.0
    # the front of the table (bottom row) is nearer than the book behind the note (row 2, left): larger focus values
    assert cells[(3, 0)].peak_position > cells[(2, 0)].peak_position


def test_webcam_focus_breathing_from_the_frames(webcam):
    positions = webcam.lens_positions
    pick = [int(np.flatnonzero(positions == p)[0]) for p in (0, 20, 65, 120, 200)]
    b = measure_breathing([webcam.frames[i] for i in pick], positions[pick])
    assert b.ok.all()
    m = dict(zip(positions[pick].tolist(), b.magnification.tolist()))
    assert abs(m[20.0] - 1.0) < 0.002  # the lens has not moved yet
    # the data's README: about 1 % at 65 and 2 % at 120 (near focus magnifies)
    assert 0.007 < m[65.0] - 1.0 < 0.013 and 0.017 < m[120.0] - 1.0 < 0.024
    assert m[200.0] > m[120.0]


@pytest.mark.parametrize("name", DSLR_STACKS)
def test_dslr_objects_peak_at_their_own_plane_in_the_right_order(name):
    shared_path("dslr_focal_stacks", name)
    result = dslr_stack(name)
    assert result["order_right"]
    for obj, o in result["objects"].items():
        assert o["nearer_own_plane_than_other"], (obj, o)
        if o["stated_plane_mm"] == -50.0:  # at the first plane: the curve's maximum is there, and no sub-step peak
            assert o["sampled_max_plane_mm"] == -50.0 and o["status"] == "peak_at_edge"
        else:
            assert o["status"] == "ok" and o["peak_plane_mm"] > 0.0
