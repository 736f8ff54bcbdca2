"""VCM actuator of one unit: hysteresis, gravity, quantisation, jitter, spread, spring non-linearity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slamscale.errors import InvalidInputError, OutOfRangeError
from slamscale.sim.actuator import Actuator, ActuatorImperfections, ActuatorUnit, make_units
from slamscale.sim.cameras import nokia_n900


def _only(**kw) -> ActuatorImperfections:
    base = dict(quantisation=False, hysteresis_units=0.0, gravity_offset_units=0.0, settling_jitter_units=0.0,
                gain_spread=0.0, offset_spread_units=0.0, nonlinearity=0.0, nonlinearity_spread=0.0)
    base.update(kw)
    return ActuatorImperfections(**base)


def test_ideal_unit_reproduces_module_truth(rng):
    m = nokia_n900()
    act = Actuator.for_module(m, None, rng)
    for p in (227.0, 300.5, 716.9, 861.0):
        v = act.move_to(p)
        assert v == pytest.approx(m.image_distance_mm_at(p), abs=1e-12)
        assert act.in_focus_distance_mm() == pytest.approx(m.in_focus_distance_mm_at(p), rel=1e-12)
    # the focal length defaults to the one implied by the spec's first-order gain
    assert Actuator(ActuatorUnit(m.actuator), rng)._f_mm == pytest.approx(5.2, rel=1e-12)


def test_hysteresis_differs_by_twice_the_offset(rng):
    m = nokia_n900()
    h = 3.0
    act = Actuator.for_module(m, ActuatorUnit(m.actuator, imperfections=_only(hysteresis_units=h)), rng)
    act.move_to(400.0)
    v_from_below = act.move_to(500.0)
    assert act.last_direction == 1 and act.effective_position == pytest.approx(500.0 - h)
    act.move_to(600.0)
    v_from_above = act.move_to(500.0)
    assert act.last_direction == -1 and act.effective_position == pytest.approx(500.0 + h)
    assert v_from_above - v_from_below == pytest.approx(2 * h * m.actuator.gain_mm_per_unit, rel=1e-9)
    # no motion keeps the last approach direction
    assert act.move_to(500.0) == pytest.approx(v_from_above)


def test_gravity_offset_changes_sign_with_pitch(rng):
    m = nokia_n900()
    g = 5.0
    unit = ActuatorUnit(m.actuator, imperfections=_only(gravity_offset_units=g))
    v = {}
    for pitch in (-90.0, 0.0, 90.0, 30.0):
        act = Actuator.for_module(m, unit, rng, pitch_deg=pitch)
        act.move_to(500.0)
        v[pitch] = act.effective_position - 500.0
    assert v[0.0] == pytest.approx(0.0, abs=1e-12)
    assert v[90.0] == pytest.approx(-g) and v[-90.0] == pytest.approx(+g)  # looking down: lens sags outwards
    assert v[30.0] == pytest.approx(-g * 0.5)
    act = Actuator.for_module(m, unit, rng)
    act.move_to(500.0)
    act.set_pitch_deg(-90.0)
    act.move_to(500.0)
    assert act.effective_position == pytest.approx(505.0)


def test_quantisation_rounds_commanded_codes(rng):
    m = nokia_n900()
    act = Actuator.for_module(m, ActuatorUnit(m.actuator, imperfections=_only(quantisation=True)), rng)
    assert act.move_to(500.4) == pytest.approx(m.image_distance_mm_at(500.0))
    assert act.commanded_position == 500.0
    act.move_to(500.6)
    assert act.commanded_position == 501.0


def test_settling_jitter_statistics():
    m = nokia_n900()
    rng = np.random.default_rng(7)
    act = Actuator.for_module(m, ActuatorUnit(m.actuator, imperfections=_only(settling_jitter_units=1.0)), rng)
    eff = []
    for _ in range(2000):
        act.move_to(500.0)
        eff.append(act.effective_position)
    assert np.std(eff) == pytest.approx(1.0, rel=0.08)
    assert np.mean(eff) == pytest.approx(500.0, abs=0.1)


def test_unit_spread_statistics():
    m = nokia_n900()
    imp = ActuatorImperfections()
    units = make_units(m.actuator, 3000, np.random.default_rng(3), imp)
    gains = np.array([u.gain_scale for u in units])
    offs = np.array([u.offset_units for u in units])
    nls = np.array([u.nonlinearity for u in units])
    assert gains.std() == pytest.approx(imp.gain_spread, rel=0.08) and gains.mean() == pytest.approx(1, abs=0.003)
    assert offs.std() == pytest.approx(imp.offset_spread_units, rel=0.08) and abs(offs.mean()) < 0.5
    assert nls.mean() == pytest.approx(imp.nonlinearity, abs=0.001)
    again = make_units(m.actuator, 3, np.random.default_rng(3), imp)
    assert again == units[:3]
    assert all(u.imperfections == imp for u in units[:5])


def test_nonlinearity_inverse_and_breaks_two_point_calibration():
    m = nokia_n900()
    f = m.focal_length_mm
    residual = {}
    for nl in (0.0, 0.03):
        unit = ActuatorUnit(m.actuator, gain_scale=1.02, offset_units=-6.0, nonlinearity=nl)
        for u in (70.0, 150.0, 400.0):
            p = unit.static_position_for_distance_mm(u, f)
            v = unit.static_image_distance_mm(p, f)
            assert f * v / (v - f) == pytest.approx(u, rel=1e-10)
        # paper mode 1: two-point thin-lens calibration (v linear in code) at 70 and 250 mm, evaluated at 150 mm
        p70, p250 = (unit.static_position_for_distance_mm(u, f) for u in (70.0, 250.0))
        v70, v250 = (m.lens.image_distance_mm(u) for u in (70.0, 250.0))
        p150 = unit.static_position_for_distance_mm(150.0, f)
        v150 = v250 + (p150 - p250) * (v70 - v250) / (p70 - p250)
        residual[nl] = abs(f * v150 / (v150 - f) - 150.0) / 150.0
    assert residual[0.0] < 1e-9
    assert residual[0.03] > 1e-3


def test_bad_inputs_raise(rng):
    m = nokia_n900()
    act = Actuator.for_module(m, None, rng)
    with pytest.raises(OutOfRangeError):
        act.move_to(1024.0)
    with pytest.raises(OutOfRangeError):
        act.move_to(-1.0)
    with pytest.raises(InvalidInputError):
        act.move_to(math.nan)
    with pytest.raises(InvalidInputError):
        ActuatorImperfections(hysteresis_units=-1.0)
    with pytest.raises(InvalidInputError):
        ActuatorUnit(m.actuator, gain_scale=0.0)
    with pytest.raises(InvalidInputError):
        make_units(m.actuator, 0, rng)
    with pytest.raises(InvalidInputError):
        ActuatorUnit(m.actuator).static_position_for_distance_mm(5.0, 5.2)
