"""`slamscale calibrate` and `slamscale dff`, in-process: happy paths and every bad input of the issue."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from slamscale.calibration import LinearDioptreModel, load_calibration, save_calibration
from slamscale.cli import main
from slamscale.sweep_io import read_sweep_dir, write_sweep_dir


def _run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code, err):
    assert code == 1
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def calibration_file(tmp_path):
    path = tmp_path / "cal.json"
    save_calibration(LinearDioptreModel.fcam_n900(), path)
    return path


def _sweep_frames(true_position, positions, seed=0):
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur((rng.random((96, 128)) * 255).astype(np.float32), (0, 0), 0.8)
    return [np.clip(cv2.GaussianBlur(texture, (0, 0), 0.4 + abs(p - true_position) / 5.0), 0, 255).astype(np.uint8)
            for p in positions]


def test_calibrate_fits_and_writes(tmp_path, capsys):
    model = LinearDioptreModel.fcam_n900()
    distances = [70, 100, 150, 200, 300, 400]
    samples = tmp_path / "samples.csv"
    samples.write_text("distance_mm,lens_position\n" + "".join(f"{d},{model.lens_position(d)}\n" for d in distances))
    out = tmp_path / "cal.json"
    code, stdout, _ = _run(capsys, "calibrate", str(samples), "--model", "hyperbolic", "--out", str(out))
    assert code == 0
    assert "residual" in stdout.lower() or "rms" in stdout.lower()
    fitted = load_calibration(out)
    # linear-in-dioptres is exactly hyperbolic in counts: m = a/u + b
    assert fitted.object_distance_mm(model.lens_position(120.0)) == pytest.approx(120.0, rel=1e-6)


def test_calibrate_bad_inputs_are_one_line_errors(tmp_path, capsys):
    samples = tmp_path / "samples.csv"
    samples.write_text("distance_mm,lens_position\n70,800\n100,nan\n")
    line = _one_line_error(*_run(capsys, "calibrate", str(samples), "--model", "hyperbolic", "--out",
                                 str(tmp_path / "c.json"))[::2])
    assert "samples.csv" in line
    line = _one_line_error(*_run(capsys, "calibrate", str(samples), "--model", "nonsense", "--out",
                                 str(tmp_path / "c.json"))[::2])
    assert "unknown model" in line
    assert not (tmp_path / "c.json").exists()


def test_dff_on_a_sweep_folder(tmp_path, capsys, calibration_file):
    model = LinearDioptreModel.fcam_n900()
    true_position = model.lens_position(160.0)
    positions = np.round(true_position) + np.arange(-20.0, 21.0, 4.0)
    write_sweep_dir(tmp_path / "sweep", _sweep_frames(true_position, positions), positions)
    code, out, _ = _run(capsys, "dff", str(tmp_path / "sweep"), "--calibration", str(calibration_file),
                        "--roi", "10,10,100,70")
    assert code == 0
    result = json.loads(out)
    assert result["status"] == "ok"
    assert result["distance_mm"] == pytest.approx(160.0, rel=0.01)
    assert result["sigma_mm"] > 0


def test_dff_descending_sweep_gives_the_same_answer(tmp_path, calibration_file):
    positions = np.arange(400.0, 460.0, 4.0)
    frames = _sweep_frames(431.0, positions)
    write_sweep_dir(tmp_path / "up", frames, positions)
    write_sweep_dir(tmp_path / "down", frames[::-1], positions[::-1])
    up = read_sweep_dir(tmp_path / "up")
    down = read_sweep_dir(tmp_path / "down")
    from slamscale.dff import observation_from_sweep

    model = LinearDioptreModel.fcam_n900()
    a = observation_from_sweep(list(up.frames), up.lens_positions, model)
    b = observation_from_sweep(list(down.frames), down.lens_positions, model)
    assert a.distance_mm == pytest.approx(b.distance_mm, rel=1e-12)


def test_dff_all_black_frames_are_rejected_with_reason(tmp_path, capsys, calibration_file):
    positions = np.arange(400.0, 430.0, 3.0)
    write_sweep_dir(tmp_path / "black", [np.zeros((48, 64), np.uint8)] * len(positions), positions)
    code, out, _ = _run(capsys, "dff", str(tmp_path / "black"), "--calibration", str(calibration_file))
    assert code == 0
    result = json.loads(out)
    assert result["status"] == "rejected" and result["distance_mm"] is None and result["reason"]


def test_dff_one_frame_is_rejected(tmp_path, capsys, calibration_file):
    write_sweep_dir(tmp_path / "one", _sweep_frames(431.0, [431.0]), [431.0])
    code, out, _ = _run(capsys, "dff", str(tmp_path / "one"), "--calibration", str(calibration_file))
    assert code == 0 and json.loads(out)["status"] == "rejected"


@pytest.mark.parametrize(
    "index_text, expect",
    [
        ("", "empty"),
        ("image,lens_position\n", "no frames"),
        ("image,lens_position\nframe_0000.png,nan\n", "not finite"),
        ("image,lens_position\nframe_0000.png,abc\n", "not a number"),
        ("image\nframe_0000.png\n", "missing column"),
        ("image,lens_position\nmissing.png,400\n", "not found"),
        ("image,lens_position\ngarbage.png,400\n", "unreadable"),
        ("image,lens_position\nframe_0000.png,400\nsmall.png,404\n", "size"),
    ],
)
def test_dff_malformed_sweeps_are_one_line_errors(tmp_path, capsys, calibration_file, index_text, expect):
    sweep = tmp_path / "sweep"
    write_sweep_dir(sweep, _sweep_frames(431.0, [400.0]), [400.0])
    (sweep / "garbage.png").write_bytes(b"not an image")
    cv2.imwrite(str(sweep / "small.png"), np.zeros((10, 10), np.uint8))
    (sweep / "sweep.csv").write_text(index_text)
    line = _one_line_error(*_run(capsys, "dff", str(sweep), "--calibration", str(calibration_file))[::2])
    assert expect in line
    assert "sweep.csv" in line or "sweep" in line


def test_dff_missing_folder_and_bad_roi(tmp_path, capsys, calibration_file):
    _one_line_error(*_run(capsys, "dff", str(tmp_path / "nothing"), "--calibration", str(calibration_file))[::2])
    positions = np.arange(400.0, 430.0, 3.0)
    write_sweep_dir(tmp_path / "s", _sweep_frames(415.0, positions), positions)
    line = _one_line_error(*_run(capsys, "dff", str(tmp_path / "s"), "--calibration", str(calibration_file),
                                 "--roi", "0,0,5000,10")[::2])
    assert "roi" in line.lower()
    _one_line_error(*_run(capsys, "dff", str(tmp_path / "s"), "--calibration", str(calibration_file),
                          "--roi", "1,2,3")[::2])


def test_calibrate_two_point_and_one_step_from_the_command_line(tmp_path, capsys):
    model = LinearDioptreModel.fcam_n900()
    rows = [(d, model.lens_position(d)) for d in (70, 100, 150, 250, 400)]
    samples = tmp_path / "samples.csv"
    samples.write_text("distance_mm,lens_position\n" + "".join(f"{d},{p}\n" for d, p in rows))
    assert main(["calibrate", str(samples), "--model", "two-point", "--focal-length-mm", "5.2", "--near-mm", "70",
                 "--far-mm", "250", "--out", str(tmp_path / "two.json")]) == 0
    two = load_calibration(tmp_path / "two.json")
    assert two.object_distance_mm(model.lens_position(250.0)) == pytest.approx(250.0, rel=1e-6)
    units = tmp_path / "units.csv"
    units.write_text("distance_mm,lens_position,unit\n" + "".join(f"{d},{p + off},{name}\n" for name, off in
                                                                 (("a", 0.0), ("b", 9.0)) for d, p in rows))
    assert main(["calibrate", str(units), "--model", "hyperbolic-one-step", "--out", str(tmp_path / "one.json")]) == 0
    one = load_calibration(tmp_path / "one.json")
    assert one.kind == "hyperbolic-one-step"
    # without the unit column the one-step model has no per-unit reference: a one-line error
    code = main(["calibrate", str(samples), "--model", "hyperbolic-one-step", "--out", str(tmp_path / "x.json")])
    assert code == 1 and "unit" in capsys.readouterr().err
