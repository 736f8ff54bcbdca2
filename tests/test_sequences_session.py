"""Tests for the slamscale session format (SessionWriter / read_session), the video reader and open_sequence."""

from __future__ import annotations

import csv
import json
import shutil

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slamscale.camera import PinholeCamera
from slamscale.camera_api import AfState, CalibrationLevel, FocusReading, FocusSource, FocusUnit
from slamscale.errors import DataFormatError, InvalidInputError, OutputError
from slamscale.sequences import LensInfo, SessionWriter, VideoSequence, open_sequence, read_session

CAM = PinholeCamera(64, 48, 60.0, 61.0, 31.5, 23.5, (0.1, -0.05, 0.001, 0.002, 0.0))
LENS = LensInfo(4.7, 1.8, 1.4)


def _pose(i):
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("xyz", [0.1 * i, 0.02 * i, -0.05 * i]).as_matrix()
    m[:3, 3] = [0.01 * i, -0.02 * i, 0.3]
    return m


def _write(path, rng, n=5, depth=True):
    frames = []
    with SessionWriter(path, CAM, LENS, "dioptres", depth_scale=5000.0) as writer:
        for i in range(n):
            image = rng.integers(0, 256, size=(48, 64), dtype=np.uint8)
            focus = None if i == 2 else FocusReading.from_camera2(
                2.0 + 0.5 * i, CalibrationLevel.CALIBRATED, timestamp_s=10.0 + 0.1 * i, af_state=AfState.LOCKED)
            d = rng.uniform(0.2, 3.0, size=(48, 64)) if depth else None
            writer.add_frame(10.0 + 0.1 * i, image, focus, _pose(i) if i != 3 else None, d)
            frames.append((image, focus, d))
    return frames


def test_round_trip(tmp_path, rng):
    path = tmp_path / "session"
    frames = _write(path, rng)
    seq = read_session(path)
    assert len(seq) == 5 and seq.name == "session" and seq.camera == CAM and seq.lens == LENS
    np.testing.assert_allclose(seq.timestamps_s, 10.0 + 0.1 * np.arange(5), atol=0)
    for i, (image, focus, depth) in enumerate(frames):
        np.testing.assert_array_equal(seq.image(i, undistort=False), image)
        assert seq.focus(i) == focus
        np.testing.assert_allclose(seq.depth_m(i), depth, atol=0.5 / 5000 + 1e-12)
    gt = seq.groundtruth
    assert len(gt) == 4  # frame 3 had no pose
    for i, k in zip([0, 1, 2, 4], range(4)):
        np.testing.assert_allclose(gt.world_from_cam()[k], _pose(i), atol=1e-12)
        np.testing.assert_allclose(seq.groundtruth_world_from_cam(i), _pose(i), atol=1e-12)
    assert seq.groundtruth_world_from_cam(3, max_difference_s=0.01) is None
    assert seq.image(0, grey=False).shape == (48, 64, 3)
    assert type(open_sequence(path)).__name__ == "SessionSequence"


def test_undistortion_keeps_k_and_changes_image(tmp_path, rng):
    path = tmp_path / "s"
    _write(path, rng, n=1, depth=False)
    seq = read_session(path)
    raw, und = seq.image(0, undistort=False), seq.image(0)
    assert und.shape == raw.shape and np.abs(und.astype(int) - raw).mean() > 5
    assert seq.undistorted_camera.K.tolist() == CAM.K.tolist() and not seq.undistorted_camera.has_distortion


def test_interrupted_write_leaves_nothing(tmp_path, rng):
    path = tmp_path / "s"
    with pytest.raises(RuntimeError):
        with SessionWriter(path, CAM, None, "none") as writer:
            writer.add_frame(0.0, np.zeros((48, 64), np.uint8))
            raise RuntimeError("simulated crash")
    assert list(tmp_path.iterdir()) == []
    writer = SessionWriter(path, CAM, None, "none")  # not closed yet: a hidden partial folder and the lock
    writer.add_frame(0.0, np.zeros((48, 64), np.uint8))
    assert not path.exists()
    (partial,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert partial.name.startswith(".s.slamscale-new-") and not (partial / "session.json").exists()
    with pytest.raises(DataFormatError, match="session.json missing"):
        read_session(partial)
    with pytest.raises(OutputError, match="another slamscale command is writing"):
        SessionWriter(path, CAM, None, "none")
    writer.abort()
    assert list(tmp_path.iterdir()) == []


def test_a_killed_writers_leftovers_are_removed_by_the_next_writer(tmp_path):
    import subprocess
    import sys

    path = tmp_path / "s"
    code = ("import os, numpy as np; from slamscale.camera import PinholeCamera; "
            "from slamscale.sequences import SessionWriter; "
            "w = SessionWriter(%r, PinholeCamera(64, 48, 50.0, 50.0, 31.5, 23.5), None, 'none'); "
            "w.add_frame(0.0, np.zeros((48, 64), np.uint8)); os._exit(9)" % str(path))
    assert subprocess.run([sys.executable, "-c", code]).returncode == 9
    assert len(list(tmp_path.iterdir())) == 2  # the partial folder and the lock file of the dead writer
    with SessionWriter(path, CAM, None, "none") as writer:
        writer.add_frame(0.0, np.zeros((48, 64), np.uint8))
    assert [p.name for p in tmp_path.iterdir()] == ["s"]
    assert read_session(path).timestamps_s.tolist() == [0.0]


def test_writer_input_errors(tmp_path):
    path = tmp_path / "s"
    writer = SessionWriter(path, CAM, None, "motor_count")
    with pytest.raises(InvalidInputError, match="uint8"):
        writer.add_frame(0.0, np.zeros((48, 64)))
    with pytest.raises(InvalidInputError, match="uint8"):
        writer.add_frame(0.0, np.zeros((10, 10), np.uint8))
    with pytest.raises(InvalidInputError, match="focus_unit"):
        writer.add_frame(0.0, np.zeros((48, 64), np.uint8), FocusReading.from_avfoundation(0.5))
    with pytest.raises(InvalidInputError, match="exceeds"):
        writer.add_frame(0.0, np.zeros((48, 64), np.uint8), depth_m=np.full((48, 64), 20.0))
    with pytest.raises(InvalidInputError, match="rigid"):
        writer.add_frame(0.0, np.zeros((48, 64), np.uint8), world_from_cam=2 * np.eye(4))
    writer.add_frame(1.0, np.zeros((48, 64), np.uint8), FocusReading.from_v4l2_focus_absolute(3))
    with pytest.raises(InvalidInputError, match="does not follow"):
        writer.add_frame(1.0, np.zeros((48, 64), np.uint8))
    writer.close()
    with pytest.raises(InvalidInputError, match="already exists"):
        SessionWriter(path, CAM, None, "none")
    with pytest.raises(InvalidInputError, match="unknown focus_unit"):
        SessionWriter(tmp_path / "t", CAM, None, "inches")
    assert read_session(path).focus(0).unit is FocusUnit.MOTOR_COUNT


def _edit_rows(path, edit):
    rows = list(csv.reader((path / "frames.csv").read_text().splitlines()))
    rows = edit(rows)
    (path / "frames.csv").write_text("\n".join(",".join(r) for r in rows) + "\n")


@pytest.mark.parametrize("corrupt, match, line", [
    (lambda p: (p / "images" / "000002.png").unlink(), "missing", 4),
    (lambda p: _edit_rows(p, lambda r: r[:2] + [[r[2][0], "9.0"] + r[2][2:]] + r[3:]), "does not follow", 3),
    (lambda p: _edit_rows(p, lambda r: r[:2] + r[3:]), "out of order", 3),
    (lambda p: _edit_rows(p, lambda r: r[:-1]), "truncated", None),
    (lambda p: (p / "frames.csv").write_text((p / "frames.csv").read_text()[:-12]), "truncated", 6),
    (lambda p: _edit_rows(p, lambda r: r[:2] + [[r[2][0], "nan"] + r[2][2:]] + r[3:]), "NaN", 3),
    (lambda p: _edit_rows(p, lambda r: r[:2] + [r[2][:3] + ["four", r[2][4]]] + r[3:]), "non-numeric", 3),
    (lambda p: _edit_rows(p, lambda r: [["idx"] + r[0][1:]] + r[1:]), "header", 1),
    (lambda p: _edit_rows(p, lambda r: r[:2] + [r[2][:4] + ["dozing"]] + r[3:]), "bad focus", 3),
])
def test_malformed_frames_csv(tmp_path, rng, corrupt, match, line):
    path = tmp_path / "s"
    _write(path, rng, depth=False)
    corrupt(path)
    with pytest.raises(DataFormatError, match=match) as info:
        read_session(path)
    assert "frames.csv" in str(info.value) and info.value.line == line


def _edit_meta(path, edit):
    meta = json.loads((path / "session.json").read_text())
    edit(meta)
    (path / "session.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("edit, match", [
    (lambda m: m["focus"].update(unit="furlongs"), "unknown focus unit"),
    (lambda m: m.update(extra=1), "exactly the keys"),
    (lambda m: m.update(version=99), "unsupported"),
    (lambda m: m["camera"].update(fx_px=-1), "camera"),
    (lambda m: m.update(lens={"focal_length_mm": 4.0}), "lens"),
    (lambda m: m.update(depth_scale=0), "depth_scale"),
    (lambda m: m["focus"].update(calibration_level="SORT_OF"), "calibration_level"),
])
def test_malformed_session_json(tmp_path, rng, edit, match):
    path = tmp_path / "s"
    _write(path, rng, n=2, depth=False)
    _edit_meta(path, edit)
    with pytest.raises(DataFormatError, match=match):
        read_session(path)


def test_not_json(tmp_path, rng):
    path = tmp_path / "s"
    _write(path, rng, n=1, depth=False)
    (path / "session.json").write_text("{")
    with pytest.raises(DataFormatError, match="cannot parse"):
        read_session(path)
    with pytest.raises(DataFormatError, match="unknown sequence layout"):
        open_sequence(tmp_path)


def _avi(path, n=6):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert writer.isOpened()
    for i in range(n):
        writer.write(np.full((48, 64, 3), 30 * i, np.uint8))
    writer.release()


def test_video_sequence(tmp_path):
    _avi(tmp_path / "v.avi")
    seq = VideoSequence(tmp_path / "v.avi", CAM.without_distortion())
    assert len(seq) == 6
    np.testing.assert_allclose(seq.timestamps_s, np.arange(6) / 10.0)
    for i in (4, 1, 5):  # forwards and backwards
        assert abs(float(seq.image(i).mean()) - 30 * i) < 3
    assert seq.image(0, grey=False).shape == (48, 64, 3)
    with pytest.raises(DataFormatError, match="6 frames"):
        VideoSequence(tmp_path / "v.avi", CAM, timestamps_s=np.arange(3.0))
    with pytest.raises(DataFormatError, match="cannot open"):
        VideoSequence(tmp_path / "missing.avi", CAM)


def test_session_with_video(tmp_path, rng):
    path = tmp_path / "s"
    _write(path, rng, n=6, depth=False)
    shutil.rmtree(path / "images")
    _avi(path / "video.avi")
    _edit_meta(path, lambda m: m.update(video="video.avi"))
    _edit_rows(path, lambda r: [r[0]] + [row[:2] + [row[0]] + row[3:] for row in r[1:]])
    seq = read_session(path)
    assert abs(float(seq.image(3, undistort=False).mean()) - 90) < 3
    assert seq.focus(4).value == 4.0 and seq.focus(4).source is FocusSource.CAMERA2


# --- optional AF statistics and focus metadata --------------------------------------------------------------------

def _write_with_af(path, rng, n=4, truth=None):
    from slamscale.calibration import LinearDioptreModel
    from slamscale.focus import Roi

    foms = [0.0125, None, 3.5e-3, 7.0][:n]
    with SessionWriter(path, CAM, LENS, "motor_count", af_roi=Roi(16, 12, 32, 24),
                       focus_calibration=LinearDioptreModel.fcam_n900()) as writer:
        for i in range(n):
            writer.add_frame(0.1 * i, rng.integers(0, 256, size=(48, 64), dtype=np.uint8),
                             FocusReading.from_v4l2_focus_absolute(300 + i), focus_fom=foms[i])
        if truth is not None:
            writer.set_focus_truth(truth)
    return foms


def test_focus_fom_af_roi_and_calibration_round_trip(tmp_path, rng):
    from slamscale.calibration import LinearDioptreModel
    from slamscale.focus import Roi

    foms = _write_with_af(tmp_path / "s", rng)
    seq = read_session(tmp_path / "s")
    assert [seq.focus_fom(i) for i in range(4)] == foms  # exact: written with repr
    assert (tmp_path / "s" / "frames.csv").read_text().splitlines()[0].endswith(",focus_fom")
    assert seq.focus_setup.af_roi == Roi(16, 12, 32, 24)
    model = seq.focus_setup.calibration
    assert model == LinearDioptreModel.fcam_n900()
    assert model.object_distance_mm(227 + 100) == pytest.approx(1000 / 3.15)
    assert seq.focus_truth is None
    with pytest.raises(InvalidInputError):
        seq.focus_fom(4)


def test_old_sessions_without_af_fields_read_as_none(tmp_path, rng):
    _write(tmp_path / "s", rng, n=2, depth=False)
    text = (tmp_path / "s" / "frames.csv").read_text()
    assert text.splitlines()[0] == "index,timestamp_s,image,lens_position,af_state"  # unchanged format
    seq = read_session(tmp_path / "s")
    assert seq.focus_fom(0) is None and seq.focus_setup.af_roi is None and seq.focus_setup.calibration is None
    assert seq.focus_truth is None
    meta = json.loads((tmp_path / "s" / "session.json").read_text())
    assert "af_roi" not in meta and "focus_calibration" not in meta


def test_focus_truth_round_trip(tmp_path, rng):
    import math

    from slamscale.sequences.session import FocusTruth

    truth = FocusTruth((2,), (387.0,), (201.5,), (202.6,), (math.inf, 950.0, 201.5, 201.5), (202.0, 202.1, 202.6, 203.0))
    _write_with_af(tmp_path / "s", rng, truth=truth)
    assert read_session(tmp_path / "s").focus_truth == truth
    data = json.loads((tmp_path / "s" / "focus_truth.json").read_text())
    assert data["frame_true_focus_distance_mm"][0] is None  # infinity as null (strict JSON)
    with pytest.raises(InvalidInputError, match="entries for 4 frames"):
        _write_with_af(tmp_path / "t", rng, truth=FocusTruth((1,), (1.0,), (2.0,), (3.0,), (1.0, 2.0)))
    assert not (tmp_path / "t").exists()
    with pytest.raises(InvalidInputError, match="one entry per lock"):
        FocusTruth((1, 2), (1.0,), (2.0,), (3.0,))
    with pytest.raises(InvalidInputError, match="distances >= 0"):
        FocusTruth((1,), (1.0,), (float("nan"),), (3.0,))


def test_writer_rejects_bad_af_fields(tmp_path):
    from slamscale.focus import Roi

    with pytest.raises(InvalidInputError, match="outside"):
        SessionWriter(tmp_path / "a", CAM, None, "none", af_roi=Roi(40, 0, 32, 24))
    with pytest.raises(InvalidInputError, match="Roi"):
        SessionWriter(tmp_path / "b", CAM, None, "none", af_roi=(0, 0, 8, 8))
    with pytest.raises(InvalidInputError, match="calibration"):
        SessionWriter(tmp_path / "c", CAM, None, "none", focus_calibration={"model": "linear-dioptre"})
    writer = SessionWriter(tmp_path / "d", CAM, None, "none")
    with pytest.raises(InvalidInputError, match="focus_fom"):
        writer.add_frame(0.0, np.zeros((48, 64), np.uint8), focus_fom=float("nan"))
    writer.abort()


@pytest.mark.parametrize("edit, match", [
    (lambda m: m.update(af_roi=[40, 0, 32, 24]), "af_roi"),
    (lambda m: m.update(af_roi=[0, 0, 8]), "af_roi"),
    (lambda m: m.update(af_roi=[0.5, 0, 8, 8]), "af_roi"),
    (lambda m: m.update(focus_calibration={"model": "linear-dioptre", "gain_dioptres_per_position": 0.03}),
     "focus_calibration"),
    (lambda m: m.update(focus_calibration={"model": "astrology"}), "focus_calibration"),
])
def test_malformed_af_metadata(tmp_path, rng, edit, match):
    _write_with_af(tmp_path / "s", rng)
    _edit_meta(tmp_path / "s", edit)
    with pytest.raises(DataFormatError, match=match):
        read_session(tmp_path / "s")


@pytest.mark.parametrize("corrupt, match", [
    (lambda p: _edit_rows(p, lambda r: r[:2] + [r[2][:5] + ["nan"]] + r[3:]), "NaN"),
    (lambda p: _edit_rows(p, lambda r: r[:2] + [r[2][:5] + ["sharp"]] + r[3:]), "non-numeric"),
    (lambda p: _edit_rows(p, lambda r: r[:2] + [r[2][:5]] + r[3:]), "columns"),
    (lambda p: (p / "focus_truth.json").write_text('{"locks": []}'), "focus truth"),
    (lambda p: (p / "focus_truth.json").write_text("{"), "cannot parse"),
    (lambda p: (p / "focus_truth.json").write_text(json.dumps(
        {"locks": [{"frame": 9, "lens_position": 1, "true_focus_distance_mm": 1, "centre_distance_mm": 1}],
         "frame_true_focus_distance_mm": [], "frame_centre_distance_mm": []})), "outside"),
])
def test_malformed_af_files(tmp_path, rng, corrupt, match):
    _write_with_af(tmp_path / "s", rng)
    corrupt(tmp_path / "s")
    with pytest.raises(DataFormatError, match=match):
        read_session(tmp_path / "s")


def test_a_corrupt_frame_is_reported_with_its_index(tmp_path):
    from slamscale.errors import CorruptFrameError

    path = tmp_path / "s"
    with SessionWriter(path, CAM, None, "none") as writer:
        for k in range(3):
            writer.add_frame(k / 30.0, np.full((48, 64), 100 + k, np.uint8))
    data = (path / "images" / "000001.png").read_bytes()
    (path / "images" / "000001.png").write_bytes(data[: len(data) // 2])
    seq = read_session(path)
    assert seq.image(0).shape == (48, 64) and seq.image(2).shape == (48, 64)
    with pytest.raises(CorruptFrameError, match="frame 1: .*frames.csv:3: cannot read image") as info:
        seq.image(1)
    assert info.value.frame_index == 1 and isinstance(info.value, DataFormatError)
