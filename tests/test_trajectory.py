"""Tests for slamscale.trajectory: conventions, TUM round trip, malformed files."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import shared_path
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.trajectory import Trajectory


def _random_traj(rng, n=20):
    t = np.cumsum(rng.uniform(0.01, 0.1, n)) + 1e9
    return Trajectory(t, rng.normal(size=(n, 3)), Rotation.random(n, random_state=1).as_quat())


def test_world_from_cam_convention():
    # camera at (1, 2, 3), rotated 90 deg about world z: its x axis points along world +y
    q = Rotation.from_euler("z", 90, degrees=True).as_quat()
    traj = Trajectory(np.array([0.0]), np.array([[1.0, 2.0, 3.0]]), q[None])
    w_c = traj.world_from_cam()[0]
    np.testing.assert_allclose(w_c @ [0, 0, 0, 1], [1, 2, 3, 1], atol=1e-12)
    np.testing.assert_allclose(w_c @ [1, 0, 0, 1], [1, 3, 3, 1], atol=1e-12)
    c_w = traj.cam_from_world()[0]
    np.testing.assert_allclose(c_w @ w_c, np.eye(4), atol=1e-12)
    # swapping the two conventions must give a different (wrong) answer
    assert not np.allclose(c_w @ [1, 3, 3, 1], w_c @ [1, 3, 3, 1])
    np.testing.assert_allclose(c_w @ [1, 3, 3, 1], [1, 0, 0, 1], atol=1e-12)


def test_from_matrices_round_trip(rng):
    traj = _random_traj(rng)
    back = Trajectory.from_matrices(traj.timestamps_s, traj.world_from_cam())
    np.testing.assert_allclose(back.world_from_cam(), traj.world_from_cam(), atol=1e-12)


def test_from_matrices_rejects_non_rigid(rng):
    m = _random_traj(rng).world_from_cam()
    m[3, :3, :3] *= 1.1
    with pytest.raises(InvalidInputError, match=r"world_from_cam\[3\]"):
        Trajectory.from_matrices(np.arange(len(m), dtype=float), m)


def test_tum_round_trip_exact(tmp_path, rng):
    traj = _random_traj(rng)
    path = tmp_path / "sub" / "traj.txt"
    traj.write_tum(path, header="written by a test")
    back = Trajectory.read_tum(path)
    np.testing.assert_array_equal(back.timestamps_s, traj.timestamps_s)
    np.testing.assert_array_equal(back.positions_m, traj.positions_m)
    np.testing.assert_allclose(back.quaternions_xyzw, traj.quaternions_xyzw, atol=1e-15)
    assert [p.name for p in path.parent.iterdir()] == ["traj.txt"]  # no temporary file left


def test_path_length():
    p = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 2]], dtype=float)
    traj = Trajectory(np.arange(3.0), p, np.tile([0, 0, 0, 1.0], (3, 1)))
    assert traj.path_length_m() == pytest.approx(7.0, abs=1e-12)
    np.testing.assert_allclose(traj.cumulative_distance_m(), [0, 5, 7])


def test_small_quaternion_deviation_is_normalised(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("# comment\n\n1.0 0 0 0 0 0 0 1.0004\n2.0,0,0,0,0,0,0,1\n")
    traj = Trajectory.read_tum(path)
    np.testing.assert_allclose(np.linalg.norm(traj.quaternions_xyzw, axis=1), 1.0, atol=1e-15)
    assert len(traj) == 2


@pytest.mark.parametrize(
    "content, line, match",
    [
        ("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n", 2, "8 columns"),
        ("1 0 0 0 0 0 0 1\n2 0 0 x 0 0 0 1\n", 2, "non-numeric"),
        ("1 0 0 nan 0 0 0 1\n", 1, "NaN"),
        ("# h\n1 0 0 0 0 0 0 1.1\n", 2, "quaternion norm"),
        ("2 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", 2, "backwards"),
        ("# only a comment\n", None, "no poses"),
        ("", None, "no poses"),
    ],
)
def test_malformed_tum(tmp_path, content, line, match):
    path = tmp_path / "bad.txt"
    path.write_text(content)
    with pytest.raises(DataFormatError, match=match) as info:
        Trajectory.read_tum(path)
    assert info.value.line == line
    assert str(path) in str(info.value)


def test_duplicates_keep_first_by_default_with_one_warning(tmp_path, caplog):
    path = tmp_path / "dup.txt"
    path.write_text("1 0 0 0 0 0 0 1\n1 5 0 0 0 0 0 1\n1 6 0 0 0 0 0 1\n2 0 0 0 0 0 0 1\n2 7 0 0 0 0 0 1\n")
    with caplog.at_level("WARNING", logger="slamscale.trajectory"):
        traj = Trajectory.read_tum(path)
    assert len(traj) == 2 and traj.positions_m[:, 0].tolist() == [0.0, 0.0]
    assert len(caplog.records) == 1 and "3 repeated" in caplog.records[0].getMessage()


def test_duplicates_refused_in_strict_mode(tmp_path):
    path = tmp_path / "dup.txt"
    path.write_text("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n")
    with pytest.raises(DataFormatError, match="duplicate timestamp .*strict-timestamps") as info:
        Trajectory.read_tum(path, duplicates="error")
    assert info.value.line == 2


def test_missing_file(tmp_path):
    with pytest.raises(DataFormatError, match="cannot read"):
        Trajectory.read_tum(tmp_path / "nope.txt")


def test_constructor_checks(rng):
    with pytest.raises(InvalidInputError, match="strictly increasing"):
        Trajectory(np.array([0.0, 0.0]), np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)))
    with pytest.raises(InvalidInputError, match="shape"):
        Trajectory(np.array([0.0]), np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (1, 1)))
    with pytest.raises(InvalidInputError, match="NaN"):
        Trajectory(np.array([0.0]), np.full((1, 3), np.nan), np.tile([0, 0, 0, 1.0], (1, 1)))


def test_real_groundtruth_reads():
    traj = Trajectory.read_tum(shared_path("trajectories", "freiburg1_xyz-groundtruth.txt"))
    assert len(traj) == 3000
    assert 25.0 < traj.timestamps_s[-1] - traj.timestamps_s[0] < 35.0
