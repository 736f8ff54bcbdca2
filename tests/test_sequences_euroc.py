"""Tests for the EuRoC reader: the real static V1_01 excerpt and malformed synthetic folders."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from conftest import shared_path
from slamscale.errors import DataFormatError
from slamscale.sequences import EurocSequence, open_sequence, read_euroc


def test_real_v101_static():
    root = shared_path("euroc_v101_static_95")
    seq = read_euroc(root)
    assert len(seq) == 95 and seq.camera.size == (752, 480)
    assert seq.camera.fx_px == pytest.approx(458.654) and len(seq.camera.distortion) == 4
    assert np.median(np.diff(seq.timestamps_s)) == pytest.approx(0.05, abs=1e-6)  # 20 Hz
    raw, und = seq.image(10, undistort=False), seq.image(10)
    assert raw.shape == und.shape == (480, 752) and np.abs(und.astype(int) - raw).mean() > 2.0
    # camera pose = body pose @ T_BS
    body = seq.groundtruth_body
    k = int(np.argmin(np.abs(body.timestamps_s - seq.timestamps_s[0])))
    np.testing.assert_allclose(seq.groundtruth.world_from_cam()[k], body.world_from_cam()[k] @ seq.body_from_cam,
                               atol=1e-9)
    assert not np.allclose(seq.groundtruth.positions_m[k], body.positions_m[k], atol=0.01)  # lever arm ~7 cm
    poses = np.stack([seq.groundtruth_world_from_cam(i) for i in range(len(seq))])
    moved = np.linalg.norm(poses[:, :3, 3] - poses[0, :3, 3], axis=1).max()
    assert moved < 0.005  # static: the vehicle has not taken off
    assert isinstance(open_sequence(root), EurocSequence)
    assert isinstance(open_sequence(root / "mav0"), EurocSequence)


def _folder(tmp_path, n=3):
    shutil.copy(shared_path("euroc_v101_static_95", "mav0", "cam0", "sensor.yaml"), tmp_path / "sensor.yaml")
    cam = tmp_path / "mav0" / "cam0"
    (cam / "data").mkdir(parents=True)
    shutil.move(tmp_path / "sensor.yaml", cam / "sensor.yaml")
    lines = ["#timestamp [ns],filename"]
    for i in range(n):
        ns = 1_000_000_000 + 50_000_000 * i
        cv2.imwrite(str(cam / "data" / f"{ns}.png"), np.zeros((480, 752), np.uint8))
        lines.append(f"{ns},{ns}.png")
    (cam / "data.csv").write_text("\n".join(lines) + "\n")
    (tmp_path / "mav0" / "state_groundtruth_estimate0").mkdir()
    (tmp_path / "mav0" / "state_groundtruth_estimate0" / "data.csv").write_text(
        "#timestamp, p_x, p_y, p_z, q_w, q_x, q_y, q_z\n1000000000,1,2,3,1,0,0,0\n1050000000,1,2,3,1,0,0,0\n")
    return tmp_path


def test_synthetic_asl_groundtruth(tmp_path):
    seq = read_euroc(_folder(tmp_path))
    assert len(seq) == 3 and seq.name == tmp_path.name
    np.testing.assert_allclose(seq.groundtruth_body.positions_m[0], [1, 2, 3])
    np.testing.assert_allclose(seq.groundtruth.positions_m[0], np.array([1, 2, 3]) + seq.body_from_cam[:3, 3])


def _csv(p):
    return p / "mav0" / "cam0" / "data.csv"


@pytest.mark.parametrize("corrupt, file, line, match", [
    (lambda p: next((p / "mav0" / "cam0" / "data").glob("105*.png")).unlink(), "data.csv", 3, "missing"),
    (lambda p: _csv(p).write_text("1000000000,1000000000.png\n900,1000000000.png\n"), "data.csv", 2, "follow"),
    (lambda p: _csv(p).write_text("1000000000,1000000000.png\n1050000000\n"), "data.csv", 2, "columns"),
    (lambda p: _csv(p).write_text("1.5e9,1000000000.png\n"), "data.csv", 1, "not a whole number of nanoseconds"),
    (lambda p: _csv(p).write_text("#header only\n"), "data.csv", None, "no frames"),
    (lambda p: (p / "mav0" / "cam0" / "sensor.yaml").write_text("resolution: [752, 480]\n"), "sensor.yaml", None,
     "missing key"),
    (lambda p: (p / "mav0" / "state_groundtruth_estimate0" / "data.csv").write_text("1,2,3\n"), "data.csv", 1,
     "8 finite"),
])
def test_malformed(tmp_path, corrupt, file, line, match):
    folder = _folder(tmp_path)
    corrupt(folder)
    with pytest.raises(DataFormatError, match=match) as info:
        read_euroc(folder)
    assert file in str(info.value) and info.value.line == line


def test_not_euroc(tmp_path):
    with pytest.raises(DataFormatError, match="not a EuRoC"):
        read_euroc(tmp_path)
