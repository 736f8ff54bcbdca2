"""Focus sweeps with a (simulated) UVC webcam: slamscale.sweep_capture against slamscale.sim.fake_uvc, the
``slamscale sweep`` command, and calibration from sweeps at known distances (slamscale.sweep_calibration and
``slamscale calibrate`` on a ``distance_mm,sweep_dir`` CSV)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slamscale.calibration import load_calibration
from slamscale.cli import main
from slamscale.errors import DataFormatError, SlamScaleError
from slamscale.sim.fake_uvc import FakeUvcCamera
from slamscale.sweep import PeakStatus, analyse_sweep
from slamscale.sweep_calibration import samples_from_sweeps
from slamscale.sweep_capture import SweepCaptureConfig, capture_sweep
from slamscale.sweep_io import read_sweep_dir

SMALL = dict(size_px=(160, 120), lens_settle_s=0.1)


def _sweep(tmp_path, name, distance_mm, settle_s=0.1, **config):
    camera = FakeUvcCamera(distance_mm, **SMALL)
    result = capture_sweep(camera, tmp_path / name, SweepCaptureConfig(settle_s=settle_s, **{"step": 10, **config}),
                           clock=camera.clock)
    return camera, result


def test_settled_sweep_finds_the_true_focus(tmp_path):
    camera, result = _sweep(tmp_path, "s", 150.0)
    recording = read_sweep_dir(result.out_dir)
    np.testing.assert_array_equal(recording.lens_positions, np.arange(0, 256, 10))
    assert np.all(np.diff(recording.timestamps_s) > 0)
    peak = analyse_sweep(recording.frames, recording.lens_positions)
    assert peak.ok
    assert abs(peak.peak_position - camera.true_focus_value()) < 0.1 * 10  # a tenth of a step
    assert result.frames_read > len(recording.frames)  # frames were read and dropped while the lens settled


def test_without_settling_every_frame_is_stale(tmp_path):
    # one frame read right after each step shows the lens where it was: the curve never moves
    _, result = _sweep(tmp_path, "s", 150.0, settle_s=0.0)
    recording = read_sweep_dir(result.out_dir)
    assert result.frames_read == len(recording.frames)
    assert analyse_sweep(recording.frames, recording.lens_positions).status is PeakStatus.FLAT


def test_the_reported_focus_is_recorded(tmp_path):
    _, result = _sweep(tmp_path, "s", 150.0, focus_min=200, focus_max=300, step=25)
    np.testing.assert_array_equal(result.requested, [200, 225, 250, 275, 300])
    np.testing.assert_array_equal(read_sweep_dir(result.out_dir).lens_positions, [200, 225, 250, 255, 255])


class _Refusing:
    """A capture that refuses one property (or stops delivering frames) and otherwise works."""

    def __init__(self, refuse=None, frames=99):
        self.refuse, self.frames = refuse, frames

    def isOpened(self):  # noqa: N802
        return True

    def set(self, prop, value):
        return prop != self.refuse

    def get(self, prop):
        return 0.0

    def read(self):
        self.frames -= 1
        return (self.frames >= 0), np.zeros((8, 8, 3), np.uint8)


@pytest.mark.parametrize("capture, message", [
    (_Refusing(cv2.CAP_PROP_AUTOFOCUS), "autofocus off"),
    (_Refusing(cv2.CAP_PROP_FOCUS), "no manual focus"),
    (_Refusing(frames=3), "stopped delivering frames"),
])
def test_a_camera_that_cannot_sweep_is_a_clear_error_and_leaves_nothing(tmp_path, capture, message):
    with pytest.raises(SlamScaleError, match=message):
        capture_sweep(capture, tmp_path / "s", SweepCaptureConfig(settle_s=0.0))
    assert list(tmp_path.iterdir()) == []


def test_sweep_command_with_a_simulated_camera(tmp_path, monkeypatch, capsys):
    import slamscale.cli.record_commands as rc

    camera = FakeUvcCamera(200.0, **SMALL)
    monkeypatch.setattr(rc, "_open_camera", lambda device: (camera, camera.clock))
    out = tmp_path / "sweep"
    argv = ["sweep", "--device", "0", "--out", str(out), "--step", "20", "--settle-s", "0.1", "--no-progress"]
    assert main(argv) == 0
    assert "13 frames, focus 0 .. 240" in capsys.readouterr().out
    assert not camera.isOpened()  # released
    assert main(argv) == 1
    assert "already exists" in capsys.readouterr().err
    assert main(["sweep", "--device", "0", "--out", str(tmp_path / "other"), "--step", "0"]) == 1
    assert "step > 0" in capsys.readouterr().err


def test_calibrate_from_sweeps_at_known_distances(tmp_path, capsys):
    distances = (80.0, 120.0, 200.0, 400.0)
    rows = ["distance_mm,sweep_dir"]
    for d in distances:
        _sweep(tmp_path, f"sweep_{d:.0f}", d)
        rows.append(f"{d},sweep_{d:.0f}")
    _sweep(tmp_path, "sweep_near", 40.0)  # nearer than the lens focuses: the peak is at the end of the range
    rows.append("40,sweep_near")
    csv_path = tmp_path / "sweeps.csv"
    csv_path.write_text("\n".join(rows) + "\n")
    samples = samples_from_sweeps(csv_path)
    assert [s.peak.ok for s in samples] == [True] * 4 + [False]
    assert samples[-1].peak.status is PeakStatus.PEAK_AT_EDGE
    cal = tmp_path / "cal.json"
    assert main(["calibrate", str(csv_path), "--model", "thin-lens-actuator", "--focal-length-mm", "5.2",
                 "--out", str(cal)]) == 0
    out = capsys.readouterr().out
    assert "sweep sweep_near at 40 mm: rejected (peak_at_edge" in out and "sweep sweep_80 at 80 mm: peak" in out
    model = load_calibration(cal)
    check, result = _sweep(tmp_path, "check", 150.0)  # a distance the calibration never saw
    recording = read_sweep_dir(result.out_dir)
    peak = analyse_sweep(recording.frames, recording.lens_positions)
    assert model.object_distance_mm(peak.peak_position) == pytest.approx(150.0, rel=0.01)


@pytest.mark.parametrize("text, message", [
    ("distance_mm,folder\n100,x\n", "lacks column"),
    ("distance_mm,sweep_dir\n", "no sweep rows"),
    ("distance_mm,sweep_dir\n-5,x\n", "> 0"),
    ("distance_mm,sweep_dir\nabc,x\n", "not a number"),
    ("distance_mm,sweep_dir\n100,nowhere\n", "not found"),
])
def test_sweep_csv_malformed(tmp_path, text, message):
    path = tmp_path / "sweeps.csv"
    path.write_text(text)
    with pytest.raises(DataFormatError, match=message):
        samples_from_sweeps(path)


def test_preset_command(tmp_path, capsys):
    assert main(["preset"]) == 0
    listing = capsys.readouterr().out
    assert "fcam-n900" in listing and "libcamera-imx708" in listing
    out = tmp_path / "n900.json"
    assert main(["preset", "fcam-n900", "--out", str(out)]) == 0
    model = load_calibration(out)
    assert model.object_distance_mm(227.0 + 10.0 / 0.0315) == pytest.approx(100.0)  # 10 D
    assert main(["preset", "nokia"]) == 1
    assert "unknown calibration preset" in capsys.readouterr().err
