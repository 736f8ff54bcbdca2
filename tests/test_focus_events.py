"""AF lock events -> DFF observations: the hunt's fine run, the peak fit cascade, honest fallbacks, sigma override."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slamscale.calibration import LinearDioptreModel
from slamscale.camera_api import AfState, CalibrationLevel, FocusReading, FocusSource, FocusUnit
from slamscale.dff import DffSource, DffStatus
from slamscale.errors import InvalidInputError
from slamscale.focus_events import (AfLockDetector, DffMethod, FocusLockEvent, HuntSamples, LockObservationConfig,
                                    fine_run_indices, observation_from_lock_event)
from slamscale.sim.autofocus import HillClimbConfig, hill_climb_autofocus
from slamscale.sim.cameras import nokia_n900

MODEL = LinearDioptreModel.fcam_n900()
SPEC = nokia_n900().actuator


def _hunt(peak: float, sigma: float = 12.0, *, coarse_level: float = 1.0, noise: float = 0.0,
          rng: np.random.Generator | None = None) -> FocusLockEvent:
    """A real N900 hill climb (1 D / 0.25 D from the far end) on a Gaussian focus curve; ``coarse_level`` scales the
    FoM of the coarse pass (the scene in the AF window changed before the fine pass), ``noise`` is relative."""
    state = {"last": -math.inf, "fine": False}

    def measure(p: float) -> float:
        state["fine"] = state["fine"] or p < state["last"]  # from the far end, the coarse pass only climbs
        state["last"] = p
        level = 1.0 if state["fine"] else coarse_level
        value = level * (0.2 + math.exp(-0.5 * ((p - peak) / sigma) ** 2))
        return value * (1.0 + noise * float(rng.standard_normal())) if noise else value

    result = hill_climb_autofocus(measure, SPEC.af_range, HillClimbConfig.from_dioptres(SPEC))
    assert result.success
    positions = list(result.positions) + [result.locked_position]  # the LOCKED frame is measured there too
    foms = list(result.focus_values) + [result.focus_values[-1]]
    return FocusLockEvent(len(positions), 1.0, float(result.locked_position), tuple(positions), tuple(foms))


def test_fine_run_is_the_last_fine_pass_in_one_direction():
    cases = {
        (347, 379, 411, 443, 475, 395, 387, 379, 371, 363, 379, 379): [395, 387, 379, 371, 363],
        (861, 861, 435, 427, 419, 411, 403, 411, 411): [435, 427, 419, 411, 403],
        (411, 443, 379, 347, 315, 283, 331, 339, 347, 355, 363, 363, 363): [331, 339, 347, 355, 363, 363, 363],
        (100, 132, 164, 156, 148, 140): [156, 148, 140],  # 164 was approached from below: other hysteresis
        (100, 132, 164, 132): [100, 132, 164],
    }
    for hunt, expected in cases.items():
        a, b = fine_run_indices(hunt)
        assert list(hunt[a:b]) == expected, hunt
    assert fine_run_indices([400.0, 400.0]) == (2, 2)


def test_fine_run_peak_noise_free_is_exact_where_the_whole_hunt_has_two_maxima():
    # the coarse pass saw a scene with half the FoM: over the whole hunt there are two levels
    event = _hunt(410.3, coarse_level=0.5)
    obs, how = observation_from_lock_event(event, MODEL)
    assert obs.status is DffStatus.OK and obs.source is DffSource.SWEEP and "fine run" in how
    assert obs.lens_position == pytest.approx(410.3, abs=0.05)
    assert obs.distance_mm == pytest.approx(MODEL.object_distance_mm(410.3), rel=1e-3)
    old, _ = observation_from_lock_event(event, MODEL, LockObservationConfig(hunt_samples=HuntSamples.ALL))
    assert not (old.source is DffSource.SWEEP and abs(old.lens_position - 410.3) < 0.5)  # rejected or biased


def test_fine_run_peak_noisy(rng):
    errors = [observation_from_lock_event(_hunt(380.0 + 3 * k, noise=0.003, rng=rng), MODEL)[0].lens_position
              - (380.0 + 3 * k) for k in range(5)]
    assert np.all(np.isfinite(errors)) and np.max(np.abs(errors)) < 3.0, errors


def test_flat_hunt_falls_back_to_the_lock_with_both_reasons(rng):
    positions = tuple(float(p) for p in (227, 259, 291, 323, 315, 307, 299, 291, 291))
    foms = tuple(1.0 + 1e-4 * rng.standard_normal(len(positions)))
    event = FocusLockEvent(9, 0.3, 291.0, positions, foms)
    obs, how = observation_from_lock_event(event, MODEL)
    assert obs.source is DffSource.AF_LOCK and obs.ok and obs.lens_position == 291.0
    assert how.startswith("AF-lock position") and how.count("rejected") == 2 and "flat" in how
    strict = LockObservationConfig(fallback_to_af_lock=False)
    obs, how = observation_from_lock_event(event, MODEL, strict)
    assert obs.status is DffStatus.REJECTED and "fine run" in obs.reason and math.isnan(obs.distance_mm)


def test_calibration_sigma_override():
    event = FocusLockEvent(5, 0.2, 400.0, (400.0, 432.0, 400.0), None)  # no FoM: the AF-lock reading
    cfg = LockObservationConfig(lock_position_sigma=3.0, calibration_position_sigma=2.0)
    default, how = observation_from_lock_event(event, MODEL, cfg)
    assert "no AF figure of merit" in how
    assert default.lens_position_sigma == pytest.approx(math.hypot(3.0, 2.0))
    wide, _ = observation_from_lock_event(event, MODEL, cfg, calibration_position_sigma=8.0)
    assert wide.lens_position_sigma == pytest.approx(math.hypot(3.0, 8.0))
    assert wide.sigma_mm == pytest.approx(MODEL.distance_sigma_mm(400.0, math.hypot(3.0, 8.0)))
    sweep = _hunt(410.0)
    narrow, _ = observation_from_lock_event(sweep, MODEL, calibration_position_sigma=0.0)
    broad, _ = observation_from_lock_event(sweep, MODEL, calibration_position_sigma=6.0)
    assert broad.lens_position_sigma == pytest.approx(math.hypot(narrow.lens_position_sigma, 6.0))
    with pytest.raises(InvalidInputError, match="calibration_position_sigma"):
        observation_from_lock_event(event, MODEL, cfg, calibration_position_sigma=-1.0)
    with pytest.raises(InvalidInputError, match="calibration_position_sigma"):
        observation_from_lock_event(event, MODEL, cfg, calibration_position_sigma=math.nan)


def test_config_rejects_bad_values():
    with pytest.raises(InvalidInputError, match="hunt_samples"):
        LockObservationConfig(hunt_samples=("fine-run", HuntSamples.ALL))  # a string is not the enum
    with pytest.raises(InvalidInputError, match="hunt_samples"):
        LockObservationConfig(hunt_samples=())
    with pytest.raises(InvalidInputError, match="fine_step_factor"):
        LockObservationConfig(fine_step_factor=0.5)
    with pytest.raises(InvalidInputError, match="lock_position_sigma"):
        LockObservationConfig(lock_position_sigma=-1.0)
    with pytest.raises(InvalidInputError, match="method"):
        LockObservationConfig(method="af-lock")  # a string is not the enum (the config loader converts it)
    assert LockObservationConfig(hunt_samples=HuntSamples.ALL).hunt_samples == (HuntSamples.ALL,)


def test_detector_emits_one_event_per_hunt():
    det = AfLockDetector()

    def reading(p, state):
        return FocusReading(p, FocusUnit.MOTOR_COUNT, CalibrationLevel.UNCALIBRATED, FocusSource.SIMULATOR, 0.0,
                            state)

    events = [det.feed(i, i / 30, reading(p, s), fom) for i, (p, s, fom) in enumerate(
        [(300, AfState.SCANNING, 1.0), (332, AfState.SCANNING, 2.0), (324, AfState.LOCKED, 1.5),
         (324, AfState.LOCKED, 1.5)])]
    assert events[:2] == [None, None] and events[3] is None
    assert events[2].hunt_positions == (300.0, 332.0, 324.0) and events[2].hunt_foms == (1.0, 2.0, 1.5)


# --- actuator compensation: approach direction and pitch --------------------------------------------------------

def _reading(p, state):
    return FocusReading(p, FocusUnit.MOTOR_COUNT, CalibrationLevel.UNCALIBRATED, FocusSource.SIMULATOR, 0.0, state)


def _actuator_hunt(peak_neutral: float, pitch_deg: float, h: float = 3.0, g: float = 5.0,
                   with_pitch: bool = True) -> FocusLockEvent:
    """A real hill climb driving a simulated actuator with hysteresis ``h`` and gravity ``g`` at ``pitch_deg``;
    the FoM is a Gaussian of the lens's TRUE (effective) position about ``peak_neutral``; the frames are fed to the
    detector as a stream (INACTIVE start, SCANNING hunt, LOCKED)."""
    from slamscale.sim.actuator import Actuator, ActuatorImperfections, ActuatorUnit

    imp = ActuatorImperfections(True, h, g, 0.0, 0.0, 0.0, 0.0, 0.0)
    module = nokia_n900()
    act = Actuator.for_module(module, ActuatorUnit(SPEC, imperfections=imp), np.random.default_rng(0), pitch_deg)
    frames = [(act.commanded_position, AfState.INACTIVE, None)]

    def measure(p: float) -> float:
        act.move_to(p)
        fom = 0.2 + math.exp(-0.5 * ((act.effective_position - peak_neutral) / 12.0) ** 2)
        frames.append((act.commanded_position, AfState.SCANNING, fom))
        return fom

    result = hill_climb_autofocus(measure, SPEC.af_range, HillClimbConfig.from_dioptres(SPEC))
    assert result.success
    act.move_to(result.locked_position)
    frames.append((act.commanded_position, AfState.LOCKED, frames[-1][2] if frames[-1][0] == act.commanded_position
                   else 0.2 + math.exp(-0.5 * ((act.effective_position - peak_neutral) / 12.0) ** 2)))
    det = AfLockDetector()
    events = [det.feed(i, i / 30, _reading(p, s), fom, pitch_deg if with_pitch else None)
              for i, (p, s, fom) in enumerate(frames)]
    assert sum(e is not None for e in events) == 1
    return events[-1]


def test_detector_records_approach_directions_and_pitch():
    det = AfLockDetector()
    stream = [(300, AfState.LOCKED, -50.0), (332, AfState.SCANNING, -51.0), (332, AfState.SCANNING, -52.0),
              (324, AfState.SCANNING, None), (324, AfState.LOCKED, -54.0)]
    events = [det.feed(i, i / 30, _reading(p, s), 1.0, pitch) for i, (p, s, pitch) in enumerate(stream)]
    event = events[-1]
    assert event.hunt_directions == (1, 1, -1, -1) and event.lock_direction == -1
    assert event.hunt_pitch_deg is None and event.lock_pitch_deg == -54.0  # one hunt frame had no pitch
    assert FocusLockEvent(1, 0.0, 300.0, (300.0,), None).lock_direction == 0  # old-style event: unknown


@pytest.mark.parametrize("pitch_deg", [-55.0, 0.0, 40.0])
def test_compensation_noise_free_recovers_the_neutral_peak(pitch_deg):
    from slamscale.actuator_compensation import ActuatorCompensation

    neutral = 422.2 - 5.0 * math.sin(math.radians(pitch_deg))  # commanded peak 419.2: inside the fine pass
    event = _actuator_hunt(neutral, pitch_deg)
    assert event.fine_run_direction == -1  # the N900 hunt's fine pass comes back from above
    raw, raw_how = observation_from_lock_event(event, MODEL)
    assert raw_how.startswith("sweep peak over the hunt's fine run")
    comp, how = observation_from_lock_event(event, MODEL, compensation=ActuatorCompensation(3.0, 5.0))
    assert comp.ok and how.startswith("sweep peak over the hunt's fine run") and "compensated (from above" in how
    assert comp.lens_position == pytest.approx(neutral, abs=0.1)
    expected_raw_offset = -3.0 + 5.0 * math.sin(math.radians(pitch_deg))  # commanded = neutral + d h + g sin
    assert raw.lens_position - neutral == pytest.approx(expected_raw_offset, abs=0.1)
    # swapped signs make it worse, not better
    for wrong in (ActuatorCompensation(-3.0, 5.0), ActuatorCompensation(3.0, -5.0)):
        bad, _ = observation_from_lock_event(event, MODEL, compensation=wrong)
        assert abs(bad.lens_position - neutral) > 2.0 or (wrong.gravity_units_per_sin_pitch < 0 and pitch_deg == 0.0)


def test_compensation_af_lock_and_sigma_terms():
    from slamscale.actuator_compensation import ActuatorCompensation

    comp = ActuatorCompensation(3.0, 5.0, 0.2, 0.4)
    event = _actuator_hunt(426.5, -60.0)
    lock_cfg = LockObservationConfig(method=DffMethod.AF_LOCK, lock_position_sigma=3.0)
    obs, how = observation_from_lock_event(event, MODEL, lock_cfg, calibration_position_sigma=0.5, compensation=comp)
    d = event.lock_direction
    assert obs.lens_position == pytest.approx(event.lock_position - 3.0 * d + 5.0 * math.sin(math.radians(60.0)))
    assert obs.lens_position_sigma == pytest.approx(math.sqrt(3.0 ** 2 + 0.5 ** 2 + 0.2 ** 2
                                                              + (0.4 * math.sin(math.radians(60.0))) ** 2))
    assert "compensated" in how
    # the sweep's sigma: the compensation's own uncertainty replaces the raw offsets
    plain, how_plain = observation_from_lock_event(event, MODEL, calibration_position_sigma=0.5)
    fitted, how = observation_from_lock_event(event, MODEL, calibration_position_sigma=0.5, compensation=comp)
    assert "fine run" in how_plain.split("(")[0] and "fine run" in how.split("(")[0]
    extra = math.hypot(0.2, 0.4 * math.sin(math.radians(60.0)))
    assert fitted.lens_position_sigma == pytest.approx(math.hypot(plain.lens_position_sigma, extra), rel=1e-6)
    # no pitch in the stream: no gravity correction, the whole gravity term in the sigma
    blind, how = observation_from_lock_event(_actuator_hunt(426.5, -60.0, with_pitch=False), MODEL,
                                             calibration_position_sigma=0.5, compensation=comp)
    assert "pitch unknown" in how and blind.lens_position == pytest.approx(426.5 - 5.0 * math.sin(math.radians(60)),
                                                                          abs=0.1)
    assert blind.lens_position_sigma > math.hypot(plain.lens_position_sigma, 5.0) - 1e-9
    with pytest.raises(InvalidInputError, match="compensation"):
        observation_from_lock_event(event, MODEL, compensation={"hysteresis_units": 3.0})


def test_an_unconfirmed_lock_carries_the_hunt_fine_step_in_its_sigma():
    # a hunt whose figure of merit rises to the last sample: the fit is rejected (peak at the edge)
    positions = (300.0, 332.0, 364.0, 372.0, 380.0, 388.0, 388.0)
    foms = (1.0, 2.0, 3.0, 3.5, 4.0, 4.5, 4.5)
    event = FocusLockEvent(9, 0.3, 388.0, positions, foms)
    cfg = LockObservationConfig(lock_position_sigma=3.0, calibration_position_sigma=2.0)
    obs, how = observation_from_lock_event(event, MODEL, cfg)
    assert "unconfirmed" in how and "rejected" in how
    assert obs.lens_position_sigma == pytest.approx(math.hypot(3.0, 2.0, 8.0))
