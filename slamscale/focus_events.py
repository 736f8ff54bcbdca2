"""Autofocus locks in a stream of per-frame focus readings -> DFF observations.

A recorded session (or a live camera) reports, per frame, the lens position, the AF state (scanning / locked) and
optionally the AF figure of merit (libcamera's ``FocusFoM``: the contrast statistic the ISP computes on the AF window
at full sensor resolution). Each hunt (a run of SCANNING frames) that ends in LOCKED is one lock event. Its DFF
observation comes either from the lock position, as the paper reads ``V4L2_CID_FOCUS_ABSOLUTE`` after a lock
(:attr:`DffMethod.AF_LOCK`), or from a sub-step peak fit of the figure of merit over the hunt's lens positions
(:attr:`DffMethod.SWEEP`), which does not inherit the hill climb's step quantisation.

Which hunt samples the sweep fit uses (``LockObservationConfig.hunt_samples``): a contrast AF hunts with coarse steps
(1 D) and then fine steps (0.25 D) back across the coarse peak while the camera keeps moving. The coarse samples are
frames taken up to a second earlier (other scene content in the AF window, so other FoM levels) and approached from
the other direction (the actuator hysteresis shifts them by twice its value), so one curve over the whole hunt often
shows two maxima. ``HuntSamples.FINE_RUN`` fits only the hunt's last run of fine steps, up to its first reversal: one
approach direction, consecutive frames, around the lock (:func:`fine_run_indices`). ``HuntSamples.ALL`` fits every
sample.
The default tries the fine run, then all samples, then falls back to the AF-lock position; every rejection is kept
with its status and reason in the note.

Actuator compensation (:class:`slamscale.actuator_compensation.ActuatorCompensation`, measured by the unit's
calibration): the detector records for every hunt sample the direction it was approached from (the sign of the last
non-zero change of the commanded position, which a phone knows) and, when the stream has it, the camera pitch
(optical-axis elevation from the IMU). With a compensation, :func:`observation_from_lock_event` removes each
sample's hysteresis before the peak fit and the gravity sag at the fitted samples' mean pitch after it (the AF-lock
position likewise, with its own direction and pitch), so a model fitted on neutral positions reads it; the
observation's position sigma then carries the compensation's own uncertainty instead of the raw offsets.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np

from slamscale.actuator_compensation import ActuatorCompensation
from slamscale.camera_api import DEFAULT_SIGMA_POLICY, AfState, FocusReading
from slamscale.dff import DffObservation, DffSource, DffStatus, observation_from_af_lock, observation_from_peak
from slamscale.errors import InvalidInputError
from slamscale.sweep import FocusCurve, PeakFitConfig, find_peak

log = logging.getLogger(__name__)



class DffMethod(enum.Enum):
    """How a lock event becomes a distance: a sub-step peak of the AF figure of merit over the hunt, or the lock's
    lens position (the paper's reading)."""

    SWEEP = "sweep"
    AF_LOCK = "af-lock"


class HuntSamples(enum.Enum):
    """Which hunt samples a sweep fit uses: the hunt's last run of fine steps in one direction, or every sample."""

    FINE_RUN = "fine-run"
    ALL = "all"


@dataclass(frozen=True)
class FocusLockEvent:
    """One AF hunt that ended in a lock at ``frame_index``. Positions in the reading's lens-position unit.

    hunt_directions: per hunt sample (lock frame included), the direction its commanded position was approached
    from: +1 from below (the lens moved up), -1 from above, 0 unknown (the lens had not moved yet); the lock
    position's is the last entry. hunt_pitch_deg: per hunt sample, the optical-axis elevation (deg, + looking up)
    from the IMU, None when any frame lacks it; lock_pitch_deg: the lock frame's (None when not recorded).
    """

    frame_index: int
    timestamp_s: float
    lock_position: float
    hunt_positions: tuple[float, ...]
    hunt_foms: tuple[float, ...] | None  # None when the stream carries no figure of merit
    hunt_directions: tuple[int, ...] = ()
    hunt_pitch_deg: tuple[float, ...] | None = None
    lock_pitch_deg: float | None = None

    @property
    def lock_direction(self) -> int:
        """Approach direction of the lock position (+1 / -1 / 0 unknown)."""
        return self.hunt_directions[-1] if self.hunt_directions else 0

    @property
    def fine_run_direction(self) -> int:
        """Approach direction of the hunt's fine run (:func:`fine_run_indices` with the default step factor):
        +1 / -1, or 0 when unknown or mixed."""
        start, stop = fine_run_indices(self.hunt_positions)
        return _common_direction(self.hunt_directions[start:stop])


def _common_direction(directions) -> int:
    """+1 / -1 when every direction is that, else 0."""
    values = set(directions)
    return values.pop() if len(values) == 1 and 0 not in values else 0


class AfLockDetector:
    """Feed it one frame at a time; it returns a FocusLockEvent on the first LOCKED frame after SCANNING frames."""

    def __init__(self) -> None:
        self._positions: list[float] = []
        self._foms: list[float | None] = []
        self._directions: list[int] = []
        self._pitches: list[float | None] = []
        self._scanning = False
        self._last_position: float | None = None  # over every frame with a reading, scanning or not
        self._direction = 0

    def feed(self, frame_index: int, timestamp_s: float, reading: FocusReading | None,
             fom: float | None = None, pitch_deg: float | None = None) -> FocusLockEvent | None:
        """pitch_deg: the frame's optical-axis elevation from the IMU (deg, + looking up), None when unknown."""
        if reading is None:
            return None
        position = float(reading.value)
        if self._last_position is not None and position != self._last_position:
            self._direction = 1 if position > self._last_position else -1
        self._last_position = position
        pitch = None if pitch_deg is None or not math.isfinite(pitch_deg) else float(pitch_deg)
        state = reading.af_state
        if state is AfState.SCANNING:
            if not self._scanning:
                self._positions, self._foms, self._scanning = [], [], True
                self._directions, self._pitches = [], []
            self._positions.append(position)
            self._foms.append(None if fom is None or not math.isfinite(fom) else float(fom))
            self._directions.append(self._direction)
            self._pitches.append(pitch)
            return None
        if state is AfState.LOCKED and self._scanning:
            self._scanning = False
            # the lock frame itself is measured at the lock position too
            positions = self._positions + [position]
            foms = self._foms + [None if fom is None or not math.isfinite(fom) else float(fom)]
            pitches = self._pitches + [pitch]
            have_fom = all(f is not None for f in foms)
            have_pitch = all(p is not None for p in pitches)
            return FocusLockEvent(int(frame_index), float(timestamp_s), position, tuple(positions),
                                  tuple(foms) if have_fom else None, tuple(self._directions + [self._direction]),
                                  tuple(pitches) if have_pitch else None, pitch)
        if state is not AfState.LOCKED:
            self._scanning = False  # failed or inactive: the hunt is abandoned
        return None


@dataclass(frozen=True)
class LockObservationConfig:
    """How a lock event becomes a DffObservation.

    method: SWEEP (sub-step peak of the figure of merit over the hunt) or AF_LOCK (the lock position).
    lock_position_sigma: std of an AF-lock position in lens-position units; default: the library's one sigma policy
        (:attr:`slamscale.camera_api.SigmaPolicy.af_lock_position`; see dff.af_lock_position_sigma).
    calibration_position_sigma: std of the lens-position calibration (residual RMS, hysteresis, gravity), added in
        quadrature to either method's position sigma; default: the policy's
        :attr:`~slamscale.camera_api.SigmaPolicy.calibration_position`.
        A session may record its own (``session.json`` ``focus_calibration_sigma``): pass it to
        :func:`observation_from_lock_event` as ``calibration_position_sigma``.
    fallback_to_af_lock: when the sweep peak is rejected, use the lock position instead (the observation's source
        then says AF_LOCK and the pipeline reports why).
    hunt_samples: the sample selections the sweep fit tries, in order, until one gives an accepted peak:
        FINE_RUN (the hunt's last run of fine steps in one direction, :func:`fine_run_indices`, fitted with
        ``fine_run_peak``) and/or ALL (every hunt sample, fitted with ``peak``).
    fine_run_peak: the peak fit of the fine run. Its flatness threshold is lower than a full sweep's: the fine run
        spans only about +-2 fine steps (+-0.5 D) about the peak, over which a contrast FoM changes by ~1-3 %, so
        the 5 % test meant for a sweep across the whole focus curve would reject every fine run (0.5 % here). The
        curve-noise test is off (``flat_noise_factor=0``): it estimates noise from second differences, which on 5
        samples across a peak are the peak's curvature, not noise; the fit's residual sigma carries the noise.
    fine_step_factor: in FINE_RUN, a step is fine when it is at most this factor times the hunt's smallest
        non-zero step (position quantisation makes equal AF steps differ by a unit).
    """

    method: DffMethod = DffMethod.SWEEP
    lock_position_sigma: float = DEFAULT_SIGMA_POLICY.af_lock_position
    calibration_position_sigma: float = DEFAULT_SIGMA_POLICY.calibration_position
    fallback_to_af_lock: bool = True
    peak: PeakFitConfig = field(default_factory=lambda: PeakFitConfig(window_half_width=3, min_samples=5))
    fine_run_peak: PeakFitConfig = field(default_factory=lambda: PeakFitConfig(
        window_half_width=3, min_samples=5, flat_relative_threshold=0.005, flat_noise_factor=0.0))
    hunt_samples: tuple[HuntSamples, ...] = (HuntSamples.FINE_RUN, HuntSamples.ALL)
    fine_step_factor: float = 1.5

    def __post_init__(self) -> None:
        if not isinstance(self.method, DffMethod):
            raise InvalidInputError(f"method must be a DffMethod ({', '.join(m.value for m in DffMethod)}), got "
                                    f"{self.method!r}")
        samples = (self.hunt_samples,) if isinstance(self.hunt_samples, HuntSamples) else tuple(self.hunt_samples)
        if not samples or not all(isinstance(h, HuntSamples) for h in samples):
            raise InvalidInputError(f"hunt_samples must be one or more HuntSamples "
                                    f"({', '.join(h.value for h in HuntSamples)}), got {self.hunt_samples!r}")
        object.__setattr__(self, "hunt_samples", samples)
        for name in ("lock_position_sigma", "calibration_position_sigma"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise InvalidInputError(f"{name} must be a finite number >= 0 (lens-position units), got {value!r}")
        if not (isinstance(self.fine_step_factor, (int, float)) and math.isfinite(self.fine_step_factor)
                and self.fine_step_factor >= 1.0):
            raise InvalidInputError(f"fine_step_factor must be a number >= 1, got {self.fine_step_factor!r}")


def fine_run_indices(positions, fine_step_factor: float = 1.5) -> tuple[int, int]:
    """(start, stop) slice of ``positions`` (the hunt's commanded lens positions in frame order) holding its last
    run of fine steps, cut at the run's first change of direction.

    A step is fine when |step| <= ``fine_step_factor`` x the smallest non-zero |step| of the hunt; repeated
    positions (step 0) continue a run; the last run that moves at all is taken (so the final move to the lock and
    the lock frames after the fine pass do not count). The run's first sample is kept only when the (coarse) move
    into it had the run's direction, so every kept sample was approached from the same side (one hysteresis
    state). Returns (n, n) when the lens never moved.
    """
    pos = np.asarray(positions, dtype=np.float64)
    n = len(pos)
    steps = np.diff(pos)
    moving = np.abs(steps[steps != 0])
    if moving.size == 0:
        return (n, n)
    fine = fine_step_factor * float(moving.min())
    last = max(j for j in range(n - 1) if steps[j] != 0 and abs(steps[j]) <= fine)  # step into sample last + 1
    first = last
    while first > 0 and abs(steps[first - 1]) <= fine:
        first -= 1
    direction = float(np.sign(next(d for d in steps[first:last + 1] if d != 0)))
    stop = first + 1
    for j in range(first + 1, n):
        if abs(steps[j - 1]) > fine or float(np.sign(steps[j - 1])) not in (0.0, direction):
            break
        stop = j + 1
    start = first
    if first > 0 and float(np.sign(steps[first - 1])) not in (0.0, direction):
        start = first + 1
    return (start, stop)


def observation_from_lock_event(event: FocusLockEvent, model, config: LockObservationConfig = LockObservationConfig(),
                                *, calibration_position_sigma: float | None = None,
                                compensation: ActuatorCompensation | None = None) -> tuple[DffObservation, str]:
    """The DFF observation of one lock event, and a note on how it was obtained (for the report).

    calibration_position_sigma: overrides ``config.calibration_position_sigma`` (lens-position units), e.g. with
    the sigma a session records beside its calibration; None keeps the config's. compensation: the unit's measured
    hysteresis and gravity sensitivity; with it the fitted peak (or the lock position) is compensated for its
    approach direction and pitch before ``model`` (which must then be a model of neutral positions) reads it, and
    the compensation's own uncertainty (:meth:`ActuatorCompensation.position_sigma`) is added in quadrature to the
    calibration sigma, which then should be the model's residual after compensation.
    """
    if compensation is not None and not isinstance(compensation, ActuatorCompensation):
        raise InvalidInputError("compensation must be a slamscale.actuator_compensation.ActuatorCompensation or "
                                f"None, got {type(compensation).__name__}")
    cal_sigma = config.calibration_position_sigma
    if calibration_position_sigma is not None:
        cal_sigma = float(calibration_position_sigma)
        if not (math.isfinite(cal_sigma) and cal_sigma >= 0):
            raise InvalidInputError(f"calibration_position_sigma must be finite and >= 0, got "
                                    f"{calibration_position_sigma!r}")
    if config.method is DffMethod.SWEEP:
        if event.hunt_foms is None:
            note = "the stream has no AF figure of merit"
        else:
            notes = []
            for selection in config.hunt_samples:
                obs, what = _sweep_observation(event, model, config, selection, cal_sigma, compensation)
                if obs.status is DffStatus.OK:
                    tried = f" ({'; '.join(notes)})" if notes else ""
                    return obs, f"sweep peak over {what}{tried}"
                notes.append(f"sweep peak over {what} rejected ({obs.reason})")
            note = "; ".join(notes)
        if not config.fallback_to_af_lock:
            return (DffObservation(DffStatus.REJECTED, note, math.nan, math.nan, event.lock_position, math.nan,
                                   DffSource.SWEEP, None, event.timestamp_s), note)
        log.info("frame %d: %s; using the AF-lock position", event.frame_index, note)
        # a peak fit was tried and could not confirm the lock (e.g. the fine run did not bracket the peak): the lock
        # is then known only to the hunt's fine step, which is added to its sigma
        step = _fine_step(event.hunt_positions) if event.hunt_foms is not None else 0.0
        obs, comp_note = _lock_observation(event, model, config, cal_sigma, compensation, unconfirmed_step=step)
        return obs, f"AF-lock position{comp_note}{', unconfirmed' if step else ''} ({note})"
    obs, comp_note = _lock_observation(event, model, config, cal_sigma, compensation)
    return obs, f"AF-lock position{comp_note}"


def _compensation_note(compensation: ActuatorCompensation | None, direction: int, pitch: float | None) -> str:
    if compensation is None:
        return ""
    where = {1: "from below", -1: "from above", 0: "each sample's own direction"}[direction]
    tilt = "pitch unknown" if pitch is None else f"pitch {pitch:+.0f} deg"
    return f", compensated ({where}, {tilt})"


def _fine_step(positions) -> float:
    """The hunt's smallest non-zero lens move (its fine step), 0 when the lens never moved."""
    steps = np.abs(np.diff(np.asarray(positions, dtype=np.float64)))
    steps = steps[steps > 0]
    return float(steps.min()) if steps.size else 0.0


def _lock_observation(event: FocusLockEvent, model, config: LockObservationConfig, cal_sigma: float,
                      compensation: ActuatorCompensation | None, unconfirmed_step: float = 0.0
                      ) -> tuple[DffObservation, str]:
    """The AF-lock observation (compensated for the lock's approach direction and pitch when given).
    ``unconfirmed_step``: added in quadrature to the position sigma when no peak fit confirmed the lock."""
    position = event.lock_position
    sigma = math.hypot(config.lock_position_sigma, cal_sigma, unconfirmed_step)
    note = ""
    if compensation is not None:
        direction, pitch = event.lock_direction, event.lock_pitch_deg
        position = compensation.corrected_position(position, direction, pitch)
        sigma = math.hypot(sigma, compensation.position_sigma(direction, pitch))
        note = _compensation_note(compensation, direction, pitch)
    return observation_from_af_lock(position, model, lens_position_sigma=sigma, timestamp_s=event.timestamp_s), note


def _sweep_observation(event: FocusLockEvent, model, config: LockObservationConfig, selection: HuntSamples,
                       cal_sigma: float, compensation: ActuatorCompensation | None = None
                       ) -> tuple[DffObservation, str]:
    """The sweep observation over one selection of the hunt's samples, and a description of that selection.

    With ``compensation``: each sample's hysteresis is removed before the fit (its own approach direction), the
    gravity sag at the selection's mean pitch (the lock's when the stream has no per-frame pitch) after it."""
    positions, foms = list(event.hunt_positions), list(event.hunt_foms or ())
    directions = list(event.hunt_directions) or [0] * len(positions)
    pitches = list(event.hunt_pitch_deg) if event.hunt_pitch_deg is not None else None
    peak_config = config.peak
    what = f"all {len(positions)} hunt frames"
    if selection is HuntSamples.FINE_RUN:
        start, stop = fine_run_indices(positions, config.fine_step_factor)
        positions, foms, peak_config = positions[start:stop], foms[start:stop], config.fine_run_peak
        directions = directions[start:stop]
        pitches = pitches[start:stop] if pitches is not None else None
        what = f"the hunt's fine run ({stop - start} frames from hunt frame {start})"
    if not positions:
        return (DffObservation(DffStatus.REJECTED, "the hunt never moved the lens", math.nan, math.nan,
                               event.lock_position, math.nan, DffSource.SWEEP, None, event.timestamp_s), what)
    extra_sigma, pitch, direction = cal_sigma, None, 0
    if compensation is not None:
        positions = [compensation.corrected_position(p, d, None) for p, d in zip(positions, directions)]
        pitch = float(np.mean(pitches)) if pitches else event.lock_pitch_deg
        # every sample's hysteresis removed with its own sign: what remains is the estimate's error (std h_sigma)
        direction = 1 if all(d != 0 for d in directions) else 0
        extra_sigma = math.hypot(cal_sigma, compensation.position_sigma(direction, pitch))
    curve = FocusCurve.from_samples(positions, foms)
    peak = find_peak(curve, peak_config)
    if compensation is not None and peak.ok:
        peak = replace(peak, peak_position=compensation.corrected_position(float(peak.peak_position), 0, pitch))
    obs = observation_from_peak(peak, model, extra_position_sigma=extra_sigma, timestamp_s=event.timestamp_s)
    note = ""
    if compensation is not None:
        common = _common_direction(directions)
        note = _compensation_note(compensation, common, pitch)
        if common == 0 and direction == 0:
            note = note.replace("each sample's own direction", "some directions unknown")
    return obs, f"{what}, {len(curve)} distinct positions{note}"
