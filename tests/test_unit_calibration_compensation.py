"""calibrate_unit_with_compensation: up/down sweeps at two pitches measure hysteresis and gravity sensitivity; the
model reads neutral positions."""

from __future__ import annotations

import numpy as np
import pytest

from slamscale.dff_experiment.unit_calibration import calibrate_unit_with_compensation
from slamscale.errors import InvalidInputError
from slamscale.sim.actuator import ActuatorImperfections, ActuatorUnit, make_units
from slamscale.sim.cameras import nokia_n900
from slamscale.sim.defocus import SensorNoise

FAST = dict(distances_mm=(90.0, 150.0, 300.0), roi_size_px=(192, 144))


def test_noise_free_unit_gives_its_hysteresis_and_gravity():
    module = nokia_n900()
    imp = ActuatorImperfections(True, 3.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    unit = ActuatorUnit(module.actuator, imperfections=imp)
    cal = calibrate_unit_with_compensation(module, unit, np.random.default_rng(0), noise=SensorNoise(enabled=False),
                                           **FAST)
    comp = cal.compensation
    assert comp.hysteresis_units == pytest.approx(3.0, abs=0.5)
    assert comp.gravity_units_per_sin_pitch == pytest.approx(5.0, abs=0.7)
    assert len(cal.sweeps) + cal.n_rejected == 12 and {s[2] for s in cal.sweeps} == {1, -1}
    # the model reads neutral (effective) positions: the thin lens of this unit within 1 %
    for u in (100.0, 200.0):
        p_neutral = unit.static_position_for_distance_mm(u, module.focal_length_mm)
        assert cal.model.object_distance_mm(p_neutral) / u - 1.0 == pytest.approx(0.0, abs=0.01)


def test_realistic_unit_noisy_loose():
    module = nokia_n900()
    unit = make_units(module.actuator, 1, np.random.default_rng(11))[0]
    cal = calibrate_unit_with_compensation(module, unit, np.random.default_rng(2), **FAST)
    comp = cal.compensation
    assert abs(comp.hysteresis_units - 3.0) < max(1.0, 4 * comp.hysteresis_sigma_units)
    assert abs(comp.gravity_units_per_sin_pitch - 5.0) < max(1.5, 4 * comp.gravity_sigma_units)
    assert 0 < comp.hysteresis_sigma_units < 1.0 and 0 < comp.gravity_sigma_units < 2.0
    assert cal.fit.rms_position_residual < 2.0


def test_rejects_pitches_that_cannot_separate_gravity():
    module = nokia_n900()
    unit = ActuatorUnit(module.actuator)
    for pitches in ((0.0,), (0.0, 180.0), (30.0, 150.0 - 120.0)):
        with pytest.raises(InvalidInputError, match="pitches_deg"):
            calibrate_unit_with_compensation(module, unit, np.random.default_rng(0), pitches_deg=pitches, **FAST)
    with pytest.raises(InvalidInputError, match="unit"):
        calibrate_unit_with_compensation(module, module.actuator, np.random.default_rng(0))
