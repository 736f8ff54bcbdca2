"""KITTI odometry reader: the real excerpts in ../shared/data and malformed folders."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_path
from slamscale.errors import DataFormatError
from slamscale.sequences import open_sequence, read_kitti

EXCERPTS = {"a": (1226, 370, 707.0912, 59.9), "b": (1241, 376, 718.856, 51.8)}


@pytest.mark.parametrize("name", EXCERPTS)
def test_real_kitti_excerpt(name):
    seq = open_sequence(shared_path("kitti_odometry_2x51", name))
    width, height, fx, path_m = EXCERPTS[name]
    assert type(seq).__name__ == "KittiSequence" and len(seq) == 51
    assert (seq.camera.width_px, seq.camera.height_px, seq.camera.fx_px) == (width, height, fx)
    assert not seq.camera.has_distortion
    np.testing.assert_allclose(np.diff(seq.timestamps_s), 0.1)  # no times.txt: KITTI's 10 Hz
    assert seq.image(50).shape == (height, width)
    gt = seq.groundtruth
    np.testing.assert_allclose(gt.world_from_cam()[0], np.eye(4), atol=1e-6)
    assert gt.path_length_m() == pytest.approx(path_m, abs=0.05)
    assert seq.focus(0) is None and "no focus" in seq.focus_setup.no_calibration_reason


def _folder(tmp_path, calib="P0: 700 0 300 0 0 700 200 0 0 0 1 0\n", poses=2, frames=2):
    import cv2

    (tmp_path / "image_0").mkdir()
    for i in range(frames):
        cv2.imwrite(str(tmp_path / "image_0" / f"{i:06d}.png"), np.zeros((40, 60), np.uint8))
    (tmp_path / "calib.txt").write_text(calib)
    (tmp_path / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * poses)
    return tmp_path


def test_kitti_minimal_folder_reads(tmp_path):
    seq = read_kitti(_folder(tmp_path))
    assert (seq.camera.fx_px, seq.camera.cx_px, seq.camera.cy_px) == (700.0, 300.0, 200.0)


@pytest.mark.parametrize("kwargs, message", [
    ({"calib": ""}, "empty calibration"),
    ({"calib": "P1: 700 0 300 -380 0 700 200 0 0 0 1 0\n"}, "no P0"),
    ({"calib": "P0: 700 0 300 -380 0 700 200 0 0 0 1 0\n"}, "baseline"),
    ({"calib": "P0: 700 0 300 0 0 700 200\n"}, "12 finite numbers"),
    ({"calib": "P0: 700 0 300 0 0 700 nan 0 0 0 1 0\n"}, "12 finite numbers"),
    ({"poses": 3}, "3 poses for 2 frames"),
])
def test_kitti_malformed(tmp_path, kwargs, message):
    with pytest.raises(DataFormatError, match=message):
        read_kitti(_folder(tmp_path, **kwargs))


def test_kitti_times_must_increase(tmp_path):
    folder = _folder(tmp_path)
    (folder / "times.txt").write_text("0.1\n0.1\n")
    with pytest.raises(DataFormatError, match="does not follow"):
        read_kitti(folder)
