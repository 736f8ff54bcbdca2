"""Simulate a whole recorded AR session: scene + trajectory + camera module with a real autofocus loop.

Every frame of the session is rendered from its ground-truth pose with the defocus of the lens position the
autofocus has at that frame (:mod:`slamscale.sim.scene_render`). The autofocus behaves like a phone's: at start it
hunts (hill climb on the focus value of the centre ROI of the frames themselves, one AF step = one frame of the
session, so the camera keeps moving during the hunt), then locks; while locked it watches the true scene distance at
the centre (median depth in the ROI) and re-hunts, starting from the locked position, when that distance has left the
depth of field of the locked focus distance (circle of confusion ``dof_coc_px`` pixels of the rendered image) for
``refocus_after_frames`` consecutive frames.

Precision limit (physical, not a bug): at 640 px wide the N900's blur grows by only ~1.1 px per dioptre of defocus,
so blur under ~1 px (about +-0.5 D, e.g. 170-240 mm when focused at 200 mm) barely changes the image and a lock
lands anywhere in that window (sensor noise decides). AF statistics at full sensor resolution are not simulated. Frames record the lens
position (actuator units, uncalibrated motor counts) and the AF state (SCANNING / LOCKED / FAILED).

The recorded image is 640 pixels wide (height: the module's sensor aspect, rounded to a multiple of 8; 480 for the
N900): the module's sensor binned, pixel pitch = sensor width / 640. Intrinsics are those at infinity focus (focus
breathing is not rendered). For real images with real depth (e.g. TUM RGB-D keyframes),
:func:`synthesize_focus_at_keyframe` gives the focus reading (and optionally a focus sweep) a module would have
produced.
"""

from __future__ import annotations

import enum
import logging
import math
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from slamscale._validate import positive_float
from slamscale.camera import PinholeCamera
from slamscale.camera_api import AfState, CalibrationLevel, FocusReading, FocusSource, FocusUnit
from slamscale.errors import InvalidInputError
from slamscale.focus import Roi, focus_measure
from slamscale.sequences.base import LensInfo
from slamscale.sequences.session import SessionWriter
from slamscale.sim.actuator import Actuator, ActuatorImperfections, ActuatorUnit, make_units
from slamscale.sim.autofocus import HillClimbConfig, hill_climb_autofocus
from slamscale.sim.cameras import CameraModule, nokia_n900, rpi_camera_module_3
from slamscale.sim.scene import SceneConfig, build_scene
from slamscale.sim.scene_render import (DefocusConfig, NoiseConfig, RenderConfig, add_sensor_noise,
                                        apply_layered_defocus, blur_diameter_px, render_frame, render_view)
from slamscale.sim.trajectories import PlacementConfig, make_trajectory
from slamscale.trajectory import Trajectory

__all__ = ["SessionSimConfig", "SessionSummary", "simulate_session", "resolve_module", "module_camera", "dof_window_mm",
           "KeyframeFocusStatus", "KeyframeFocus", "synthesize_focus_at_keyframe"]

log = logging.getLogger(__name__)

_MODULES = {"n900": nokia_n900, "nokia_n900": nokia_n900, "rpi3": rpi_camera_module_3,
            "rpi_camera_module_3": rpi_camera_module_3}


@dataclass(frozen=True)
class SessionSimConfig:
    """Options of :func:`simulate_session` (load from TOML/JSON with slamscale.config.load_config)."""

    scene: SceneConfig = SceneConfig()
    render: RenderConfig = RenderConfig()
    placement: PlacementConfig = PlacementConfig()
    hill_climb: HillClimbConfig | None = None  # None: HillClimbConfig.from_dioptres(module spec), 1 D / 0.25 D
    image_width_px: int = 640
    roi_fraction: float = 0.25          # centre ROI (fraction of width and height) for AF and refocus monitoring
    focus_measure: str = "tenengrad"
    refocus_after_frames: int = 8       # consecutive out-of-DoF frames before a new hunt
    refocus_dof_factor: float = 1.0     # the DoF window is widened by this factor about the focus distance
    dof_coc_px: float = 1.0             # circle of confusion for that DoF, in pixels of the RENDERED image
    retry_after_failure_frames: int = 30
    realistic_actuator: bool = True     # unit-to-unit spread, hysteresis, gravity, jitter; False: ideal unit
    save_depth: bool = True
    scene_seed: int | None = None       # None: the session seed

    def __post_init__(self) -> None:
        if not 0.0 < self.roi_fraction <= 1.0:
            raise InvalidInputError(f"roi_fraction must be in (0, 1], got {self.roi_fraction!r}")
        for name in ("refocus_after_frames", "retry_after_failure_frames", "image_width_px"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise InvalidInputError(f"{name} must be an integer >= 1, got {value!r}")
        positive_float("refocus_dof_factor", self.refocus_dof_factor)
        positive_float("dof_coc_px", self.dof_coc_px)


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
    lock_centre_distance_mm: tuple[float, ...]       # true median scene distance in the ROI at the lock


def resolve_module(module: str | CameraModule) -> CameraModule:
    """A CameraModule from a name ("n900", "rpi3" or their full names) or an instance."""
    if isinstance(module, CameraModule):
        return module
    try:
        return _MODULES[str(module)]()
    except KeyError:
        raise InvalidInputError(f"unknown camera module {module!r}; choose one of {sorted(_MODULES)}") from None


def module_camera(module: CameraModule, width_px: int = 640) -> tuple[PinholeCamera, float]:
    """The rendered camera (no distortion, infinity-focus intrinsics) and its pixel pitch in mm."""
    sensor = module.sensor
    pitch_mm = sensor.width_mm / width_px
    height_px = max(8, int(round(width_px * sensor.height_px / sensor.width_px / 8.0)) * 8)
    f_px = module.focal_length_mm / pitch_mm
    camera = PinholeCamera(width_px, height_px, f_px, f_px, (width_px - 1) / 2.0, (height_px - 1) / 2.0)
    return camera, pitch_mm


def _pitch_deg(world_from_cam: np.ndarray) -> float:
    """Elevation of the optical axis above the horizontal (world z up), degrees."""
    return math.degrees(math.asin(float(np.clip(world_from_cam[2, 2], -1.0, 1.0))))


def _centre_distance_mm(depth_m: np.ndarray, roi: Roi) -> float:
    d = roi.crop(depth_m)
    valid = d[np.isfinite(d) & (d > 0)]
    return float(np.median(valid)) * 1000.0 if valid.size else math.inf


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
                 rng, config: SessionSimConfig, roi: Roi, progress) -> None:
        self.writer, self.scene, self.camera, self.pitch_mm = writer, scene, camera, pitch_mm
        self.module, self.actuator, self.rng, self.config, self.roi = module, actuator, rng, config, roi
        self.times = traj.timestamps_s
        self.poses = traj.world_from_cam()
        self.index = 0
        self.progress = progress
        self.last_depth_m: np.ndarray | None = None
        self.n_scanning = 0

    @property
    def done(self) -> bool:
        return self.index >= len(self.times)

    def frame(self, af_state: AfState, position: float | None = None) -> np.ndarray:
        """Render and write the next frame with the lens at ``position`` (None: where it is)."""
        if self.done:
            raise _SessionEnded
        pose = self.poses[self.index]
        self.actuator.set_pitch_deg(_pitch_deg(pose))
        v_mm = self.actuator.move_to(position) if position is not None else self.actuator.image_distance_mm()
        view = render_view(self.scene, self.camera, pose, self.config.render)
        out = render_frame(self.scene, self.camera, pose, self.module.lens, v_mm, self.pitch_mm, self.rng,
                           self.config.render, view=view)
        t = float(self.times[self.index])
        reading = FocusReading(self.actuator.commanded_position, FocusUnit.MOTOR_COUNT,
                               CalibrationLevel.UNCALIBRATED, FocusSource.SIMULATOR, t, af_state)
        depth = None
        if self.config.save_depth:
            depth = np.where(np.isfinite(view.depth_m), view.depth_m, 0.0)
        self.writer.add_frame(t, out.image, reading, pose, depth)
        self.last_depth_m = view.depth_m
        self.index += 1
        self.n_scanning += af_state is AfState.SCANNING
        if self.progress is not None:
            self.progress.update(1)
        return out.image


def simulate_session(out_dir: str | Path, *, trajectory: Trajectory | str | Path | None = None,
                     duration_s: float | None = None, fps: float = 30.0, module: str | CameraModule = "n900",
                     seed: int = 0, config: SessionSimConfig | None = None,
                     progress: bool = False) -> SessionSummary:
    """Render a recorded session to ``out_dir`` (a new folder) and return what happened.

    trajectory: a Trajectory in scene coordinates, a TUM file (placed over the table with ``config.placement``),
    or a generated one by name ("orbit" (default), "rotation", "planar", "long"). duration_s: None = the whole
    file / the generator's default. progress: show a tqdm bar (on stderr). Ground truth (poses, and depth when
    ``config.save_depth``) is written with the frames.
    """
    config = config or SessionSimConfig()
    fps = positive_float("fps", fps)
    cam_module = resolve_module(module)
    traj = make_trajectory(trajectory, duration_s, fps, seed, config.placement)
    rng = np.random.default_rng(seed)
    scene = build_scene(config.scene, seed if config.scene_seed is None else config.scene_seed)
    camera, pitch_mm = module_camera(cam_module, config.image_width_px)
    imperfections = None if config.realistic_actuator else ActuatorImperfections.ideal()
    unit = make_units(cam_module.actuator, 1, rng, imperfections)[0]
    actuator = Actuator(unit, rng, 0.0, focal_length_mm=cam_module.focal_length_mm)
    roi = Roi.centered((camera.height_px, camera.width_px), config.roi_fraction)
    af_range = cam_module.actuator.af_range
    first_hunt = config.hill_climb or HillClimbConfig.from_dioptres(cam_module.actuator)
    lens_info = LensInfo(cam_module.focal_length_mm, cam_module.lens.f_number, pitch_mm * 1000.0)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(traj), desc="simulate", unit="frame")
    hunts = failed = 0
    lock_frames: list[int] = []
    lock_positions: list[float] = []
    lock_true: list[float] = []
    lock_centre: list[float] = []
    try:
        with SessionWriter(out_dir, camera, lens_info, "motor_count") as writer:
            rec = _Recorder(writer, traj, scene, camera, pitch_mm, cam_module, actuator, rng, config, roi, bar)
            need_hunt, state, out_of_dof, wait = True, AfState.SCANNING, 0, 0
            while not rec.done:
                if need_hunt:
                    hunts += 1

                    def measure_at(position: float) -> float:
                        return focus_measure(rec.frame(AfState.SCANNING, position), roi, config.focus_measure)

                    hunt_config, start = first_hunt, None
                    if hunts > 1:  # a refocus starts where the lens is
                        hunt_config, start = dataclasses.replace(first_hunt, start="current"), \
                            actuator.commanded_position
                    try:
                        result = hill_climb_autofocus(measure_at, af_range, hunt_config, start_position=start)
                    except _SessionEnded:
                        log.info("session ended during an AF hunt")
                        break
                    need_hunt, out_of_dof = False, 0
                    if result.success:
                        if not hunt_config.move_to_lock:
                            actuator.move_to(result.locked_position)
                        state = AfState.LOCKED
                        lock_frames.append(rec.index)
                        lock_positions.append(float(actuator.commanded_position))
                        lock_true.append(actuator.in_focus_distance_mm())
                        lock_centre.append(_centre_distance_mm(rec.last_depth_m, roi)
                                           if rec.last_depth_m is not None else math.nan)
                    else:
                        failed += 1
                        state, wait = AfState.FAILED, config.retry_after_failure_frames
                        log.info("AF hunt failed at frame %d: %s", rec.index, result.reason)
                    continue
                rec.frame(state)
                if state is AfState.FAILED:
                    wait -= 1
                    need_hunt = wait <= 0
                    continue
                lo, hi = dof_window_mm(cam_module, actuator.in_focus_distance_mm(), config.dof_coc_px * pitch_mm,
                                       config.refocus_dof_factor)
                centre_mm = _centre_distance_mm(rec.last_depth_m, roi)
                out_of_dof = out_of_dof + 1 if not lo <= centre_mm <= hi else 0
                if out_of_dof >= config.refocus_after_frames:
                    need_hunt = True
    finally:
        if bar is not None:
            bar.close()
    n = rec.index
    return SessionSummary(
        out_dir=Path(out_dir), n_frames=n, duration_s=float(traj.timestamps_s[n - 1]) if n else 0.0, fps=fps,
        module_name=cam_module.name, camera=camera, n_hunts=hunts, n_failed_hunts=failed,
        n_scanning_frames=rec.n_scanning,
        lock_frames=tuple(lock_frames), lock_positions=tuple(lock_positions),
        lock_true_focus_distance_mm=tuple(lock_true), lock_centre_distance_mm=tuple(lock_centre),
    )


class KeyframeFocusStatus(enum.Enum):
    OK = "ok"
    NO_VALID_DEPTH = "no_valid_depth"      # no depth reading inside the ROI
    OUT_OF_AF_RANGE = "out_of_af_range"    # the ROI distance needs a lens position outside the AF search range


@dataclass(frozen=True, eq=False)
class KeyframeFocus:
    """The focus a module would report on a real frame. Distances in mm; positions in actuator units.

    lens_position: the commanded position of an AF lock on the ROI (NaN unless OK). true_distance_mm: the median
    valid depth in the ROI. sweep_positions / sweep_focus_values: (K,) the sweep (empty when not requested).
    """

    status: KeyframeFocusStatus
    reason: str
    lens_position: float
    true_distance_mm: float
    reading: FocusReading | None
    sweep_positions: np.ndarray
    sweep_focus_values: np.ndarray


def synthesize_focus_at_keyframe(depth_m: np.ndarray, roi: Roi, module: str | CameraModule = "n900",
                                 rng: np.random.Generator | None = None, *, image: np.ndarray | None = None,
                                 unit: ActuatorUnit | None = None, pitch_deg: float = 0.0,
                                 lock_noise_units: float = 1.0, sweep_positions: np.ndarray | None = None,
                                 timestamp_s: float | None = None, focus_measure_name: str = "tenengrad",
                                 defocus: DefocusConfig | None = None,
                                 noise: NoiseConfig | None = None) -> KeyframeFocus:
    """Focus reading (and optional sweep) for a real frame from its depth map ``depth_m`` (H, W) metres, 0/NaN =
    no reading.

    The in-focus lens position follows the actuator truth of ``unit`` (default: a realistic unit drawn from
    ``rng``): the effective position focusing the ROI's median depth exactly, plus the hysteresis of an approach
    from below, the gravity offset at ``pitch_deg`` and Gaussian AF-lock noise of ``lock_noise_units``, quantised
    like the driver. With ``sweep_positions`` and ``image`` (H, W) grey or BGR uint8, the image is defocused by the
    depth map for each lens position (blur for the module's sensor binned to the image width; invalid depth filled
    with the median valid depth) and the focus value of the ROI measured; ``noise`` (default none: a real image is
    already noisy) adds sensor noise to each sweep frame.
    """
    cam_module = resolve_module(module)
    rng = rng if rng is not None else np.random.default_rng(0)
    depth = np.asarray(depth_m, dtype=np.float64)
    if depth.ndim != 2:
        raise InvalidInputError(f"depth_m must be (H, W), got shape {depth.shape}")
    roi.validate(depth.shape)
    if unit is None:
        unit = make_units(cam_module.actuator, 1, rng)[0]
    empty = np.zeros(0)
    roi_depth = roi.crop(depth)
    valid = roi_depth[np.isfinite(roi_depth) & (roi_depth > 0)]
    if valid.size == 0:
        return KeyframeFocus(KeyframeFocusStatus.NO_VALID_DEPTH, f"no valid depth in ROI {roi.as_tuple()}",
                             math.nan, math.nan, None, empty, empty)
    distance_mm = float(np.median(valid)) * 1000.0
    f_mm = cam_module.focal_length_mm
    imp = unit.imperfections
    effective = unit.static_position_for_distance_mm(distance_mm, f_mm)
    position = (effective + imp.hysteresis_units + imp.gravity_offset_units * math.sin(math.radians(pitch_deg))
                + lock_noise_units * float(rng.standard_normal()))
    if imp.quantisation:
        position = float(np.floor(position + 0.5))
    lo, hi = cam_module.actuator.af_range
    positions, values = empty, empty
    if sweep_positions is not None:
        if image is None:
            raise InvalidInputError("a sweep needs the real image: pass image=")
        positions, values = _sweep_real_image(image, depth, roi, cam_module, unit, rng, pitch_deg,
                                              np.asarray(sweep_positions, float), focus_measure_name,
                                              defocus or DefocusConfig(), noise)
    if not lo <= position <= hi:
        return KeyframeFocus(KeyframeFocusStatus.OUT_OF_AF_RANGE,
                             f"distance {distance_mm:.0f} mm needs position {position:.1f}, outside the AF range "
                             f"[{lo:.0f}, {hi:.0f}]", math.nan, distance_mm, None, positions, values)
    reading = FocusReading(position, FocusUnit.MOTOR_COUNT, CalibrationLevel.UNCALIBRATED, FocusSource.SIMULATOR,
                           timestamp_s, AfState.LOCKED)
    return KeyframeFocus(KeyframeFocusStatus.OK, "", position, distance_mm, reading, positions, values)


def _sweep_real_image(image, depth, roi, module, unit, rng, pitch_deg, positions, measure, defocus, noise):
    grey = np.asarray(image)
    if grey.dtype != np.uint8 or grey.shape[:2] != depth.shape or grey.ndim not in (2, 3):
        raise InvalidInputError(f"image must be uint8 of the depth map's size {depth.shape}, got {grey.dtype} "
                                f"{grey.shape}")
    if grey.ndim == 3:
        grey = cv2.cvtColor(grey, cv2.COLOR_BGR2GRAY)
    ok = np.isfinite(depth) & (depth > 0)
    filled = np.where(ok, depth, np.median(depth[ok])).astype(np.float32)
    pitch_mm = module.sensor.width_mm / depth.shape[1]
    actuator = Actuator(unit, rng, pitch_deg, focal_length_mm=module.focal_length_mm)
    values = []
    for p in positions:
        v_mm = actuator.move_to(float(p))
        blurred = apply_layered_defocus(grey, blur_diameter_px(filled, module.lens, v_mm, pitch_mm), defocus)
        frame = add_sensor_noise(blurred, rng, noise if noise is not None else NoiseConfig(enabled=False))
        values.append(focus_measure(frame, roi, measure))
    return positions.copy(), np.asarray(values)
