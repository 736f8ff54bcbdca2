"""Round trips: a simulated session exported to MARS logger, VideoIMUCapture, KITTI and TUM RGB-D and read back.

Tolerances and why:
- frames: MARS and VideoIMUCapture store MPEG-4 video; OpenCV's encoder at its default bitrate drops much of the
  simulator's per-pixel sensor noise, so a frame comes back within PSNR >= 30 dB and a mean absolute difference
  <= 5 grey levels (measured: ~35 dB, ~3.7 levels). KITTI (grey PNG) and TUM (PNG) are lossless: exact.
- timestamps: written as integer nanoseconds: within 1e-9 s.
- Camera2 focus distances are 32-bit floats (Java Float, proto3 float): relative 1e-6.
- an AF-lock distance read back from Camera2 dioptres equals the native (compensated) AF-lock distance within 0.1 %:
  the exporter compensates the gravity sag at the pitch of the frame on which the lens arrived (as a HAL reports its
  command), the native reading at the lock frame's pitch, a few frames and ~1 deg of IMU noise later.
- tracked trajectory: the tracker on the decoded video (and without the native sweep-peak DFF factor, since these
  formats carry no AF figure of merit) stays within 5 % of the path length of the native run after Sim(3) alignment.
"""

from __future__ import annotations


import cv2
import numpy as np
import pytest

from slamscale.camera_api import AfState, CalibrationLevel, FocusUnit
from slamscale.dff import observation_from_reading
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.evaluation import evaluate
from slamscale.focus_events import AfLockDetector, DffMethod, LockObservationConfig, observation_from_lock_event
from slamscale.sequences import open_sequence, read_session
from slamscale.sequences.export import EXPORT_FORMATS, export_recording
from slamscale.session_sim import SessionSimConfig, simulate_session

PHONE_FORMATS = ("mars", "videoimu")


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    config = SessionSimConfig(image_width_px=320, calibration_distances_mm=(70.0, 150.0, 400.0))
    simulate_session(root / "session", duration_s=1.5, seed=0, config=config)
    return read_session(root / "session")


@pytest.fixture(scope="module")
def exported(native, tmp_path_factory):
    root = tmp_path_factory.mktemp("exported")
    out = {}
    for fmt in EXPORT_FORMATS:
        export_recording(native.path, fmt, root / fmt)
        out[fmt] = open_sequence(root / fmt)
    return out


def _events(seq):
    detector, events = AfLockDetector(), []
    for i in range(len(seq)):
        event = detector.feed(i, float(seq.timestamps_s[i]), seq.focus(i), seq.focus_fom(i), seq.pitch_deg(i))
        if event is not None:
            events.append(event)
    return events


def _lock_observations(seq, events):
    setup = seq.focus_setup
    physical = setup.calibration_level is not None  # Camera2 dioptres: the level's sigma is the whole sigma
    config = LockObservationConfig(method=DffMethod.AF_LOCK, lock_position_sigma=0.0 if physical else 3.0)
    return [observation_from_lock_event(e, setup.calibration, config,
                                        calibration_position_sigma=setup.position_sigma_for(e.lock_position),
                                        compensation=setup.compensation)[0] for e in events]


@pytest.mark.parametrize("fmt", EXPORT_FORMATS)
def test_frames_times_and_groundtruth_come_back(native, exported, fmt):
    seq = exported[fmt]
    assert len(seq) == len(native)
    np.testing.assert_allclose(seq.timestamps_s, native.timestamps_s, rtol=0, atol=1e-9)
    assert (seq.camera.width_px, seq.camera.height_px) == (native.camera.width_px, native.camera.height_px)
    np.testing.assert_allclose(seq.camera.K, native.camera.K, rtol=1e-6)
    for i in (0, len(seq) // 2, len(seq) - 1):
        a, b = native.image(i, grey=True), seq.image(i, grey=True)
        if fmt in PHONE_FORMATS:
            assert cv2.PSNR(a, b) >= 30.0
            assert np.abs(a.astype(int) - b).mean() <= 5.0
        else:
            np.testing.assert_array_equal(a, b)
    gt = seq.groundtruth
    np.testing.assert_allclose(gt.world_from_cam(), native.groundtruth.world_from_cam(), atol=1e-9)
    if fmt == "tum":
        np.testing.assert_array_equal(seq.depth_m(3), native.depth_m(3))


@pytest.mark.parametrize("fmt", ("kitti", "tum"))
def test_formats_without_focus_say_so(exported, fmt):
    seq = exported[fmt]
    assert all(seq.focus(i) is None for i in range(len(seq)))
    setup = seq.focus_setup
    assert setup.calibration is None and "no focus readings" in setup.no_calibration_reason


@pytest.mark.parametrize("fmt", PHONE_FORMATS)
def test_phone_formats_keep_focus_events_and_dff(native, exported, fmt):
    seq = exported[fmt]
    setup = seq.focus_setup
    assert setup.calibration_level is CalibrationLevel.CALIBRATED  # a per-unit calibration
    assert setup.af_roi == native.focus_setup.af_roi
    readings = [seq.focus(i) for i in range(len(seq))]
    assert all(r.unit is FocusUnit.DIOPTRES and r.calibration_level is CalibrationLevel.CALIBRATED for r in readings)
    assert [r.af_state is AfState.SCANNING for r in readings] == \
        [native.focus(i).af_state is AfState.SCANNING for i in range(len(native))]
    for i in range(len(seq)):
        assert seq.focal_length_px(i) == pytest.approx(native.camera.fx_px, rel=1e-6)
        assert seq.pitch_deg(i) == pytest.approx(native.pitch_deg(i), abs=1e-4)
    native_events, events = _events(native), _events(seq)
    assert native_events, "the simulated session has an AF lock"
    assert [(e.frame_index, len(e.hunt_positions), e.hunt_directions) for e in events] == \
        [(e.frame_index, len(e.hunt_positions), e.hunt_directions) for e in native_events]
    np.testing.assert_allclose([e.timestamp_s for e in events], [e.timestamp_s for e in native_events], atol=1e-9)
    for obs, ref, event in zip(_lock_observations(seq, events), _lock_observations(native, native_events), events):
        assert obs.ok and ref.ok
        assert obs.distance_mm == pytest.approx(ref.distance_mm, rel=1e-3)
        # the sigma is the Camera2 level's, by camera_api's one policy
        assert obs.sigma_mm == pytest.approx(observation_from_reading(seq.focus(event.frame_index)).sigma_mm, rel=1e-9)


def test_tracked_trajectories_agree(native, exported):
    from tracker.pipeline import run_pipeline

    reference = run_pipeline(native)
    path_m = native.groundtruth.path_length_m()
    assert reference.trajectory is not None
    for fmt in ("mars", "kitti"):
        result = run_pipeline(exported[fmt])
        assert result.trajectory is not None, fmt
        assert abs(result.init_frame - reference.init_frame) <= 2
        diff = evaluate(reference.trajectory, result.trajectory, align="sim3", max_difference_s=1e-6)
        assert diff.ate_m.rmse < 0.05 * path_m, (fmt, diff.ate_m.rmse, path_m)


def test_export_refuses_what_it_cannot_write(native, tmp_path):
    with pytest.raises(InvalidInputError, match="already exists"):
        export_recording(native.path, "mars", native.path.parent)
    with pytest.raises(InvalidInputError, match="inside the recording"):
        export_recording(native.path, "kitti", native.path / "kitti")
    with pytest.raises(InvalidInputError, match="unknown export format"):
        export_recording(native.path, "bag", tmp_path / "x")
    kitti = tmp_path / "k"
    export_recording(native.path, "kitti", kitti)
    with pytest.raises(InvalidInputError, match="no focus readings"):
        export_recording(kitti, "videoimu", tmp_path / "v")
    assert not (tmp_path / "v").exists() and not list(tmp_path.glob(".v.*"))


def test_uncalibrated_phone_gives_no_metric_scale_and_says_how_to_fix_it(exported, tmp_path):
    import json
    import shutil

    folder = tmp_path / "mars"
    shutil.copytree(exported["mars"].path, folder)
    (folder / "focus_setup.json").write_text(json.dumps({"calibration_level": "UNCALIBRATED"}))
    seq = open_sequence(folder)
    setup = seq.focus_setup
    assert setup.calibration is None and setup.position_sigma_for(5.0) is None
    assert "UNCALIBRATED" in setup.no_calibration_reason and "slamscale calibrate" in setup.no_calibration_reason
    assert seq.focus(10).calibration_level is CalibrationLevel.UNCALIBRATED
    assert not seq.focus(10).has_physical_unit
    (folder / "focus_setup.json").write_text(json.dumps({"calibration_level": "APPROXIMATE"}))
    approx = open_sequence(folder)
    d = approx.focus(30).value
    assert approx.focus_setup.position_sigma_for(d) == pytest.approx(max(0.1 * d, 0.1))
    (folder / "focus_setup.json").write_text(json.dumps({"calibration_level": "SOMETIMES"}))
    with pytest.raises(DataFormatError, match="calibration_level"):
        open_sequence(folder)
    (folder / "focus_setup.json").write_text(json.dumps({"focus_calibration": "missing.json"}))
    with pytest.raises(DataFormatError, match="missing.json"):
        open_sequence(folder)


def test_mars_without_camera_yaml_uses_the_metadata_focal_length(exported, tmp_path):
    import shutil

    folder = tmp_path / "mars"
    shutil.copytree(exported["mars"].path, folder)
    (folder / "camera.yaml").unlink()
    seq = open_sequence(folder)
    assert seq.camera.fx_px == pytest.approx(exported["mars"].camera.fx_px, rel=1e-6)
    assert (seq.camera.cx_px, seq.camera.cy_px) == ((seq.camera.width_px - 1) / 2, (seq.camera.height_px - 1) / 2)


def test_videoimu_rejects_a_truncated_protobuf_and_a_contradicting_sidecar(exported, tmp_path):
    import json
    import shutil

    folder = tmp_path / "v"
    shutil.copytree(exported["videoimu"].path, folder)
    (folder / "focus_setup.json").write_text(json.dumps({"calibration_level": "APPROXIMATE"}))
    with pytest.raises(DataFormatError, match="records CALIBRATED"):
        open_sequence(folder)
    (folder / "focus_setup.json").unlink()
    data = (folder / "video_meta.pb3").read_bytes()
    (folder / "video_meta.pb3").write_bytes(data[: len(data) - 7])
    with pytest.raises(DataFormatError, match="video_meta.pb3"):
        open_sequence(folder)


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("Focus distance,AF mode", "Focus distance,AFmode", 1), "header"),
    (lambda t: "\n".join(t.splitlines()[:5] + [t.splitlines()[5].rsplit(",", 1)[0]]), "columns"),
    (lambda t: t.replace(",3\n", ",x\n", 1), "AF mode is not a number"),
    (lambda t: t.replace(",3\n", ",nan\n", 1), "AF mode is not a number"),
])
def test_mars_malformed_metadata_is_a_clear_error(exported, tmp_path, edit, message):
    import shutil

    folder = tmp_path / "m"
    shutil.copytree(exported["mars"].path, folder)
    path = folder / "movie_metadata.csv"
    path.write_text(edit(path.read_text()))
    with pytest.raises(DataFormatError, match=message):
        open_sequence(folder)


def test_mars_frame_count_must_match_the_video(exported, tmp_path):
    import shutil

    folder = tmp_path / "m"
    shutil.copytree(exported["mars"].path, folder)
    path = folder / "frame_timestamps.txt"
    path.write_text("\n".join(path.read_text().splitlines()[:-3]) + "\n")
    with pytest.raises(DataFormatError, match="frames"):
        open_sequence(folder)


def test_export_command(native, tmp_path, capsys):
    from slamscale.cli import main

    out = tmp_path / "tum"
    assert main(["export", str(native.path), "--format", "tum", "--out", str(out)]) == 0
    assert f"wrote {out} (tum, {len(native)} frames" in capsys.readouterr().out
    assert main(["export", str(native.path), "--format", "tum", "--out", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err


@pytest.mark.parametrize("name, edit, message", [
    ("gyro_accel.csv", lambda t: t.replace(",", ";", 3), "header"),
    ("gyro_accel.csv", lambda t: t + "1,null,0,0,0,0,9.8\n", "null IMU value"),
    ("frame_timestamps.txt", lambda t: t.replace("Frame timestamp", "Frame time", 1), "header"),
    ("frame_timestamps.txt", lambda t: "\n".join(t.splitlines()[:3] + t.splitlines()[2:]) + "\n", "does not follow"),
])
def test_mars_malformed_side_files(exported, tmp_path, name, edit, message):
    import shutil

    folder = tmp_path / "m"
    shutil.copytree(exported["mars"].path, folder)
    (folder / name).write_text(edit((folder / name).read_text()))
    with pytest.raises(DataFormatError, match=message):
        open_sequence(folder)


def test_phone_formats_keep_the_rolling_shutter_readout_and_the_pipeline_corrects_it(native, exported, tmp_path,
                                                                                        monkeypatch):
    """Camera2's SENSOR_ROLLING_SHUTTER_SKEW: MARS's ``Frame readout time`` column and VideoIMUCapture's
    ``frame_readout_ns``. Written from the sequence's readout and read back as it; a recording without one says
    None; ``run_pipeline`` corrects for it (and says so), unless the configuration gives its own or opts out."""
    from dataclasses import replace

    from tracker.mapping_worker import MappingMode
    from tracker.pipeline import PipelineConfig, run_pipeline
    from tracker.tracker import TrackerConfig

    for fmt in PHONE_FORMATS:
        assert exported[fmt].rolling_shutter_readout_s is None  # the simulator's global shutter
    monkeypatch.setattr(type(native), "rolling_shutter_readout_s", property(lambda self: 0.0213))
    base = PipelineConfig(mode=MappingMode.DETERMINISTIC, max_frames=20)
    for fmt in PHONE_FORMATS:
        export_recording(native.path, fmt, tmp_path / fmt)
        seq = open_sequence(tmp_path / fmt)
        assert seq.rolling_shutter_readout_s == pytest.approx(0.0213, abs=1e-9)
        notes = run_pipeline(seq, base).notes
        assert "rolling shutter corrected: readout 21.3 ms, from the recording" in notes
        own = replace(base, tracker=TrackerConfig(rolling_shutter_readout_s=0.01))
        assert not any("rolling shutter" in n for n in run_pipeline(seq, own).notes)
        off = replace(base, rolling_shutter_from_recording=False)
        assert not any("rolling shutter" in n for n in run_pipeline(seq, off).notes)
