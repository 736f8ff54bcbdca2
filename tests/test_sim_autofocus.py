"""Contrast hill-climb autofocus: synthetic focus curves (exact) and the rendered N900 poster (noise-free / noisy)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slamscale.errors import InvalidInputError
from slamscale.sim.actuator import Actuator, ActuatorImperfections, make_units
from slamscale.sim.autofocus import AfStatus, HillClimbConfig, hill_climb_autofocus, laplacian_variance
from slamscale.sim.cameras import nokia_n900
from slamscale.sim.defocus import SensorNoise, planar_focus_probe
from slamscale.sim.textures import poster_texture

RANGE = (227.0, 862.0)


def _curve(peak, width=20.0):
    return lambda p: 100.0 * math.exp(-0.5 * ((p - peak) / width) ** 2) + 1.0


@pytest.mark.parametrize("peak", [240.3, 400.0, 517.6, 850.2])
@pytest.mark.parametrize("start", ["far", "near", "current"])
def test_synthetic_curve_lands_within_a_fine_step(peak, start):
    cfg = HillClimbConfig(coarse_step=32.0, fine_step=8.0, start=start)
    res = hill_climb_autofocus(_curve(peak), RANGE, cfg, start_position=600.0)
    assert res.success and res.status is AfStatus.LOCKED
    assert abs(res.locked_position - peak) <= 4.5  # best sample on an 8-unit grid, integer codes
    assert res.locked_position == int(res.locked_position)
    assert res.n_frames == len(res.positions) == len(res.focus_values) <= cfg.max_frames
    assert res.positions[-1] == res.locked_position  # the lens was moved to the lock


def test_quadratic_pick_is_sub_step():
    cfg = HillClimbConfig(coarse_step=32.0, fine_step=8.0, final_pick="quadratic", position_quantum=0.0,
                          move_to_lock=False)
    for peak in (401.3, 455.55, 612.9):
        res = hill_climb_autofocus(_curve(peak, width=25.0), RANGE, cfg)
        assert abs(res.locked_position - peak) < 0.6


def test_coarse_scan_stops_after_the_peak():
    cfg = HillClimbConfig(coarse_step=32.0, fine_step=8.0)
    res = hill_climb_autofocus(_curve(300.0), RANGE, cfg)
    assert max(res.positions) < 420.0  # stopped by the contrast ratio long before the near end
    assert res.positions[0] == RANGE[0]


def test_flat_curve_and_frame_budget_fail_with_reason():
    cfg = HillClimbConfig(coarse_step=32.0, fine_step=8.0)
    res = hill_climb_autofocus(lambda p: 5.0, RANGE, cfg)
    assert not res.success and res.status is AfStatus.FLAT_CURVE and "flat" in res.reason
    res = hill_climb_autofocus(_curve(800.0), RANGE, HillClimbConfig(coarse_step=32.0, fine_step=8.0, max_frames=5))
    assert not res.success and res.status is AfStatus.FRAME_BUDGET and res.n_frames == 5


def test_bad_inputs_raise():
    with pytest.raises(InvalidInputError):
        HillClimbConfig(coarse_step=0.0, fine_step=0.0)
    with pytest.raises(InvalidInputError):
        HillClimbConfig(coarse_step=8.0, fine_step=16.0)
    with pytest.raises(InvalidInputError, match="start"):
        HillClimbConfig(coarse_step=8.0, fine_step=2.0, start="middle")
    with pytest.raises(InvalidInputError, match="final_pick"):
        HillClimbConfig(coarse_step=8.0, fine_step=2.0, final_pick="mean")
    cfg = HillClimbConfig(coarse_step=32.0, fine_step=8.0, start="current")
    with pytest.raises(InvalidInputError, match="start_position"):
        hill_climb_autofocus(_curve(400.0), RANGE, cfg)
    with pytest.raises(InvalidInputError, match="non-finite"):
        hill_climb_autofocus(lambda p: math.nan, RANGE, HillClimbConfig(coarse_step=32.0, fine_step=8.0))
    with pytest.raises(InvalidInputError, match="coarse step"):
        hill_climb_autofocus(_curve(400.0), (300.0, 310.0), HillClimbConfig(coarse_step=32.0, fine_step=8.0))
    with pytest.raises(InvalidInputError):
        laplacian_variance(np.zeros((3, 3, 3)))


def test_from_dioptres_uses_the_published_map():
    cfg = HillClimbConfig.from_dioptres(nokia_n900().actuator)
    assert cfg.coarse_step == pytest.approx(1.0 / 0.0315) and cfg.fine_step == pytest.approx(0.25 / 0.0315)


@pytest.mark.parametrize("u", [70.0, 300.0])
def test_rendered_poster_noise_free_ideal_actuator(u, rng):
    m = nokia_n900()
    act = Actuator.for_module(m, None, rng)
    probe = planar_focus_probe(m, act, poster_texture(0), u, laplacian_variance, noise=SensorNoise(enabled=False))
    cfg = HillClimbConfig.from_dioptres(m.actuator)
    res = hill_climb_autofocus(probe, m.actuator.af_range, cfg)
    truth = m.position_for_distance_mm(u)
    assert res.success
    assert abs(res.locked_position - truth) <= cfg.fine_step


def test_rendered_poster_noisy_realistic_unit():
    """Default imperfections and sensor noise: the lock stays within a few codes of the unit's truth (the
    hysteresis of the downward fine pass and 1-code jitter dominate; DoF is ~+-14 ticks)."""
    m = nokia_n900()
    rng = np.random.default_rng(99)
    unit = make_units(m.actuator, 1, rng, ActuatorImperfections())[0]
    act = Actuator.for_module(m, unit, rng)
    cfg = HillClimbConfig.from_dioptres(m.actuator)
    errors = []
    for u in (150.0, 300.0):
        probe = planar_focus_probe(m, act, poster_texture(0), u, laplacian_variance, rng)
        res = hill_climb_autofocus(probe, m.actuator.af_range, cfg)
        assert res.success
        errors.append(res.locked_position - unit.static_position_for_distance_mm(u, m.focal_length_mm))
    assert max(abs(e) for e in errors) <= 2 * cfg.fine_step
