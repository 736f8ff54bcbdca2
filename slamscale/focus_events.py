"""Autofocus locks in a stream of per-frame focus readings -> DFF observations.

A recorded session (or a live camera) reports, per frame, the lens position, the AF state (scanning / locked) and
optionally the AF figure of merit (libcamera's ``FocusFoM``: the contrast statistic the ISP computes on the AF window
at full sensor resolution). Each hunt (a run of SCANNING frames) that ends in LOCKED is one lock event. Its DFF
observation comes either from the lock position, as the paper reads ``V4L2_CID_FOCUS_ABSOLUTE`` after a lock
(method "af-lock"), or from a sub-step peak fit of the figure of merit over the hunt's lens positions (method
"sweep"), which does not inherit the hill climb's step quantisation.

Which hunt samples the sweep fit uses (``LockObservationConfig.hunt_samples``): a contrast AF hunts with coarse steps
(1 D) and then fine steps (0.25 D) back across the coarse peak while the camera keeps moving. The coarse samples are
frames taken up to a second earlier (other scene content in the AF window, so other FoM levels) and approached from
the other direction (the actuator hysteresis shifts them by twice its value), so one curve over the whole hunt often
shows two maxima. ``"fine-run"`` fits only the hunt's last run of fine steps, up to its first reversal: one
approach direction, consecutive frames, around the lock (:func:`fine_run_indices`). ``"all"`` fits every sample.
The default tries the fine run, then all samples, then falls back to the AF-lock position; every rejection is kept
with its status and reason in the note.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from slamscale.camera_api import AfState, FocusReading
from slamscale.dff import DffObservation, DffSource, DffStatus, observation_from_af_lock, observation_from_peak
from slamscale.errors import InvalidInputError
from slamscale.sweep import FocusCurve, PeakFitConfig, find_peak

log = logging.getLogger(__name__)

DFF_METHODS = ("sweep", "af-lock")
HUNT_SAMPLES = ("fine-run", "all")


@dataclass(frozen=True)
class FocusLockEvent:
    """One AF hunt that ended in a lock at ``frame_index``. Positions in the reading's lens-position unit."""

    frame_index: int
    timestamp_s: float
    lock_position: float
    hunt_positions: tuple[float, ...]
    hunt_foms: tuple[float, ...] | None  # None when the stream carries no figure of merit


class AfLockDetector:
    """Feed it one frame at a time; it returns a FocusLockEvent on the first LOCKED frame after SCANNING frames."""

    def __init__(self) -> None:
        self._positions: list[float] = []
        self._foms: list[float | None] = []
        self._scanning = False

    def feed(self, frame_index: int, timestamp_s: float, reading: FocusReading | None,
             fom: float | None = None) -> FocusLockEvent | None:
        if reading is None:
            return None
        state = reading.af_state
        if state is AfState.SCANNING:
            if not self._scanning:
                self._positions, self._foms, self._scanning = [], [], True
            self._positions.append(float(reading.value))
            self._foms.append(None if fom is None or not math.isfinite(fom) else float(fom))
            return None
        if state is AfState.LOCKED and self._scanning:
            self._scanning = False
            # the lock frame itself is measured at the lock position too
            positions = self._positions + [float(reading.value)]
            foms = self._foms + [None if fom is None or not math.isfinite(fom) else float(fom)]
            have_fom = all(f is not None for f in foms)
            return FocusLockEvent(int(frame_index), float(timestamp_s), float(reading.value), tuple(positions),
                                  tuple(foms) if have_fom else None)
        if state is not AfState.LOCKED:
            self._scanning = False  # failed or inactive: the hunt is abandoned
        return None


@dataclass(frozen=True)
class LockObservationConfig:
    """How a lock event becomes a DffObservation.

    method: "sweep" (sub-step peak of the figure of merit over the hunt) or "af-lock" (the lock position).
    lock_position_sigma: std of an AF-lock position in lens-position units (see dff.af_lock_position_sigma).
    calibration_position_sigma: std of the lens-position calibration (residual RMS, hysteresis, gravity), added in
        quadrature to either method's position sigma.
        A session may record its own (``session.json`` ``focus_calibration_sigma``): pass it to
        :func:`observation_from_lock_event` as ``calibration_position_sigma``.
    fallback_to_af_lock: when the sweep peak is rejected, use the lock position instead (the observation's source
        then says AF_LOCK and the pipeline reports why).
    hunt_samples: the sample selections the sweep fit tries, in order, until one gives an accepted peak:
        "fine-run" (the hunt's last run of fine steps in one direction, :func:`fine_run_indices`, fitted with
        ``fine_run_peak``) and/or "all" (every hunt sample, fitted with ``peak``).
    fine_run_peak: the peak fit of the fine run. Its flatness threshold is lower than a full sweep's: the fine run
        spans only about +-2 fine steps (+-0.5 D) about the peak, over which a contrast FoM changes by ~1-3 %, so
        the 5 % test meant for a sweep across the whole focus curve would reject every fine run (0.5 % here). The
        curve-noise test is off (``flat_noise_factor=0``): it estimates noise from second differences, which on 5
        samples across a peak are the peak's curvature, not noise; the fit's residual sigma carries the noise.
    fine_step_factor: in "fine-run", a step is fine when it is at most this factor times the hunt's smallest
        non-zero step (position quantisation makes equal AF steps differ by a unit).
    """

    method: str = "sweep"
    lock_position_sigma: float = 3.0
    calibration_position_sigma: float = 2.0
    fallback_to_af_lock: bool = True
    peak: PeakFitConfig = field(default_factory=lambda: PeakFitConfig(window_half_width=3, min_samples=5))
    fine_run_peak: PeakFitConfig = field(default_factory=lambda: PeakFitConfig(
        window_half_width=3, min_samples=5, flat_relative_threshold=0.005, flat_noise_factor=0.0))
    hunt_samples: tuple[str, ...] = ("fine-run", "all")
    fine_step_factor: float = 1.5

    def __post_init__(self) -> None:
        if self.method not in DFF_METHODS:
            raise InvalidInputError(f"method must be one of {DFF_METHODS}, got {self.method!r}")
        if isinstance(self.hunt_samples, str):
            object.__setattr__(self, "hunt_samples", (self.hunt_samples,))
        object.__setattr__(self, "hunt_samples", tuple(self.hunt_samples))
        if not self.hunt_samples or any(h not in HUNT_SAMPLES for h in self.hunt_samples):
            raise InvalidInputError(f"hunt_samples must name one or more of {HUNT_SAMPLES}, got "
                                    f"{self.hunt_samples!r}")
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
                                *, calibration_position_sigma: float | None = None) -> tuple[DffObservation, str]:
    """The DFF observation of one lock event, and a note on how it was obtained (for the report).

    calibration_position_sigma: overrides ``config.calibration_position_sigma`` (lens-position units), e.g. with
    the sigma a session records beside its calibration; None keeps the config's.
    """
    cal_sigma = config.calibration_position_sigma
    if calibration_position_sigma is not None:
        cal_sigma = float(calibration_position_sigma)
        if not (math.isfinite(cal_sigma) and cal_sigma >= 0):
            raise InvalidInputError(f"calibration_position_sigma must be finite and >= 0, got "
                                    f"{calibration_position_sigma!r}")
    lock_sigma = math.hypot(config.lock_position_sigma, cal_sigma)
    if config.method == "sweep":
        if event.hunt_foms is None:
            note = "the stream has no AF figure of merit"
        else:
            notes = []
            for selection in config.hunt_samples:
                obs, what = _sweep_observation(event, model, config, selection, cal_sigma)
                if obs.status is DffStatus.OK:
                    tried = f" ({'; '.join(notes)})" if notes else ""
                    return obs, f"sweep peak over {what}{tried}"
                notes.append(f"sweep peak over {what} rejected ({obs.reason})")
            note = "; ".join(notes)
        if not config.fallback_to_af_lock:
            return (DffObservation(DffStatus.REJECTED, note, math.nan, math.nan, event.lock_position, math.nan,
                                   DffSource.SWEEP, None, event.timestamp_s), note)
        log.info("frame %d: %s; using the AF-lock position", event.frame_index, note)
        obs = observation_from_af_lock(event.lock_position, model, lens_position_sigma=lock_sigma,
                                       timestamp_s=event.timestamp_s)
        return obs, f"AF-lock position ({note})"
    obs = observation_from_af_lock(event.lock_position, model, lens_position_sigma=lock_sigma,
                                   timestamp_s=event.timestamp_s)
    return obs, "AF-lock position"


def _sweep_observation(event: FocusLockEvent, model, config: LockObservationConfig, selection: str,
                       cal_sigma: float) -> tuple[DffObservation, str]:
    """The sweep observation over one selection of the hunt's samples, and a description of that selection."""
    positions, foms = list(event.hunt_positions), list(event.hunt_foms or ())
    peak_config = config.peak
    what = f"all {len(positions)} hunt frames"
    if selection == "fine-run":
        start, stop = fine_run_indices(positions, config.fine_step_factor)
        positions, foms, peak_config = positions[start:stop], foms[start:stop], config.fine_run_peak
        what = f"the hunt's fine run ({stop - start} frames from hunt frame {start})"
    if not positions:
        return (DffObservation(DffStatus.REJECTED, "the hunt never moved the lens", math.nan, math.nan,
                               event.lock_position, math.nan, DffSource.SWEEP, None, event.timestamp_s), what)
    curve = FocusCurve.from_samples(positions, foms)
    peak = find_peak(curve, peak_config)
    obs = observation_from_peak(peak, model, extra_position_sigma=cal_sigma, timestamp_s=event.timestamp_s)
    return obs, f"{what}, {len(curve)} distinct positions"
