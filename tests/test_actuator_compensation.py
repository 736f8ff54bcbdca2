"""ActuatorCompensation: sign conventions against the simulator's actuator, sigma terms, JSON; the session format's
optional per-frame pitch_deg column and actuator_compensation entry (round trip and malformed input)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from slamscale.actuator_compensation import ActuatorCompensation
from slamscale.calibration import LinearDioptreModel
from slamscale.camera import PinholeCamera
from slamscale.camera_api import FocusReading
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.sequences import SessionWriter, read_session
from slamscale.sim.actuator import Actuator, ActuatorImperfections, ActuatorUnit
from slamscale.sim.cameras import nokia_n900

H, G = 3.0, 5.0


def _actuator(pitch_deg: float) -> Actuator:
    imp = ActuatorImperfections(quantisation=True, hysteresis_units=H, gravity_offset_units=G,
                                settling_jitter_units=0.0, gain_spread=0.0, offset_spread_units=0.0,
                                nonlinearity=0.0, nonlinearity_spread=0.0)
    module = nokia_n900()
    return Actuator.for_module(module, ActuatorUnit(module.actuator, imperfections=imp), np.random.default_rng(0),
                               pitch_deg=pitch_deg)


@pytest.mark.parametrize("pitch_deg", [-90.0, -55.0, 0.0, 30.0, 90.0])
@pytest.mark.parametrize("direction", [1, -1])
def test_corrected_position_is_the_simulated_effective_position(pitch_deg, direction):
    act = _actuator(pitch_deg)
    act.move_to(400.0 - 20.0 * direction)  # pre-position on the side ``direction`` approaches from
    act.move_to(400.0)
    assert act.last_direction == direction
    comp = ActuatorCompensation(H, G)
    assert comp.corrected_position(400.0, direction, pitch_deg) == pytest.approx(act.effective_position, abs=1e-9)


def test_swapped_signs_fail_the_convention():
    act = _actuator(-55.0)
    act.move_to(450.0)
    act.move_to(400.0)  # from above, looking down
    right = ActuatorCompensation(H, G).corrected_position(400.0, -1, -55.0)
    for wrong in (ActuatorCompensation(-H, G).corrected_position(400.0, -1, -55.0),
                  ActuatorCompensation(H, -G).corrected_position(400.0, -1, -55.0),
                  ActuatorCompensation(H, G).corrected_position(400.0, +1, -55.0),
                  ActuatorCompensation(H, G).corrected_position(400.0, -1, +55.0)):
        assert abs(wrong - act.effective_position) > 3.0
    assert right == pytest.approx(act.effective_position)


def test_unknown_direction_or_pitch_is_not_corrected_and_costs_sigma():
    comp = ActuatorCompensation(3.0, 5.0, 0.1, 0.2)
    assert comp.corrected_position(400.0, 0, None) == 400.0
    assert comp.corrected_position(400.0, 0, 90.0) == pytest.approx(395.0)
    assert comp.position_sigma(1, 0.0) == pytest.approx(0.1)
    assert comp.position_sigma(-1, -90.0) == pytest.approx(math.hypot(0.1, 0.2))
    assert comp.position_sigma(0, 0.0) == pytest.approx(math.hypot(3.0, 0.1))
    assert comp.position_sigma(1, None) == pytest.approx(math.hypot(0.1, math.hypot(5.0, 0.2)))


def test_bad_input_and_json_round_trip():
    comp = ActuatorCompensation(2.9, 5.1, 0.09, 0.18)
    assert ActuatorCompensation.from_dict(json.loads(json.dumps(comp.to_dict()))) == comp
    for bad in ({"hysteresis_units": 3.0}, {**comp.to_dict(), "extra": 1.0}, [1, 2],
                {**comp.to_dict(), "gravity_sigma_units": -1.0}, {**comp.to_dict(), "hysteresis_units": "3"}):
        with pytest.raises(DataFormatError, match="actuator_compensation"):
            ActuatorCompensation.from_dict(bad, "x.json")
    with pytest.raises(InvalidInputError, match="finite"):
        ActuatorCompensation(math.nan, 5.0)
    for direction in (2, 0.5, True):
        with pytest.raises(InvalidInputError, match="approach_direction"):
            comp.corrected_position(400.0, direction, 0.0)
    with pytest.raises(InvalidInputError, match="radians|pitch_deg"):
        comp.corrected_position(400.0, 1, 120.0)
    with pytest.raises(InvalidInputError, match="position"):
        comp.corrected_position(math.inf, 1, 0.0)


# --- session format: pitch_deg column and actuator_compensation --------------------------------------------------

CAM = PinholeCamera(64, 48, 50.0, 50.0, 31.5, 23.5)


def _write(path, pitches, foms=None, compensation=None, model=LinearDioptreModel.fcam_n900()):
    rng = np.random.default_rng(0)
    foms = foms or [None] * len(pitches)
    with SessionWriter(path, CAM, None, "motor_count", focus_calibration=model,
                       actuator_compensation=compensation) as writer:
        for i, (pitch, fom) in enumerate(zip(pitches, foms)):
            writer.add_frame(0.1 * i, rng.integers(0, 256, size=(48, 64), dtype=np.uint8),
                             FocusReading.from_v4l2_focus_absolute(300 + i), focus_fom=fom, pitch_deg=pitch)


def test_pitch_and_compensation_round_trip(tmp_path):
    comp = ActuatorCompensation(3.1, 4.9, 0.1, 0.2)
    _write(tmp_path / "a", [-55.25, None, 10.0], foms=[1.0, 2.0, None], compensation=comp)
    seq = read_session(tmp_path / "a")
    assert [seq.pitch_deg(i) for i in range(3)] == [-55.25, None, 10.0]
    assert [seq.focus_fom(i) for i in range(3)] == [1.0, 2.0, None]
    assert seq.focus_setup.compensation == comp
    assert (tmp_path / "a" / "frames.csv").read_text().splitlines()[0].endswith(",focus_fom,pitch_deg")
    _write(tmp_path / "b", [-30.0, -31.0])  # pitch without FoM
    seq = read_session(tmp_path / "b")
    assert seq.pitch_deg(1) == -31.0 and seq.focus_fom(1) is None and seq.focus_setup.compensation is None
    assert (tmp_path / "b" / "frames.csv").read_text().splitlines()[0].endswith("af_state,pitch_deg")
    _write(tmp_path / "c", [None, None])  # neither: the five-column format, unchanged
    assert (tmp_path / "c" / "frames.csv").read_text().splitlines()[0].endswith("af_state")
    with pytest.raises(InvalidInputError):
        read_session(tmp_path / "c").pitch_deg(2)


def test_writer_rejects_bad_pitch_and_compensation(tmp_path):
    for pitch in (math.nan, 95.0, -1.6e3):
        with pytest.raises(InvalidInputError, match="pitch_deg"):
            _write(tmp_path / f"p{pitch}", [pitch])
    with pytest.raises(InvalidInputError, match="ActuatorCompensation"):
        _write(tmp_path / "x", [0.0], compensation={"hysteresis_units": 3.0})
    with pytest.raises(InvalidInputError, match="focus_calibration"):
        _write(tmp_path / "y", [0.0], compensation=ActuatorCompensation(3.0, 5.0), model=None)
    assert not any(tmp_path.iterdir())


def _edit_rows(path, edit):
    rows = list(csv.reader((path / "frames.csv").read_text().splitlines()))
    edit(rows)
    (path / "frames.csv").write_text("\n".join(",".join(r) for r in rows) + "\n")


@pytest.mark.parametrize("edit, match", [
    (lambda rows: rows[2].__setitem__(6, "nan"), "NaN"),
    (lambda rows: rows[2].__setitem__(6, "-1.2"), None),  # radians would be in range: accepted, by design
    (lambda rows: rows[2].__setitem__(6, "-100"), "outside"),
    (lambda rows: rows[2].__setitem__(6, "down"), "non-numeric"),
    (lambda rows: rows[0].__setitem__(6, "pitch_rad"), "header"),
    (lambda rows: (rows[0].__setitem__(5, "pitch_deg"), rows[0].__setitem__(6, "focus_fom")), "header"),
])
def test_malformed_pitch_column(tmp_path, edit, match):
    _write(tmp_path / "s", [-50.0, -51.0], foms=[1.0, 2.0])
    _edit_rows(tmp_path / "s", edit)
    if match is None:
        assert read_session(tmp_path / "s").pitch_deg(1) == -1.2
        return
    with pytest.raises(DataFormatError, match=match):
        read_session(tmp_path / "s")


def test_malformed_compensation_in_session_json(tmp_path):
    _write(tmp_path / "s", [0.0], compensation=ActuatorCompensation(3.0, 5.0))
    meta_path = tmp_path / "s" / "session.json"
    meta = json.loads(meta_path.read_text())
    meta["actuator_compensation"]["hysteresis_units"] = None
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DataFormatError, match="actuator_compensation"):
        read_session(tmp_path / "s")
    meta["actuator_compensation"]["hysteresis_units"] = 3.0
    del meta["focus_calibration"]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DataFormatError, match="needs a focus_calibration"):
        read_session(tmp_path / "s")
