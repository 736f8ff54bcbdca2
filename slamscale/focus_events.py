"""Autofocus locks in a stream of per-frame focus readings -> DFF observations.

A recorded session (or a live camera) reports, per frame, the lens position, the AF state (scanning / locked) and
optionally the AF figure of merit (libcamera's ``FocusFoM``: the contrast statistic the ISP computes on the AF window
at full sensor resolution). Each hunt (a run of SCANNING frames) that ends in LOCKED is one lock event. Its DFF
observation comes either from the lock position, as the paper reads ``V4L2_CID_FOCUS_ABSOLUTE`` after a lock
(method "af-lock"), or from a sub-step peak fit of the figure of merit over the hunt's lens positions (method
"sweep"), which does not inherit the hill climb's step quantisation.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

from slamscale.camera_api import AfState, FocusReading
from slamscale.dff import DffObservation, DffSource, DffStatus, observation_from_af_lock, observation_from_peak
from slamscale.errors import InvalidInputError
from slamscale.sweep import FocusCurve, PeakFitConfig, find_peak

log = logging.getLogger(__name__)

DFF_METHODS = ("sweep", "af-lock")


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
    fallback_to_af_lock: when the sweep peak is rejected, use the lock position instead (the observation's source
        then says AF_LOCK and the pipeline reports why).
    """

    method: str = "sweep"
    lock_position_sigma: float = 3.0
    calibration_position_sigma: float = 2.0
    fallback_to_af_lock: bool = True
    peak: PeakFitConfig = field(default_factory=lambda: PeakFitConfig(window_half_width=3, min_samples=5))

    def __post_init__(self) -> None:
        if self.method not in DFF_METHODS:
            raise InvalidInputError(f"method must be one of {DFF_METHODS}, got {self.method!r}")


def observation_from_lock_event(event: FocusLockEvent, model, config: LockObservationConfig = LockObservationConfig()
                                ) -> tuple[DffObservation, str]:
    """The DFF observation of one lock event, and a note on how it was obtained (for the report)."""
    lock_sigma = math.hypot(config.lock_position_sigma, config.calibration_position_sigma)
    if config.method == "sweep":
        if event.hunt_foms is None:
            note = "the stream has no AF figure of merit"
        else:
            curve = FocusCurve.from_samples(list(event.hunt_positions), list(event.hunt_foms))
            peak = find_peak(curve, config.peak)
            obs = observation_from_peak(peak, model, extra_position_sigma=config.calibration_position_sigma,
                                        timestamp_s=event.timestamp_s)
            if obs.status is DffStatus.OK:
                return obs, f"sweep peak over {len(curve.lens_positions)} hunt positions"
            note = f"sweep peak rejected ({obs.reason})"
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
