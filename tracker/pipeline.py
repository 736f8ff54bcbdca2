"""Run a recorded sequence through the whole system: tracker -> GTSAM mapping -> DFF metric scale -> trajectory.

Data flow per frame: the sequence gives an undistorted grey frame and, if recorded, its focus reading (lens position,
AF state) and AF figure of merit. An AF hunt that ends in a lock becomes a DffObservation (slamscale.focus_events);
the tracker is asked to make the lock frame a keyframe, and when that keyframe reaches the mapper the map points
inside the AF window on the focused plane (slamscale.focused_plane) are tied to the DFF distance by depth factors.
The gauge is fixed by a prior on the first pose only, so the metric scale comes from DFF and nowhere else.

Sequences without focus readings but with real depth (TUM RGB-D) can get a focus reading synthesized from the real
depth map at a keyframe through a simulated camera module (``synthetic_focus``): the results then say so.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.dff import DffObservation, DffSource, DffStatus, observation_from_af_lock
from slamscale.errors import InvalidInputError
from slamscale.focus_events import (AfLockDetector, LockObservationConfig, fine_run_indices,
                                    observation_from_lock_event)
from slamscale.focused_plane import select_focused_points
from slamscale.lens import ThinLens
from slamscale.trajectory import Trajectory
from tracker.interfaces import KeyframeData, MapperState
from tracker.mapping import BatchMapper, BatchMapperConfig, IncrementalMapper, IncrementalMapperConfig
from tracker.tracker import Tracker, TrackerConfig, TrackerState

log = logging.getLogger(__name__)

MAPPING_MODES = ("incremental", "batch")


@dataclass(frozen=True)
class SyntheticFocusConfig:
    """Synthesize a focus reading from real depth (for sequences without focus readings, e.g. TUM RGB-D).

    keyframe: which keyframe (0 = the first after initialisation) gets the reading; module: simulated camera module
    whose actuator and published calibration are used; roi_fraction: centre AF window (fraction of width/height).
    A phone module resolves distance best below ~0.3 m (one driver unit is u * 3 % of depth at u metres for the
    N900), so on a desk scene at ~1 m the reading is coarse: the results say what it was.
    """

    enabled: bool = False
    keyframe: int = 0
    module: str = "n900"
    roi_fraction: float = 0.25
    lock_noise_units: float = 1.0  # std of the reading in driver units (1: an AF lock; the study's sweep peak: ~0.38)
    seed: int = 0


@dataclass(frozen=True)
class PipelineConfig:
    tracker: TrackerConfig = TrackerConfig()
    mapping: str = "incremental"
    incremental: IncrementalMapperConfig = IncrementalMapperConfig()
    batch: BatchMapperConfig = BatchMapperConfig()
    dff: LockObservationConfig = LockObservationConfig()
    synthetic_focus: SyntheticFocusConfig = SyntheticFocusConfig()
    min_focused_points: int = 3
    max_frames: int = 0  # 0 = all

    def __post_init__(self) -> None:
        if self.mapping not in MAPPING_MODES:
            raise InvalidInputError(f"mapping must be one of {MAPPING_MODES}, got {self.mapping!r}")


@dataclass(frozen=True)
class DffUse:
    """What became of one DFF observation in the pipeline."""

    frame_index: int
    observation: DffObservation
    how: str
    keyframe_id: int | None = None
    n_points: int = 0
    status: str = "pending"  # used | rejected | skipped
    reason: str = ""
    curve: tuple[tuple[float, ...], tuple[float, ...]] | None = None  # (positions, foms) of the hunt
    # (first, reference, last) frames of the hunt samples the reading rests on; the reference frame is when the
    # measured distance held (the middle of a fitted run, or the frame of the best sample an AF lock chose)
    measured_frames: tuple[int, int, int] | None = None
    motion_correction: float = 1.0  # distance factor for the camera's motion from the hunt to the keyframe


@dataclass(frozen=True, eq=False)
class ScaleSample:
    """The map's state after one keyframe update."""

    timestamp_s: float
    keyframe_id: int
    n_keyframes: int
    is_metric: bool
    update_time_s: float
    centres_world: np.ndarray  # (K, 3) keyframe camera centres after this update (map units until metric)


@dataclass(frozen=True, eq=False)
class PipelineResult:
    camera: PinholeCamera
    trajectory: Trajectory | None  # every tracked frame, world_from_cam; metric when ``is_metric``
    keyframes: Trajectory | None
    points_world: np.ndarray  # (N, 3)
    is_metric: bool
    dff: tuple[DffUse, ...]
    scale_history: tuple[ScaleSample, ...]
    n_frames: int
    n_tracked: int
    init_frame: int | None
    frame_times_ms: np.ndarray
    mapping: str
    elapsed_s: float
    notes: tuple[str, ...] = field(default_factory=tuple)


class _DffMapper:
    """Wraps a mapper: a DFF observation waiting for keyframe ``frame_index`` becomes a metric observation of the map
    points that keyframe sees on the focused plane."""

    def __init__(self, inner, camera: PinholeCamera, lens: ThinLens | None, coc_mm: float, roi_px, min_points: int):
        self.inner, self.camera, self.lens, self.coc_mm, self.roi_px = inner, camera, lens, coc_mm, roi_px
        self.min_points = min_points
        self.pending: dict[int, DffUse] = {}
        self.done: list[DffUse] = []
        self.history: list[ScaleSample] = []
        self.points_of: Callable[[], dict] = dict
        self.frame_poses: dict[int, tuple[int, np.ndarray]] = {}  # frame -> (map epoch, cam_from_world)

    @property
    def epoch(self) -> int:
        """Changes whenever a DFF reading enters the graph (the map's unit may change then)."""
        return int(getattr(self.inner, "n_dff_factors", 0))

    def _motion_corrected(self, use: DffUse, keyframe: KeyframeData, seen: dict) -> DffUse:
        """The hunt measured the focus a few frames before the keyframe while the camera moved: scale the distance by
        the focused points' depth ratio keyframe / hunt (scale-free, from tracked poses) and widen its sigma by the
        depth change across the hunt samples (uniform, / sqrt 12). Unchanged when those frames have no pose in the
        current map unit."""
        if use.measured_frames is None or not seen:
            return use
        poses = [self.frame_poses.get(f) for f in use.measured_frames]
        if any(p is None or p[0] != self.epoch for p in poses):
            return use
        X = np.stack(list(seen.values()))
        T = keyframe.cam_from_world
        pc = X @ T[:3, :3].T + T[:3, 3]
        front = pc[:, 2] > 1e-9
        if not np.any(front):
            return use
        uv = self.camera.project(pc[front])
        x, y, w, h = self.roi_px
        inside = (uv[:, 0] >= x) & (uv[:, 0] < x + w) & (uv[:, 1] >= y) & (uv[:, 1] < y + h)
        Xr, zr = X[front][inside], pc[front][inside, 2]
        if len(zr) < self.min_points:
            return use
        z = [Xr @ P[1][:3, :3].T[:, 2] + P[1][2, 3] for P in poses]
        if any(np.any(zi <= 1e-9) for zi in z):
            return use
        factor = float(np.median(zr / z[1]))
        spread = abs(float(np.median(z[2] / z[0])) - 1.0) / math.sqrt(12.0)
        obs = use.observation
        corrected = replace(obs, distance_mm=obs.distance_mm * factor,
                                 sigma_mm=math.hypot(obs.sigma_mm * factor, obs.distance_mm * factor * spread))
        return replace(use, observation=corrected, motion_correction=factor,
                        how=f"{use.how}; x{factor:.4f} for the camera motion since the hunt")

    def add_keyframe(self, keyframe: KeyframeData, new_points=(), metric_observations=()) -> MapperState:
        metric = list(metric_observations)
        use = self.pending.pop(keyframe.frame_index, None)
        if use is not None:
            metric += self._attach(use, keyframe, new_points)
        n_rejected = len(getattr(self.inner, "rejected_dff", ()))
        state = self.inner.add_keyframe(keyframe, new_points, metric)
        for rejection in tuple(getattr(self.inner, "rejected_dff", ()))[n_rejected:]:
            # the mapper's reading-level gate refused a reading: report it as such, not as used
            for k, done in enumerate(self.done):
                if done.status == "used" and done.keyframe_id == rejection.keyframe_id:
                    self.done[k] = replace(done, status="rejected", reason=f"mapper gate: {rejection.reason}")
        poses = [state.cam_from_world[k] for k in sorted(state.cam_from_world)]
        centres = np.array([-T[:3, :3].T @ T[:3, 3] for T in poses]).reshape(-1, 3)
        self.history.append(ScaleSample(keyframe.timestamp_s, keyframe.keyframe_id, len(poses),
                                        bool(getattr(self.inner, "is_metric", False)), state.update_time_s, centres))
        return state

    def _attach(self, use: DffUse, keyframe: KeyframeData, new_points) -> list:
        points = self.points_of()
        points.update({p.point_id: p.position_world for p in new_points})
        seen = {pid: points[pid] for pid in keyframe.observations if pid in points}
        use = self._motion_corrected(use, keyframe, seen)
        obs = use.observation
        if self.lens is not None:
            dof = self.lens.depth_of_field_mm(obs.distance_mm, self.coc_mm)
        else:
            dof = (obs.distance_mm * 0.9, obs.distance_mm * 1.1)
        sel = select_focused_points(keyframe_id=keyframe.keyframe_id, cam_from_world=keyframe.cam_from_world,
                                    points_world=seen, camera=self.camera, roi_px=self.roi_px,
                                    distance_mm=obs.distance_mm, sigma_mm=obs.sigma_mm, depth_of_field_mm=dof,
                                    min_points=self.min_points)
        if sel.observation is None:
            self.done.append(replace(use, keyframe_id=keyframe.keyframe_id, status="rejected",
                                      reason=f"{sel.status.name.lower()}: {sel.reason}"))
            return []
        self.done.append(replace(use, keyframe_id=keyframe.keyframe_id, status="used",
                                  n_points=len(sel.observation.point_ids)))
        return [sel.observation]

    def expire(self, before_frame: int) -> None:
        for frame in [f for f in self.pending if f < before_frame]:
            use = self.pending.pop(frame)
            self.done.append(replace(use, status="skipped", reason="the lock frame was not tracked (the map was "
                                      "not initialised yet or tracking was lost), so the reading has no pose"))

    def state(self) -> MapperState:
        return self.inner.state()


def _measured_frames(event, obs: DffObservation, frame_index: int) -> tuple[int, int, int] | None:
    """(first, reference, last) session frames of the hunt samples behind ``obs``; the hunt ends at the lock frame
    ``frame_index``. A sweep peak rests on the hunt's final fine run (reference: its middle); an AF-lock position on
    the best sample the hill climb saw (reference: that sample's frame), chosen by comparing the whole hunt."""
    n_hunt = len(event.hunt_positions)
    to_frame = lambda k: frame_index - n_hunt + 1 + k  # noqa: E731  hunt sample k -> session frame
    start, stop = fine_run_indices(event.hunt_positions)
    if obs.source is DffSource.SWEEP and stop - start >= 2:
        return to_frame(start), to_frame((start + stop - 1) // 2), to_frame(stop - 1)
    if n_hunt < 3:
        return None
    foms = event.hunt_foms
    at_lock = [k for k in range(n_hunt - 1) if event.hunt_positions[k] == event.lock_position]
    if foms is not None and at_lock:
        best = max(at_lock, key=lambda k: foms[k])
    elif at_lock:
        best = at_lock[-1]
    else:
        best = (n_hunt - 2) // 2
    return to_frame(0), to_frame(best), to_frame(n_hunt - 2)


def run_pipeline(sequence, config: PipelineConfig = PipelineConfig(), *, calibration=None, lens: ThinLens | None = None,
                 coc_mm: float | None = None, progress: Callable[[int, int], None] | None = None) -> PipelineResult:
    """Track, map and scale ``sequence`` (a slamscale.sequences.Sequence).

    calibration: the lens-position model for the sequence's focus readings (default: the one the sequence records);
    lens: the thin lens (default: the sequence's LensInfo); coc_mm: circle of confusion for the depth of field
    (default: two pixels of the recorded image's pitch).
    """
    t_start = time.perf_counter()
    camera = sequence.camera.without_distortion()
    n = len(sequence) if config.max_frames <= 0 else min(len(sequence), config.max_frames)
    if n == 0:
        raise InvalidInputError(f"the sequence {getattr(sequence, 'name', '')!r} has no frames")
    info = getattr(sequence, "lens", None)
    if lens is None and info is not None:
        lens = ThinLens(info.focal_length_mm, info.f_number)
    if coc_mm is None and info is not None:
        coc_mm = 2.0 * info.pixel_pitch_um * 1e-3
    setup = sequence.focus_setup
    calibration_sigma = compensation = None
    if calibration is None:
        calibration = setup.calibration
        calibration_sigma = setup.calibration_sigma
        compensation = setup.compensation  # the recorded model reads compensated positions
    roi_px = _af_roi(setup.af_roi, camera)
    notes: list[str] = []

    if config.mapping == "batch":
        inner = BatchMapper(camera, config.batch)
    else:
        inner = IncrementalMapper(camera, config.incremental)
    mapper = _DffMapper(inner, camera, lens, coc_mm or 0.005, roi_px, config.min_focused_points)
    tracker = Tracker(camera, config.tracker, mapper=mapper)
    mapper.points_of = lambda: {pid: p.position_world for pid, p in tracker.map.points.items()}

    detector = AfLockDetector()
    has_focus = calibration is not None
    synth = config.synthetic_focus
    if synth.enabled:
        notes.append(f"focus readings synthesized from the real depth map through a simulated {synth.module} module")
    elif not has_focus:
        notes.append("no focus calibration for this sequence: no DFF observation, the map stays up to scale")
    synth_done = False
    times, n_tracked, init_frame, kf_count = [], 0, None, 0
    init_reasons: dict[str, tuple[int, str]] = {}  # refusal status -> (frames, last reason)
    for i in range(n):
        image = sequence.image(i, grey=True, undistort=True)
        t = float(sequence.timestamps_s[i])
        if has_focus and not synth.enabled:
            fom = sequence.focus_fom(i) if hasattr(sequence, "focus_fom") else None
            pitch = sequence.pitch_deg(i) if hasattr(sequence, "pitch_deg") else None
            event = detector.feed(i, t, sequence.focus(i), fom, pitch)
            if event is not None:
                obs, how = observation_from_lock_event(event, calibration, config.dff,
                                                       calibration_position_sigma=calibration_sigma,
                                                       compensation=compensation)
                measured = _measured_frames(event, obs, i)
                use = DffUse(i, obs, how, curve=(event.hunt_positions, event.hunt_foms or ()),
                             measured_frames=measured)
                if obs.status is DffStatus.OK:
                    if tracker.state is TrackerState.TRACKING:
                        mapper.pending[i] = use
                        tracker.request_keyframe()
                    else:
                        mapper.done.append(replace(use, status="skipped", reason=(
                            f"AF locked at frame {i} while the tracker was {tracker.state.value}: the reading has "
                            "no pose in the map")))
                else:
                    mapper.done.append(replace(use, status="rejected", reason=obs.reason))
        if synth.enabled and not synth_done and tracker.state is TrackerState.TRACKING and kf_count > synth.keyframe:
            use = _synthetic_reading(sequence, i, camera, synth)
            if use is not None:
                if use.observation.ok:
                    mapper.pending[i] = use
                    tracker.request_keyframe()
                else:
                    mapper.done.append(replace(use, status="rejected", reason=use.observation.reason))
                synth_done = True
        result = tracker.process(image, t)
        if result.cam_from_world is not None:
            mapper.frame_poses[i] = (mapper.epoch, result.cam_from_world)
        mapper.expire(i + 1)
        times.append(result.timing_ms)
        if result.init_status is not None and result.init_status.name != "OK":
            count, _ = init_reasons.get(result.init_status.value, (0, ""))
            init_reasons[result.init_status.value] = (count + 1, result.reason)
        if result.cam_from_world is not None:
            n_tracked += 1
            if init_frame is None:
                init_frame = i
        if result.keyframe_created:
            kf_count += 1
        if progress is not None:
            progress(i + 1, n)
    mapper.expire(n + 1)
    if init_frame is None:
        if init_reasons:
            status, (count, reason) = max(init_reasons.items(), key=lambda kv: kv[1][0])
            why = f"{status} on {count} frames, e.g. {reason}"
        else:
            why = "no frame had enough features to start"
        notes.append(f"the tracker never initialised a map ({why})")

    if config.mapping == "batch":
        state = inner.optimize()
        tracker.map.adopt(state)
    ts, cam_from_world = tracker.trajectory()
    trajectory = None if len(ts) == 0 else Trajectory.from_matrices(ts, np.linalg.inv(cam_from_world))
    kf_ids = sorted(tracker.map.keyframes)
    keyframes = None
    if kf_ids:
        kts = np.array([tracker.map.keyframes[k].timestamp_s for k in kf_ids])
        kposes = np.stack([np.linalg.inv(tracker.map.keyframes[k].cam_from_world) for k in kf_ids])
        keyframes = Trajectory.from_matrices(kts, kposes)
    _, points = tracker.map.points_array()
    return PipelineResult(
        camera=camera, trajectory=trajectory, keyframes=keyframes, points_world=points,
        is_metric=bool(getattr(inner, "is_metric", False)), dff=tuple(mapper.done),
        scale_history=tuple(mapper.history), n_frames=n, n_tracked=n_tracked, init_frame=init_frame,
        frame_times_ms=np.asarray(times), mapping=config.mapping, elapsed_s=time.perf_counter() - t_start,
        notes=tuple(notes),
    )


def _af_roi(roi, camera: PinholeCamera) -> tuple[float, float, float, float]:
    if roi is not None:
        return (roi.x, roi.y, roi.width, roi.height)
    w, h = camera.width_px, camera.height_px
    return (w * 0.375, h * 0.375, w * 0.25, h * 0.25)


def _synthetic_reading(sequence, frame_index: int, camera: PinholeCamera, cfg: SyntheticFocusConfig) -> DffUse | None:
    """An AF-lock reading at ``frame_index`` made from the sequence's real depth map through a simulated module.

    The module is taken as calibrated (an ideal actuator unit whose truth its published dioptre map describes to
    first order, continuous positions) with a Gaussian reading noise of ``cfg.lock_noise_units`` driver units.
    """
    from slamscale.calibration import LinearDioptreModel
    from slamscale.focus import Roi
    from slamscale.sim.actuator import ActuatorImperfections, make_units
    from slamscale.sim.keyframe_focus import resolve_module, synthesize_focus_at_keyframe

    depth = sequence.depth_m(frame_index)
    if depth is None:
        return None
    module = resolve_module(cfg.module)
    w, h = camera.width_px, camera.height_px
    rw, rh = int(w * cfg.roi_fraction), int(h * cfg.roi_fraction)
    roi = Roi((w - rw) // 2, (h - rh) // 2, rw, rh)
    rng = np.random.default_rng(cfg.seed)
    unit = make_units(module.actuator, 1, rng, imperfections=ActuatorImperfections.ideal())[0]
    image = sequence.image(frame_index, grey=True, undistort=True)
    focus = synthesize_focus_at_keyframe(depth, roi, module, rng, unit=unit, image=image,
                                         lock_noise_units=cfg.lock_noise_units)
    spec = module.actuator
    model = LinearDioptreModel(spec.gain_dioptres_per_unit, spec.position_at_zero_dioptres,
                               (spec.position_at_zero_dioptres, spec.position_max))
    how = f"AF lock synthesized from the real depth map ({module.name}, true contrast-weighted ROI depth {focus.true_distance_mm:.0f} mm)"
    if focus.status.name != "OK":
        obs = DffObservation(DffStatus.REJECTED, f"{focus.status.name.lower()}: {focus.reason}", math.nan, math.nan,
                             math.nan, math.nan, DffSource.AF_LOCK)
        return DffUse(frame_index, obs, how)
    sigma = cfg.lock_noise_units  # the reading's only simulated error; the depth it reads is the contrast-weighted one
    obs = observation_from_af_lock(focus.lens_position, model, lens_position_sigma=sigma, roi=roi.as_tuple(),
                                   timestamp_s=float(sequence.timestamps_s[frame_index]))
    return DffUse(frame_index, obs, how)
