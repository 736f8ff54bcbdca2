"""Property: every reader, given any mutation of a valid input, returns a valid object or raises a slamscale error
(one line for the CLI), never a traceback from deep inside Python, numpy or OpenCV.

Inputs are valid files with random edits: characters deleted, tokens that break parsers (nan, inf, 1e309, booleans,
empty fields, a NUL, a BOM, a non-ASCII digit) inserted, lines dropped or duplicated, JSON values replaced by values
of any other type. Example counts are modest so the suite stays fast; FUZZ_EXAMPLES=2000 searches deeper.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from slamscale.errors import SlamScaleError

FUZZ = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", 40)), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                       HealthCheck.too_slow])
TOKENS = ["nan", "NaN", "inf", "-inf", "1e309", "-1", "0", "1e-320", "", ",", " ", "x", "\t", "#", "\x00", "\ufeff",
          "\u0663", "true", "null", "9" * 30, "-0", "1,2", "\n", "0x10", "1_000"]
JSON_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20),
                        st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4),
                        st.lists(st.one_of(st.integers(-5, 5), st.floats(), st.booleans()), max_size=4),
                        st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


@st.composite
def mutated_text(draw, text: str) -> str:
    """``text`` with 1-3 random edits."""
    for _ in range(draw(st.integers(1, 3))):
        lines = text.split("\n")
        kind = draw(st.sampled_from(["delete", "insert", "replace_field", "drop_line", "dup_line"]))
        if kind == "delete" and text:
            i = draw(st.integers(0, len(text) - 1))
            text = text[:i] + text[i + draw(st.integers(1, 8)):]
        elif kind == "insert":
            i = draw(st.integers(0, len(text)))
            text = text[:i] + draw(st.sampled_from(TOKENS)) + text[i:]
        elif kind == "replace_field":
            k = draw(st.integers(0, len(lines) - 1))
            sep = "," if "," in lines[k] else " "
            fields = lines[k].split(sep)
            fields[draw(st.integers(0, len(fields) - 1))] = draw(st.sampled_from(TOKENS))
            lines[k] = sep.join(fields)
            text = "\n".join(lines)
        elif kind == "drop_line" and len(lines) > 1:
            del lines[draw(st.integers(0, len(lines) - 1))]
            text = "\n".join(lines)
        elif kind == "dup_line":
            k = draw(st.integers(0, len(lines) - 1))
            lines.insert(k, lines[k])
            text = "\n".join(lines)
    return text


@st.composite
def mutated_json(draw, data):
    """``data`` (a JSON object) with one value replaced, one key deleted, or one unknown key added, at any depth."""
    data = json.loads(json.dumps(data))
    node = data
    while isinstance(node, dict) and node:
        key = draw(st.sampled_from(sorted(node)))
        if isinstance(node[key], dict) and node[key] and draw(st.booleans()):
            node = node[key]
            continue
        kind = draw(st.sampled_from(["replace", "delete", "add"]))
        if kind == "replace":
            node[key] = draw(JSON_VALUES)
        elif kind == "delete":
            del node[key]
        else:
            node[draw(st.text(min_size=1, max_size=5))] = draw(JSON_VALUES)
        break
    return data


def _expect_clean(call):
    """Run ``call``: a result, or a SlamScaleError whose message is one line (the CLI prints it as is)."""
    try:
        return call()
    except SlamScaleError as exc:
        message = str(exc)
        assert message.strip() and "\n" not in message, repr(message)
        return None


def _dump(obj) -> str:
    return json.dumps(obj, allow_nan=True)


# --- TUM trajectory --------------------------------------------------------------------------------------------------
TUM_TEXT = "# timestamp tx ty tz qx qy qz qw\n" + "".join(
    f"{1.0 + k / 30:.6f} {0.1 * k} 0.2 -0.3 0 0 {math.sin(0.01 * k):.8f} {math.cos(0.01 * k):.8f}\n" for k in range(6))


@FUZZ
@given(text=mutated_text(TUM_TEXT))
def test_tum_trajectory_reader(tmp_path, text):
    from slamscale.trajectory import Trajectory

    path = tmp_path / "t.txt"
    path.write_text(text, encoding="utf-8", errors="surrogateescape")
    for duplicates in ("keep_first", "error"):
        traj = _expect_clean(lambda: Trajectory.read_tum(path, duplicates=duplicates))
        if traj is not None:
            assert len(traj) >= 1 and np.all(np.diff(traj.timestamps_s) > 0)
            assert np.all(np.isfinite(traj.positions_m)) and np.allclose(
                np.linalg.norm(traj.quaternions_xyzw, axis=1), 1.0)


# --- calibration JSON and samples CSV -----------------------------------------------------------------------------------
def _valid_calibrations() -> list[dict]:
    from slamscale.calibration import (HyperbolicModel, HyperbolicOneStepModel, LinearDioptreModel,
                                       ThinLensActuatorModel, TwoPointThinLens)

    thin = ThinLensActuatorModel(5.2, 0.00093, 227.0, (227.0, 800.0))
    return [m.to_dict() for m in (
        HyperbolicModel(31746.0, 227.0, (227.0, 800.0)), LinearDioptreModel.fcam_n900(), thin,
        TwoPointThinLens.from_two_focusings(5.2, (70.0, thin.lens_position(70.0)), (250.0, thin.lens_position(250.0))),
        HyperbolicOneStepModel(-31746.0, 453.5, 70.0, (-450.0, 0.0)))]


@FUZZ
@given(data=st.data(), which=st.integers(0, 4), as_text=st.booleans())
def test_calibration_json_reader(tmp_path, data, which, as_text):
    from slamscale.calibration import load_calibration

    valid = _valid_calibrations()[which]
    text = data.draw(mutated_text(_dump(valid))) if as_text else _dump(data.draw(mutated_json(valid)))
    path = tmp_path / "cal.json"
    path.write_text(text, encoding="utf-8", errors="surrogateescape")
    model = _expect_clean(lambda: load_calibration(path))
    rng = _expect_clean(lambda: model.position_range) if model is not None else None  # pooled one-step: none
    if rng is not None:
        for p in np.linspace(rng[0], rng[1], 5):
            u = _expect_clean(lambda: model.object_distance_mm(float(p)))
            assert u is None or u > 0


SAMPLES_TEXT = "distance_mm,lens_position,unit\n" + "".join(
    f"{d},{31746.0 / d + 227.0 + 3 * u},{'AB'[u]}\n" for u in (0, 1) for d in (70, 100, 150, 250, 400))


@FUZZ
@given(text=mutated_text(SAMPLES_TEXT))
def test_samples_csv_reader_and_fit(tmp_path, text):
    from slamscale.calibration import (fit_calibration, per_unit_reference_positions, read_samples_csv,
                                       read_unit_samples_csv)

    path = tmp_path / "s.csv"
    path.write_text(text, encoding="utf-8", errors="surrogateescape")
    samples = _expect_clean(lambda: read_samples_csv(path))
    if samples is not None:
        u, p = samples
        assert np.all(np.isfinite(u)) and np.all(u > 0) and np.all(np.isfinite(p))
        for kind in ("hyperbolic", "thin-lens-actuator"):
            _expect_clean(lambda: fit_calibration(kind, u, p, focal_length_mm=5.2).report())
    units = _expect_clean(lambda: read_unit_samples_csv(path))
    if units is not None:
        _expect_clean(lambda: fit_calibration("hyperbolic-one-step", units[0], units[1], reference_positions=
                                              per_unit_reference_positions(*units, reference_distance_mm=70.0)))


# --- sweep folder ---------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sweep_images(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sweep_images")
    rng = np.random.default_rng(0)
    texture = (rng.random((32, 40)) * 255).astype(np.uint8)
    for k in range(5):
        cv2.imwrite(str(folder / f"f{k}.png"), cv2.GaussianBlur(texture, (0, 0), 0.5 + abs(k - 2)))
    return folder


@FUZZ
@given(text=mutated_text("image,lens_position,timestamp_s\n" +
                         "".join(f"f{k}.png,{300 + 10 * k},{0.1 * k}\n" for k in range(5))),
       damage=st.sampled_from([None, "truncate", "garbage"]))
def test_sweep_folder_reader(tmp_path, sweep_images, text, damage):
    from slamscale.calibration import LinearDioptreModel
    from slamscale.dff import observation_from_sweep
    from slamscale.sweep_io import read_sweep_dir

    folder = tmp_path / "sweep"
    shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(sweep_images, folder)
    (folder / "sweep.csv").write_text(text, encoding="utf-8", errors="surrogateescape")
    if damage == "truncate":
        data = (folder / "f2.png").read_bytes()
        (folder / "f2.png").write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        (folder / "f1.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(200)))
    recording = _expect_clean(lambda: read_sweep_dir(folder))
    if recording is not None:
        assert len(recording.frames) == len(recording.lens_positions) >= 1
        model = LinearDioptreModel.fcam_n900()
        _expect_clean(lambda: observation_from_sweep(list(recording.frames), recording.lens_positions, model,
                                                     timestamps_s=recording.timestamps_s))


# --- session folder -----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_session(tmp_path_factory):
    from slamscale.camera import PinholeCamera
    from slamscale.camera_api import AfState, CalibrationLevel, FocusReading, FocusSource, FocusUnit
    from slamscale.sequences import LensInfo, SessionWriter

    path = tmp_path_factory.mktemp("small") / "s"
    camera = PinholeCamera(40, 30, 40.0, 40.0, 19.5, 14.5)
    rng = np.random.default_rng(2)
    with SessionWriter(path, camera, LensInfo(5.2, 2.8, 1.4), "motor_count") as w:
        for k in range(4):
            reading = FocusReading(300.0 + k, FocusUnit.MOTOR_COUNT, CalibrationLevel.UNCALIBRATED,
                                   FocusSource.SIMULATOR, af_state=AfState.LOCKED if k else AfState.SCANNING)
            pose = np.eye(4)
            pose[0, 3] = 0.01 * k
            w.add_frame(k / 30.0, (rng.random((30, 40)) * 255).astype(np.uint8), focus=reading, world_from_cam=pose,
                        depth_m=np.full((30, 40), 0.5), focus_fom=10.0 + k, pitch_deg=5.0)
    return path


def _read_whole_sequence(path: Path):
    from slamscale.sequences import open_sequence

    seq = open_sequence(path)
    for i in range(len(seq)):
        image = seq.image(i)
        assert image.shape[:2] == (seq.camera.height_px, seq.camera.width_px)
        seq.focus(i), seq.focus_fom(i), seq.pitch_deg(i), seq.depth_m(i), seq.groundtruth_world_from_cam(i)
    seq.focus_setup
    return seq


def _damaged_copy(source: Path, folder: Path, target: str, data) -> Path:
    """A fresh copy of ``source`` with ``target`` damaged: a PNG truncated, a text file mutated."""
    shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(source, folder)
    p = folder / target
    if p.suffix == ".png":
        raw = p.read_bytes()
        p.write_bytes(raw[: data.draw(st.integers(0, len(raw) - 1))])
    elif p.exists():
        p.write_text(data.draw(mutated_text(p.read_text())), encoding="utf-8", errors="surrogateescape")
    return folder


@FUZZ
@given(data=st.data(), target=st.sampled_from(["session.json", "frames.csv", "groundtruth.txt", "focus_truth.json",
                                               "images/000002.png", "depth/000001.png"]))
def test_session_reader(tmp_path, small_session, data, target):
    folder = _damaged_copy(small_session, tmp_path / "s", target, data)
    if target == "session.json" and data.draw(st.booleans()):  # a JSON-level change instead of a textual one
        meta = json.loads((small_session / "session.json").read_text())
        (folder / "session.json").write_text(_dump(data.draw(mutated_json(meta))))
    _expect_clean(lambda: _read_whole_sequence(folder))


# --- TUM RGB-D and EuRoC folders ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_tum(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tum") / "tum"
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    rng = np.random.default_rng(3)
    rgb, depth = [], []
    for k in range(3):
        t = 1.0 + k / 30
        cv2.imwrite(str(folder / "rgb" / f"{k}.png"), (rng.random((30, 40, 3)) * 255).astype(np.uint8))
        cv2.imwrite(str(folder / "depth" / f"{k}.png"), np.full((30, 40), 5000, np.uint16))
        rgb.append(f"{t:.6f} rgb/{k}.png")
        depth.append(f"{t + 0.001:.6f} depth/{k}.png")
    (folder / "rgb.txt").write_text("# timestamp filename\n" + "\n".join(rgb) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth) + "\n")
    (folder / "groundtruth.txt").write_text(TUM_TEXT)
    (folder / "camera.yaml").write_text("width: 40\nheight: 30\nfx: 40.0\nfy: 40.0\ncx: 19.5\ncy: 14.5\n"
                                        "distortion: [0.1, -0.05, 0.0, 0.0, 0.0]\ndepth_scale: 5000.0\n")
    return folder


@FUZZ
@given(data=st.data(), target=st.sampled_from(["rgb.txt", "depth.txt", "groundtruth.txt", "camera.yaml",
                                               "rgb/1.png", "depth/2.png"]))
def test_tum_rgbd_reader(tmp_path, small_tum, data, target):
    _expect_clean(lambda: _read_whole_sequence(_damaged_copy(small_tum, tmp_path / "tum", target, data)))


@pytest.fixture(scope="module")
def small_euroc(tmp_path_factory):
    root = tmp_path_factory.mktemp("euroc")
    cam = root / "mav0" / "cam0"
    (cam / "data").mkdir(parents=True)
    (cam / "sensor.yaml").write_text(
        "sensor_type: camera\nT_BS:\n  cols: 4\n  rows: 4\n  data: [1.0, 0.0, 0.0, 0.1, 0.0, 1.0, 0.0, 0.0,\n"
        "         0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]\nrate_hz: 20\nresolution: [40, 30]\n"
        "camera_model: pinhole\nintrinsics: [40.0, 40.0, 19.5, 14.5]\ndistortion_model: radial-tangential\n"
        "distortion_coefficients: [0.1, -0.05, 0.0, 0.0]\n")
    lines = ["#timestamp [ns],filename"]
    for k in range(3):
        ns = 1_000_000_000 + 50_000_000 * k
        cv2.imwrite(str(cam / "data" / f"{ns}.png"), np.full((30, 40), 80 + k, np.uint8))
        lines.append(f"{ns},{ns}.png")
    (cam / "data.csv").write_text("\n".join(lines) + "\n")
    gt = root / "mav0" / "state_groundtruth_estimate0"
    gt.mkdir()
    (gt / "data.csv").write_text("#timestamp, p_x, p_y, p_z, q_w, q_x, q_y, q_z\n"
                                 "1000000000,1,2,3,1,0,0,0\n1050000000,1,2,3.1,1,0,0,0\n1100000000,1,2,3.2,1,0,0,0\n")
    return root


@FUZZ
@given(data=st.data(), target=st.sampled_from(["mav0/cam0/data.csv", "mav0/cam0/sensor.yaml",
                                               "mav0/state_groundtruth_estimate0/data.csv",
                                               "mav0/cam0/data/1050000000.png"]))
def test_euroc_reader(tmp_path, small_euroc, data, target):
    _expect_clean(lambda: _read_whole_sequence(_damaged_copy(small_euroc, tmp_path / "euroc", target, data)))
