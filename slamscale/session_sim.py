"""Simulate a whole recorded AR session: scene + trajectory + camera module with a real autofocus loop.

Every frame of the session is rendered from its ground-truth pose with the defocus of the lens position the
autofocus has at that frame (:mod:`slamscale.sim.scene_render`). The autofocus behaves like a phone's: at start it
hunts (hill climb, one AF step = one frame of the session, so the camera keeps moving during the hunt), then locks;
while locked it watches the true scene distance in the AF window (median depth) and re-hunts, starting from the
locked position, when that distance has left the depth of field of the locked focus distance (circle of confusion
``dof_coc_px`` pixels of the recorded frame) for ``refocus_after_frames`` consecutive frames.

AF statistics at full sensor resolution: like a phone's ISP, the AF does not measure on the binned video frame
(where the N900's blur grows only ~1.1 px per dioptre, so the focus curve is flat over about +-0.5..1 D) but on a
centre window of the sensor at its NATIVE pixel pitch (N900: 2.15 um, ~4.5 px of blur per dioptre): every frame,
the window (``roi_fraction`` of the frame's width and height; 644x483 native pixels for the N900 at 1/4) is rendered
through the same scene renderer with its own camera (:func:`af_window`, :func:`slamscale.sim.scene_render.
sensor_window_camera`), the blur circle c = A |v_s - v_o| / v_o sized at the native pitch, and native-pixel sensor
noise (``af_render``). Its focus value (``focus_measure``) drives the hill climb and is recorded per frame as the
AF figure of merit (``focus_fom``, like libcamera's FocusFoM). Remaining limits: the scene's textures have a
physical texel (``SceneConfig.table_texel_mm``), magnified several times in the native window at close range, and
Gaussian blurs under ~1.5 px barely change an image, so the focus curve is flat within roughly +-0.3 D; with a
moving camera the window's content changes the FoM by a few % per frame, comparable to the defocus signal of
+-0.5 D, which biases hunts during motion (a smaller window makes this worse: at 1/8 hunts failed grossly).

Recorded with the session: frames (lens position in actuator units = uncalibrated motor counts, AF state, FoM),
the AF window (``af_roi``, frame pixels), the lens-position calibration (``focus_calibration``) and the focus ground
truth (``focus_truth.json``: per lock and per
frame, the distance the lens truly focuses at). The recorded image is 640 pixels wide (height: the module's sensor
aspect, rounded to a multiple of 8; 480 for the N900): the module's sensor binned, pixel pitch = sensor width / 640.
Intrinsics are those at infinity focus (focus breathing is not rendered). Focus readings for real frames with real
depth: :mod:`slamscale.sim.keyframe_focus`.

The calibration (``SessionSimConfig.focus_calibration``): PER_UNIT ("per-unit", the default) calibrates the session's own phone
unit before the session, as a user or factory would, with the DFF study's procedure
(:func:`slamscale.dff_experiment.unit_calibration.calibrate_unit`: upward focus sweeps on a poster on a wall, pitch
0, at ``calibration_distances_mm``; its own random stream, so the session itself is identical in both modes), and
records the fitted model with its position sigma in use (``focus_calibration_sigma``). With
``actuator_compensation`` (default) the calibration also measures the unit's hysteresis and gravity sensitivity
(:func:`~slamscale.dff_experiment.unit_calibration.calibrate_unit_with_compensation`: upward and downward sweeps, on a
wall at pitch 0 and on a table at pitch -90; ``compensation_repetitions`` sweeps per distance, direction and pitch),
records them (``actuator_compensation``), the model reads compensated (neutral) positions and the sigma is the fit's
residual RMS after compensation (a reader adds the compensation's own per-reading uncertainty,
``ActuatorCompensation.position_sigma``). Without it (upward sweeps at pitch 0 only) the sigma is
:func:`~slamscale.dff_experiment.unit_calibration.use_position_sigma` of the fit's residual RMS, the actuator's
hysteresis (hunts approach from both sides, calibration only from below) and its gravity sag over the session's
largest |pitch|. Every frame records ``pitch_deg``, the optical axis's elevation as a phone's accelerometer gives it:
the ground-truth pose's plus Gaussian noise of ``imu_pitch_noise_deg`` (its own random stream). PUBLISHED ("published") records the module's published first-order dioptre map (``linear-dioptre``; the
simulator's truth is the exact thin lens with a unit-specific actuator, so the map is approximate, as on a real
phone) and no sigma.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from slamscale.validate import positive_float
from slamscale.camera import PinholeCamera
from slamscale.camera_api import AfState, CalibrationLevel, FocusReading, FocusSource, FocusUnit
from slamscale.errors import InvalidInputError
from slamscale.focus import Roi, focus_measure
from slamscale.sequences.base import LensInfo
from slamscale.sequences.session import FocusTruth, SessionWriter
from slamscale.sim.actuator import Actuator, ActuatorImperfections, make_units
from slamscale.sim.autofocus import HillClimbConfig, hill_climb_autofocus
from slamscale.sim.cameras import CameraModule, resolve_module
from slamscale.sim.scene import SceneConfig, build_scene
from slamscale.sim.scene_render import DefocusConfig, RenderConfig, render_frame, render_view, sensor_window_camera
from slamscale.sim.trajectories import PlacementConfig, make_trajectory
from slamscale.trajectory import Trajectory



class FocusCalibration(enum.Enum):
    """What session.json records as the unit's calibration: the unit calibrated before the session, or the module's
    published map (module docstring)."""

    PER_UNIT = "per-unit"
    PUBLISHED = "published"

__all__ = ["FocusCalibration", "SessionSimConfig", "SessionSummary", "simulate_session", "module_camera", "af_window",
           "dof_window_mm"]

log = logging.getLogger(__name__)


def _af_render_default() -> RenderConfig:
    """Native-pitch AF window: blur diameters up to 64 px (~14 D of defocus for the N900)."""
    return RenderConfig(defocus=DefocusConfig(n_levels=10, max_blur_px=64.0))


@dataclass(frozen=True)
class SessionSimConfig:
    """Options of :func:`simulate_session` (load from TOML/JSON with slamscale.config.load_config)."""

    scene: SceneConfig = SceneConfig()
    render: RenderConfig = RenderConfig()                # the recorded (binned) frame
    af_render: RenderConfig = _af_render_default()      # the AF window at the native pitch (noise per native pixel)
    placement: PlacementConfig = PlacementConfig()
    hill_climb: HillClimbConfig | None = None  # None: HillClimbConfig.from_dioptres(module spec), 1 D / 0.25 D
    image_width_px: int = 640
    roi_fraction: float = 0.25          # AF window (fraction of the frame's width and height): AF + monitoring
    focus_measure: str = "tenengrad"
    refocus_after_frames: int = 8       # consecutive out-of-DoF frames before a new hunt
    refocus_dof_factor: float = 1.0     # the DoF window is widened by this factor about the focus distance
    dof_coc_px: float = 1.0             # circle of confusion for that DoF, in pixels of the RENDERED image
    retry_after_failure_frames: int = 30
    realistic_actuator: bool = True     # unit-to-unit spread, hysteresis, gravity, jitter; False: ideal unit
    save_depth: bool = True
    scene_seed: int | None = None       # None: the session seed
    focus_calibration: FocusCalibration = FocusCalibration.PER_UNIT  # PER_UNIT: calibrate the unit first
    calibration_distances_mm: tuple[float, ...] = (70.0, 100.0, 150.0, 250.0, 400.0)  # per-unit poster distances
    calibration_repetitions: int = 2     # per-unit sweeps per distance
    calibration_roi_px: tuple[int, int] = (384, 288)  # per-unit sweep window at the native pitch
    actuator_compensation: bool = True   # per-unit: also measure hysteresis + gravity and record the compensation
    compensation_repetitions: int = 1    # with it: sweeps per distance, direction and pitch (replaces the above)
    imu_pitch_noise_deg: float = 0.5     # noise of the recorded per-frame pitch (accelerometer), degrees

    def __post_init__(self) -> None:
        if not 0.0 < self.roi_fraction <= 1.0:
            raise InvalidInputError(f"roi_fraction must be in (0, 1], got {self.roi_fraction!r}")
        if not (math.isfinite(self.imu_pitch_noise_deg) and self.imu_pitch_noise_deg >= 0):
            raise InvalidInputError(f"imu_pitch_noise_deg must be finite and >= 0, got {self.imu_pitch_noise_deg!r}")
        for name in ("refocus_after_frames", "retry_after_failure_frames", "image_width_px",
                     "compensation_repetitions"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise InvalidInputError(f"{name} must be an integer >= 1, got {value!r}")
        positive_float("refocus_dof_factor", self.refocus_dof_factor)
        positive_float("dof_coc_px", self.dof_coc_px)
        if not isinstance(self.focus_calibration, FocusCalibration):
            raise InvalidInputError(f"focus_calibration must be a FocusCalibration "
                                    f"({', '.join(c.value for c in FocusCalibration)}), got "
                                    f"{self.focus_calibration!r}")


@dataclass(frozen=True)
class SessionSummary:
    """What was simulated. Distances in mm; lock_* lists have one entry per successful AF lock."""

    out_dir: Path
    n_frames: int
    duration_s: float
    fps: float
    module_name: str
    camera: PinholeCamera
    n_hunts: int
    n_failed_hunts: int
    n_scanning_frames: int
    lock_frames: tuple[int, ...]
    lock_positions: tuple[float, ...]
    lock_true_focus_distance_mm: tuple[float, ...]   # distance the actuator truly focuses at the lock
    lock_centre_distance_mm: tuple[float, ...]       # true median scene distance in the AF window at the lock
    af_roi: Roi | None = None                        # the AF window in frame pixels
    af_camera: PinholeCamera | None = None           # the AF window's camera at the native pixel pitch
    focus_calibration: FocusCalibration = FocusCalibration.PUBLISHED  # which calibration session.json records
    focus_calibration_sigma: float | None = None     # its recorded lens-position sigma in use (None: none recorded)


def module_camera(module: CameraModule, width_px: int = 640) -> tuple[PinholeCamera, float]:
    """The rendered camera (no distortion, infinity-focus intrinsics) and its pixel pitch in mm."""
    sensor = module.sensor
    pitch_mm = sensor.width_mm / width_px
    height_px = max(8, int(round(width_px * sensor.height_px / sensor.width_px / 8.0)) * 8)
    f_px = module.focal_length_mm / pitch_mm
    camera = PinholeCamera(width_px, height_px, f_px, f_px, (width_px - 1) / 2.0, (height_px - 1) / 2.0)
    return camera, pitch_mm


def af_window(module: CameraModule, camera: PinholeCamera, roi_fraction: float) -> tuple[Roi, PinholeCamera, float]:
    """The AF window: its ROI in the frame ``camera``'s pixels (centred, ``roi_fraction`` of width and height), the
    camera of that window at the module's native pixel pitch, and that pitch in mm.

    The frame is the sensor binned to ``camera.width_px``: native pixels per frame pixel = sensor width (px) /
    frame width (px) (4.025 for the N900 at 640 px), so e.g. an 80x60 frame ROI is a 322x242 native window.
    """
    roi = Roi.centered((camera.height_px, camera.width_px), roi_fraction)
    native_pitch_mm = module.sensor.pixel_pitch_mm
    scale = module.sensor.width_mm / camera.width_px / native_pitch_mm
    return roi, sensor_window_camera(camera, roi, scale), native_pitch_mm


def _pitch_deg(world_from_cam: np.ndarray) -> float:
    """Elevation of the optical axis above the horizontal (world z up), degrees."""
    return math.degrees(math.asin(float(np.clip(world_from_cam[2, 2], -1.0, 1.0))))


def dof_window_mm(module: CameraModule, focus_mm: float, coc_mm: float, factor: float = 1.0) -> tuple[float, float]:
    """(near, far) depth-of-field limits about ``focus_mm`` for a circle of confusion ``coc_mm``, widened by
    ``factor`` (far may be inf)."""
    near, far = module.lens.depth_of_field_mm(focus_mm, coc_mm)
    if not math.isfinite(focus_mm):
        return (near / factor, math.inf)
    lo = focus_mm - factor * (focus_mm - near)
    hi = focus_mm + factor * (far - focus_mm) if math.isfinite(far) else math.inf
    return (max(lo, 0.0), hi)


class _SessionEnded(Exception):
    """Raised inside the AF measurement callback when the trajectory has no more frames."""


class _Recorder:
    """Renders, writes and counts the frames of a session (the state shared by the AF loop and the lock loop)."""

    def __init__(self, writer: SessionWriter, traj: Trajectory, scene, camera, pitch_mm, module, actuator,
                 rng, config: SessionSimConfig, af_camera: PinholeCamera, af_pitch_mm: float, progress,
                 imu_rng: np.random.Generator) -> None:
        self.writer, self.scene, self.camera, self.pitch_mm = writer, scene, camera, pitch_mm
        self.module, self.actuator, self.rng, self.config = module, actuator, rng, config
        self.af_camera, self.af_pitch_mm = af_camera, af_pitch_mm
        self.times = traj.timestamps_s
        self.poses = traj.world_from_cam()
        self.index = 0
        self.progress = progress
        self.last_centre_mm = math.nan           # true median depth in the AF window of the last frame
        self.frame_focus_mm: list[float] = []    # true in-focus distance of every frame
        self.frame_centre_mm: list[float] = []   # true median depth in the AF window of every frame
        self.n_scanning = 0
        self.imu_rng = imu_rng  # the recorded pitch's noise: its own stream, so the frames do not change

    @property
    def done(self) -> bool:
        return self.index >= len(self.times)

    def frame(self, af_state: AfState, position: float | None = None) -> float:
        """Render and write the next frame with the lens at ``position`` (None: where it is); return its AF figure
        of merit (the focus value of the native-pitch AF window)."""
        if self.done:
            raise _SessionEnded
        pose = self.poses[self.index]
        pitch_deg = _pitch_deg(pose)
        self.actuator.set_pitch_deg(pitch_deg)
        imu_pitch_deg = float(np.clip(pitch_deg + self.config.imu_pitch_noise_deg * self.imu_rng.standard_normal(),
                                      -90.0, 90.0))
        v_mm = self.actuator.move_to(position) if position is not None else self.actuator.image_distance_mm()
        lens, config = self.module.lens, self.config
        view = render_view(self.scene, self.camera, pose, config.render)
        out = render_frame(self.scene, self.camera, pose, lens, v_mm, self.pitch_mm, self.rng, config.render,
                           view=view)
        af = render_frame(self.scene, self.af_camera, pose, lens, v_mm, self.af_pitch_mm, self.rng, config.af_render)
        fom = focus_measure(af.image, None, config.focus_measure)
        t = float(self.times[self.index])
        reading = FocusReading(self.actuator.commanded_position, FocusUnit.MOTOR_COUNT,
                               CalibrationLevel.UNCALIBRATED, FocusSource.SIMULATOR, t, af_state)
        depth = None
        if config.save_depth:
            depth = np.where(np.isfinite(view.depth_m), view.depth_m, 0.0)
        self.writer.add_frame(t, out.image, reading, pose, depth, focus_fom=fom, pitch_deg=imu_pitch_deg)
        valid = af.depth_m[np.isfinite(af.depth_m) & (af.depth_m > 0)]
        self.last_centre_mm = float(np.median(valid)) * 1000.0 if valid.size else math.inf
        self.frame_focus_mm.append(self.actuator.in_focus_distance_mm())
        self.frame_centre_mm.append(self.last_centre_mm)
        self.index += 1
        self.n_scanning += af_state is AfState.SCANNING
        if self.progress is not None:
            self.progress(self.index, len(self.times))
        return fom


def simulate_session(out_dir: str | Path, *, trajectory: Trajectory | str | Path | None = None,
                     duration_s: float | None = None, fps: float = 30.0, module: str | CameraModule = "n900",
                     seed: int = 0, config: SessionSimConfig | None = None,
                     progress: Callable[[int, int], None] | None = None) -> SessionSummary:
    """Render a recorded session to ``out_dir`` (a new folder) and return what happened.

    trajectory: a Trajectory in scene coordinates, a TUM file (placed over the table with ``config.placement``),
    or a generated one by name ("orbit" (default), "rotation", "planar", "long"). duration_s: None = the whole
    file / the generator's default. progress: called with (frames written, frames of the session) after each
    frame. Ground truth (poses, depth when ``config.save_depth``, and focus_truth.json) is written with the frames,
    and session.json carries the AF window (``af_roi``), the calibration (``focus_calibration``, per
    ``config.focus_calibration``) and, for a per-unit calibration, its position sigma (``focus_calibration_sigma``).
    """
    config = config or SessionSimConfig()
    fps = positive_float("fps", fps)
    if Path(out_dir).exists():  # before the (per-unit) calibration, not after it
        raise InvalidInputError(f"session folder {out_dir} already exists; choose a new path or remove it")
    cam_module = resolve_module(module)
    traj = make_trajectory(trajectory, duration_s, fps, seed, config.placement)
    rng = np.random.default_rng(seed)
    scene = build_scene(config.scene, seed if config.scene_seed is None else config.scene_seed)
    camera, pitch_mm = module_camera(cam_module, config.image_width_px)
    imperfections = None if config.realistic_actuator else ActuatorImperfections.ideal()
    unit = make_units(cam_module.actuator, 1, rng, imperfections)[0]
    actuator = Actuator(unit, rng, 0.0, focal_length_mm=cam_module.focal_length_mm)
    roi, af_camera, af_pitch_mm = af_window(cam_module, camera, config.roi_fraction)
    calibration, calibration_sigma, compensation = _session_calibration(cam_module, unit, traj, seed, config)
    lens_info = LensInfo(cam_module.focal_length_mm, cam_module.lens.f_number, pitch_mm * 1000.0)
    with SessionWriter(out_dir, camera, lens_info, "motor_count", af_roi=roi, focus_calibration=calibration,
                       focus_calibration_sigma=calibration_sigma, actuator_compensation=compensation,
                       focus_coc_mm=cam_module.coc_mm) as writer:
        rec = _Recorder(writer, traj, scene, camera, pitch_mm, cam_module, actuator, rng, config, af_camera,
                        af_pitch_mm, progress, np.random.default_rng([int(seed), 0x1A0]))
        locks = _autofocus_loop(rec, config.hill_climb or HillClimbConfig.from_dioptres(cam_module.actuator))
        writer.set_focus_truth(FocusTruth(tuple(locks.frames), tuple(locks.positions), tuple(locks.true_mm),
                                          tuple(locks.centre_mm), tuple(rec.frame_focus_mm),
                                          tuple(rec.frame_centre_mm)))
    n = rec.index
    return SessionSummary(
        out_dir=Path(out_dir), n_frames=n, duration_s=float(traj.timestamps_s[n - 1]) if n else 0.0, fps=fps,
        module_name=cam_module.name, camera=camera, n_hunts=locks.hunts, n_failed_hunts=locks.failed,
        n_scanning_frames=rec.n_scanning, lock_frames=tuple(locks.frames), lock_positions=tuple(locks.positions),
        lock_true_focus_distance_mm=tuple(locks.true_mm), lock_centre_distance_mm=tuple(locks.centre_mm),
        af_roi=roi, af_camera=af_camera, focus_calibration=config.focus_calibration,
        focus_calibration_sigma=calibration_sigma,
    )


@dataclass
class _Locks:
    """What the autofocus did over a session: hunts, failed hunts, and per lock its frame, commanded position, the
    distance it truly focuses at and the true AF-window distance (mm)."""

    hunts: int = 0
    failed: int = 0
    frames: list[int] = field(default_factory=list)
    positions: list[float] = field(default_factory=list)
    true_mm: list[float] = field(default_factory=list)
    centre_mm: list[float] = field(default_factory=list)


def _autofocus_loop(rec: _Recorder, first_hunt: HillClimbConfig) -> _Locks:
    """The phone's continuous AF over the whole trajectory: hunt and lock; while locked, watch the AF window and
    hunt again (from where the lens is) once its distance has left the depth of field for
    ``refocus_after_frames`` frames; after a failed hunt wait ``retry_after_failure_frames`` frames."""
    config, actuator = rec.config, rec.actuator
    locks = _Locks()
    need_hunt, state, out_of_dof, wait = True, AfState.SCANNING, 0, 0
    while not rec.done:
        if need_hunt:
            locks.hunts += 1
            result = _hunt(rec, first_hunt, refocus=locks.hunts > 1)
            if result is None:
                break
            need_hunt, out_of_dof = False, 0
            if result.success:
                state = AfState.LOCKED
                locks.frames.append(rec.index)
                locks.positions.append(float(actuator.commanded_position))
                locks.true_mm.append(actuator.in_focus_distance_mm())
                locks.centre_mm.append(rec.last_centre_mm)
            else:
                locks.failed += 1
                state, wait = AfState.FAILED, config.retry_after_failure_frames
                log.info("AF hunt failed at frame %d: %s", rec.index, result.reason)
            continue
        rec.frame(state)
        if state is AfState.FAILED:
            wait -= 1
            need_hunt = wait <= 0
            continue
        lo, hi = dof_window_mm(rec.module, actuator.in_focus_distance_mm(), config.dof_coc_px * rec.pitch_mm,
                               config.refocus_dof_factor)
        out_of_dof = out_of_dof + 1 if not lo <= rec.last_centre_mm <= hi else 0
        need_hunt = out_of_dof >= config.refocus_after_frames
    return locks


def _hunt(rec: _Recorder, first_hunt: HillClimbConfig, refocus: bool):
    """One AF hunt, one frame per AF step (a refocus starts where the lens is): the AutofocusResult, or None when
    the session ended during the hunt."""
    actuator = rec.actuator

    def measure_at(position: float) -> float:
        return rec.frame(AfState.SCANNING, position)

    config, start = first_hunt, None
    if refocus:
        config, start = dataclasses.replace(first_hunt, start="current"), actuator.commanded_position
    try:
        result = hill_climb_autofocus(measure_at, rec.module.actuator.af_range, config, start_position=start)
    except _SessionEnded:
        log.info("session ended during an AF hunt")
        return None
    if result.success and not config.move_to_lock:
        actuator.move_to(result.locked_position)
    return result


def _session_calibration(module: CameraModule, unit, traj: Trajectory, seed: int, config: SessionSimConfig):
    """(model, position sigma or None, ActuatorCompensation or None) that session.json records for
    ``config.focus_calibration`` and ``config.actuator_compensation``."""
    if config.focus_calibration is FocusCalibration.PUBLISHED:
        return module.published_calibration(), None, None
    from slamscale.dff_experiment.unit_calibration import (calibrate_unit, calibrate_unit_with_compensation,
                                                           use_position_sigma)

    rng = np.random.default_rng([int(seed), 0x0CA1])  # its own stream: the session is the same in both modes
    if config.actuator_compensation:
        cal = calibrate_unit_with_compensation(module, unit, rng, distances_mm=tuple(config.calibration_distances_mm),
                                               repetitions=config.compensation_repetitions,
                                               roi_size_px=tuple(config.calibration_roi_px),
                                               focus_measure=config.focus_measure)
        comp = cal.compensation
        log.info("per-unit calibration with compensation: %s, rms %.2f after compensation (hysteresis %.2f, gravity "
                 "%.2f per sin(pitch))", cal.model.kind, cal.fit.rms_position_residual, comp.hysteresis_units,
                 comp.gravity_units_per_sin_pitch)
        return cal.model, float(cal.fit.rms_position_residual), comp
    model, fit = calibrate_unit(module, unit, rng, distances_mm=tuple(config.calibration_distances_mm),
                                repetitions=config.calibration_repetitions,
                                roi_size_px=tuple(config.calibration_roi_px), focus_measure=config.focus_measure)
    max_pitch = max(abs(_pitch_deg(pose)) for pose in traj.world_from_cam())
    imp = unit.imperfections
    sigma = use_position_sigma(fit.rms_position_residual, imp.hysteresis_units, imp.gravity_offset_units, max_pitch)
    log.info("per-unit calibration: %s, rms %.2f, sigma in use %.2f (max |pitch| %.0f deg)", model.kind,
             fit.rms_position_residual, sigma, max_pitch)
    return model, sigma, None
