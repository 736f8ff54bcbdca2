"""Tests for the TUM RGB-D reader: the real 37-frame fr1/xyz excerpt and malformed synthetic folders."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from conftest import shared_path
from slamscale.errors import DataFormatError
from slamscale.sequences import TumRgbdSequence, open_sequence, read_tum_rgbd
from slamscale.sequences._yaml import read_simple_yaml


def test_real_fr1_xyz():
    seq = read_tum_rgbd(shared_path("tum_fr1_xyz_37"))
    assert len(seq) == 37 and seq.camera.size == (640, 480)
    assert seq.camera.fx_px == pytest.approx(517.306408) and seq.camera.has_distortion
    assert seq.timestamps_s[0] == pytest.approx(1305031102.175304, abs=1e-6)
    assert seq.timestamps_s[-1] == pytest.approx(1305031103.375327, abs=1e-6)
    raw, und = seq.image(5, undistort=False), seq.image(5)
    assert raw.shape == und.shape == (480, 640) and raw.dtype == np.uint8
    assert np.abs(und.astype(int) - raw).mean() > 2.0  # fr1 has strong radial distortion
    assert seq.image(5, grey=False).shape == (480, 640, 3)
    depth = seq.depth_m(0)
    valid = depth[depth > 0]
    assert depth.shape == (480, 640) and 0.3 < np.median(valid) < 2.0
    poses = np.stack([seq.groundtruth_world_from_cam(i) for i in range(len(seq))])
    moved = np.linalg.norm(poses[-1, :3, 3] - poses[0, :3, 3])
    assert 0.2 < moved < 0.6  # README: about 0.38 m
    assert len(seq.groundtruth) > 2000 and seq.focus(0) is None and seq.lens is None
    assert isinstance(open_sequence(shared_path("tum_fr1_xyz_37")), TumRgbdSequence)


def test_yaml_parser_matches_opencv():
    path = shared_path("euroc_v101_static_95", "mav0", "cam0", "sensor.yaml")
    ours = read_simple_yaml(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        intr = fs.getNode("intrinsics")
        assert [intr.at(i).real() for i in range(intr.size())] == ours["intrinsics"]
    finally:
        fs.release()


def _folder(tmp_path, n=3):
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    lines, dlines = ["# timestamp filename"], []
    for i in range(n):
        cv2.imwrite(str(tmp_path / "rgb" / f"{i}.png"), np.full((48, 64, 3), 10 * i, np.uint8))
        cv2.imwrite(str(tmp_path / "depth" / f"{i}.png"), np.full((48, 64), 5000 * (i + 1), np.uint16))
        lines.append(f"{1.0 + 0.1 * i:.6f} rgb/{i}.png")
        dlines.append(f"{1.005 + 0.1 * i:.6f} depth/{i}.png")
    (tmp_path / "rgb.txt").write_text("\n".join(lines) + "\n")
    (tmp_path / "depth.txt").write_text("\n".join(dlines) + "\n")
    (tmp_path / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0 1\n1.2 1 0 0 0 0 0 1\n")
    (tmp_path / "camera.yaml").write_text(
        "# test camera\nwidth: 64\nheight: 48\nfx: 50.0\nfy: 50.0\ncx: 31.5\ncy: 23.5\n"
        "distortion: [0.0, 0.0,\n  0.0, 0.0, 0.0]\ndepth_scale: 5000.0\n")
    return tmp_path


def test_synthetic_folder(tmp_path):
    seq = read_tum_rgbd(_folder(tmp_path))
    assert len(seq) == 3 and not seq.camera.has_distortion
    np.testing.assert_allclose(seq.depth_m(2), 3.0)
    assert seq.groundtruth_world_from_cam(2)[0, 3] == 1.0
    assert seq.groundtruth_world_from_cam(1, max_difference_s=0.05) is None


@pytest.mark.parametrize("corrupt, file, line, match", [
    (lambda p: (p / "rgb" / "1.png").unlink(), "rgb.txt", 3, "missing"),
    (lambda p: (p / "rgb.txt").write_text("1.0 rgb/0.png\n0.5 rgb/1.png\n"), "rgb.txt", 2, "does not follow"),
    (lambda p: (p / "rgb.txt").write_text("1.0 rgb/0.png\n1.1\n"), "rgb.txt", 2, "columns"),
    (lambda p: (p / "rgb.txt").write_text("one rgb/0.png\n"), "rgb.txt", 1, "non-numeric"),
    (lambda p: (p / "rgb.txt").write_text("# nothing\n"), "rgb.txt", None, "no entries"),
    (lambda p: (p / "depth.txt").write_text("1.0 depth/9.png\n"), "depth.txt", 1, "missing"),
    (lambda p: (p / "groundtruth.txt").write_text("1.0 0 0 0\n"), "groundtruth.txt", 1, "8 columns"),
    (lambda p: (p / "camera.yaml").write_text("width: 64\nheight: 48\n"), "camera.yaml", None, "missing key"),
    (lambda p: (p / "camera.yaml").unlink(), "camera.yaml", None, "camera.yaml missing"),
    (lambda p: (p / "camera.yaml").write_text("distortion: [0.1, 0.2\n"), "camera.yaml", 1, "unterminated"),
])
def test_malformed(tmp_path, corrupt, file, line, match):
    folder = _folder(tmp_path)
    corrupt(folder)
    with pytest.raises(DataFormatError, match=match) as info:
        read_tum_rgbd(folder)
    assert file in str(info.value) and info.value.line == line
