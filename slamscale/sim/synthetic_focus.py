"""Synthetic focus for real recordings with depth and no focus readings (TUM RGB-D): a sequence decorator.

:func:`with_synthetic_focus` wraps a :class:`~slamscale.sequences.Sequence` that has depth maps in one that also has
focus readings, as a simulated camera module would have reported them on those frames: an AF hunt from
``SyntheticFocusConfig.start_frame`` (a camera hunts when it starts) and the lock that ends it. Everything else (frames,
timestamps, camera, depth, ground truth) is the wrapped recording's. A pipeline treats it like any recording: the
readings go through the sequence's :class:`~slamscale.sequences.FocusSetup` (the module's published calibration) and
the online DFF, and ``focus_setup.synthesized`` says that they were synthesized and from what truth.

The hunt: the module's coarse-to-fine contrast search (:func:`slamscale.sim.autofocus.hill_climb_autofocus`, 1 D then
0.25 D steps from the far end) towards the position that focuses the AF window's contrast-weighted real depth at the
start frame (what a contrast AF focuses on, :func:`slamscale.sim.keyframe_focus.contrast_weighted_distance_mm`); one
hunt step per frame, so the camera moves during the hunt. The lock: the frame after the hunt reports the position
that focuses the contrast-weighted depth at the hunt's last frame (the frame the lock rests on, where the lens moved
to the lock), through an ideal actuator unit of the module (its published dioptre map describes it to first order,
continuous positions) with a Gaussian reading noise of ``lock_noise_units`` driver units; the lens stays locked after
it. No figure of merit is recorded: the real frames are not the module's native-resolution AF statistics, so a DFF
reading comes from the AF-lock position. Only the reading's noise is simulated; its sigma in a pipeline is the
pipeline's AF-lock sigma (``LockObservationConfig.lock_position_sigma``; the ``tum-n900`` preset sets it to the noise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from slamscale.camera_api import AfState, CalibrationLevel, FocusReading, FocusSource, FocusUnit
from slamscale.errors import InvalidInputError
from slamscale.focus import Roi
from slamscale.sequences.base import FocusSetup, Sequence
from slamscale.sim.actuator import ActuatorImperfections, make_units
from slamscale.sim.autofocus import HillClimbConfig, hill_climb_autofocus
from slamscale.sim.cameras import CameraModule, resolve_module
from slamscale.sim.keyframe_focus import KeyframeFocus, KeyframeFocusStatus, synthesize_focus_at_keyframe

__all__ = ["SyntheticFocusConfig", "SyntheticFocusSequence", "SyntheticLock", "with_synthetic_focus"]


@dataclass(frozen=True)
class SyntheticFocusConfig:
    """Synthesize focus readings from real depth (for sequences without focus readings, e.g. TUM RGB-D).

    enabled: wrap the sequence (:func:`with_synthetic_focus`); start_frame: the frame the AF hunt starts at; module:
    the simulated camera module whose AF steps, actuator and published calibration are used (a name of
    :data:`slamscale.sim.cameras.CAMERA_MODULES` or a short one, "n900", "rpi3"); roi_fraction: the centred AF
    window (fraction of width and height); lock_noise_units: std of the reported lock position in driver units (1:
    an AF lock; the study's sweep peak: ~0.38); seed: of that noise. A phone module resolves distance best below
    ~0.3 m (one N900 driver unit is u * 3 % of depth at u metres), so on a desk scene at ~1 m the reading is coarse:
    the results say what it was.
    """

    enabled: bool = False
    start_frame: int = 0
    module: str = "n900"
    roi_fraction: float = 0.25
    lock_noise_units: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.start_frame, bool) or not isinstance(self.start_frame, int) or self.start_frame < 0:
            raise InvalidInputError(f"start_frame must be an integer >= 0, got {self.start_frame!r}")
        if not (isinstance(self.roi_fraction, (int, float)) and 0.0 < self.roi_fraction <= 1.0):
            raise InvalidInputError(f"roi_fraction must be in (0, 1], got {self.roi_fraction!r}")
        if not (isinstance(self.lock_noise_units, (int, float)) and math.isfinite(self.lock_noise_units)
                and self.lock_noise_units >= 0):
            raise InvalidInputError(f"lock_noise_units must be a finite number >= 0, got {self.lock_noise_units!r}")
        resolve_module(self.module)  # a known module, or InvalidInputError naming the known ones


@dataclass(frozen=True)
class SyntheticLock:
    """What the synthetic AF did: status (OK, or why there is no lock) and reason; hunt_positions: the commanded
    position of each hunt frame from ``start_frame``; lock_frame: the frame reporting the lock (None without one);
    lock_position: the reported position (driver units); true_distance_mm: the contrast-weighted AF-window depth the
    lock focuses (the truth of the reading, before its noise)."""

    status: KeyframeFocusStatus
    reason: str
    start_frame: int
    hunt_positions: tuple[float, ...]
    lock_frame: int | None = None
    lock_position: float = math.nan
    true_distance_mm: float = math.nan


class SyntheticFocusSequence(Sequence):
    """``sequence`` with synthesized AF readings (module docstring); built by :func:`with_synthetic_focus`."""

    def __init__(self, sequence: Sequence, config: SyntheticFocusConfig) -> None:
        super().__init__()
        self._inner, self._config = sequence, config
        self._module: CameraModule = resolve_module(config.module)
        self.name, self.camera = sequence.name, sequence.camera
        self.roi = Roi.centered((self.camera.height_px, self.camera.width_px), config.roi_fraction)

    # --- the wrapped recording ---------------------------------------------------------------------------------
    @property
    def timestamps_s(self) -> np.ndarray:
        return self._inner.timestamps_s

    def _read(self, index: int, grey: bool) -> np.ndarray:
        return self._inner.image(index, grey=grey, undistort=False)

    def image(self, index: int, grey: bool = True, undistort: bool = True) -> np.ndarray:
        return self._inner.image(index, grey=grey, undistort=undistort)

    @property
    def groundtruth(self):
        return self._inner.groundtruth

    def depth_m(self, index: int):
        return self._inner.depth_m(index)

    @property
    def has_depth(self) -> bool:
        return self._inner.has_depth

    @property
    def lens(self):
        return self._inner.lens

    @property
    def rolling_shutter_readout_s(self):
        return self._inner.rolling_shutter_readout_s

    def focal_length_px(self, index: int):
        return self._inner.focal_length_px(index)

    def pitch_deg(self, index: int):
        return self._inner.pitch_deg(index)

    # --- the synthesized focus ---------------------------------------------------------------------------------
    @cached_property
    def lock(self) -> SyntheticLock:
        """The synthetic hunt and lock (computed once, deterministic for the config's seed)."""
        cfg, spec = self._config, self._module.actuator
        start = cfg.start_frame
        if start >= len(self):
            return SyntheticLock(KeyframeFocusStatus.NO_VALID_DEPTH, f"start_frame {start} is beyond the "
                                 f"{len(self)} frames", start, ())
        rng = np.random.default_rng(cfg.seed)
        unit = make_units(spec, 1, rng, imperfections=ActuatorImperfections.ideal())[0]
        target = self._focus(start, unit, rng, 0.0)
        if target.status is not KeyframeFocusStatus.OK:
            return SyntheticLock(target.status, f"frame {start}: {target.reason}", start, ())
        hunt = hill_climb_autofocus(lambda p: _contrast(p, target.lens_position, spec),
                                    spec.af_range, HillClimbConfig.from_dioptres(spec))
        positions = list(hunt.positions)
        last = start + len(positions) - 1  # the hunt's last frame: the lens moves to the lock
        if last + 1 >= len(self):
            return SyntheticLock(KeyframeFocusStatus.NO_VALID_DEPTH, f"the sequence ends during the AF hunt "
                                 f"(frames {start}..{last})", start, tuple(positions))
        locked = self._focus(last, unit, rng, cfg.lock_noise_units)
        if locked.status is not KeyframeFocusStatus.OK:
            return SyntheticLock(locked.status, f"frame {last}: {locked.reason}", start, tuple(positions), last + 1)
        positions[-1] = locked.lens_position
        return SyntheticLock(KeyframeFocusStatus.OK, "", start, tuple(positions), last + 1, locked.lens_position,
                             locked.true_distance_mm)

    def _focus(self, index: int, unit, rng: np.random.Generator, noise_units: float):
        depth = self._inner.depth_m(index)
        if depth is None:
            return KeyframeFocus(KeyframeFocusStatus.NO_VALID_DEPTH, "no depth map", math.nan, math.nan, None,
                                 np.zeros(0), np.zeros(0))
        return synthesize_focus_at_keyframe(depth, self.roi, self._module, rng, unit=unit,
                                            image=self._inner.image(index, grey=True, undistort=True),
                                            lock_noise_units=noise_units)

    def focus(self, index: int) -> FocusReading | None:
        index = self._check_index(index)
        lock = self.lock
        k = index - lock.start_frame
        if k < 0 or (lock.lock_frame is None and k >= len(lock.hunt_positions)):
            return None
        t = float(self.timestamps_s[index])
        if k < len(lock.hunt_positions):
            return self._reading(lock.hunt_positions[k], t, AfState.SCANNING)
        if lock.status is not KeyframeFocusStatus.OK:
            return self._reading(lock.hunt_positions[-1], t, AfState.FAILED)
        return self._reading(lock.lock_position, t, AfState.LOCKED)

    @staticmethod
    def _reading(position: float, timestamp_s: float, state: AfState) -> FocusReading:
        return FocusReading(position, FocusUnit.MOTOR_COUNT, CalibrationLevel.UNCALIBRATED, FocusSource.SIMULATOR,
                            timestamp_s, state)

    @property
    def focus_setup(self) -> FocusSetup:
        lock = self.lock
        what = (f"focus readings synthesized from the real depth maps through a simulated {self._module.name} "
                f"module (ideal actuator, published calibration, reading noise {self._config.lock_noise_units:g} "
                "driver units)")
        if lock.status is KeyframeFocusStatus.OK:
            what += (f": an AF hunt from frame {lock.start_frame}, locked at frame {lock.lock_frame} on a "
                     f"contrast-weighted AF-window depth of {lock.true_distance_mm:.0f} mm")
        else:
            what += f": no AF lock ({lock.status.value}: {lock.reason})"
        return FocusSetup(calibration=self._module.published_calibration(), calibration_sigma=0.0, af_roi=self.roi,
                          synthesized=what)


def _contrast(position: float, peak_position: float, spec) -> float:
    """A noise-free unimodal contrast curve about ``peak_position`` (one coarse AF step, 1 D, wide): what the hunt
    climbs. Only its path is used (no figure of merit is recorded)."""
    width = 1.0 / spec.gain_dioptres_per_unit
    return float(np.exp(-0.5 * ((position - peak_position) / width) ** 2))


def with_synthetic_focus(sequence: Sequence, config: SyntheticFocusConfig) -> Sequence:
    """``sequence`` with synthesized focus readings when ``config.enabled`` (module docstring), else ``sequence``
    itself. A recording without depth maps cannot have them (InvalidInputError)."""
    if not config.enabled:
        return sequence
    if not sequence.has_depth:
        raise InvalidInputError(f"synthetic focus makes the focus readings from depth maps, and {sequence.name} has "
                                "none")
    return SyntheticFocusSequence(sequence, config)
