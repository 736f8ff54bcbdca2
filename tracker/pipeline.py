"""Run a recorded sequence through the whole system: tracking loop + mapping worker -> DFF metric scale -> trajectory.

PTAM's two loops. The tracking loop (this process) reads each frame and its focus reading, feeds the reading to
slamscale's online DFF (``slamscale.online_dff.LockReadings``: an AF hunt that ends in a lock becomes a DFF
reading) and tracks the frame (``tracker.tracker.Tracker``); the frame of a usable reading becomes a keyframe that
carries the reading to the mapper. The mapping worker (``tracker.mapping_worker``: a process, or in-process in the
deterministic mode) triangulates, attaches each reading to the map points on the focused plane
(``slamscale.online_dff.attach_reading``), runs the GTSAM back end and sends map updates back. The gauge is fixed by
a prior on the first pose only, so the metric scale comes from DFF and nowhere else. The pipeline uses slamscale
exactly as an external host would.

Sequences without focus readings but with real depth (TUM RGB-D) can get focus readings synthesized from the real
depth maps through a simulated camera module: ``PipelineConfig.synthetic_focus`` is applied by the code that opens the
sequence (``slamscale.sim.synthetic_focus.with_synthetic_focus``, as the CLI does), and the pipeline reads the result
like any recording; the results then say so (``FocusSetup.synthesized``).
"""

from __future__ import annotations

import enum
import gc
import logging
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import cv2
import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.focus import Roi
from slamscale.focus_events import LockObservationConfig
from slamscale.geometry import camera_centres, invert_rigid
from slamscale.lens import ThinLens
from slamscale.online_dff import DffReading, DffReadingStatus, LockReadings, skipped
from slamscale.sim.synthetic_focus import SyntheticFocusConfig
from slamscale.trajectory import Trajectory
from tracker.local_mapping import BackendKind, DffContext, LocalMappingConfig
from tracker.mapping_worker import MappingMode, MappingSpec, open_mapping
from tracker.messages import MapperStatus
from tracker.tracker import EarlierMap, MappingStats, Tracker, TrackerConfig, TrackerState
from tracker.two_view import InitStatus

log = logging.getLogger(__name__)

__all__ = ["DffReadingPolicy", "PipelineConfig", "PipelineResult", "ScaleSample", "SyntheticFocusConfig",
           "run_pipeline"]


class DffReadingPolicy(enum.Enum):
    """Which DFF readings the run uses: every one (the default: a reading at every refocus), or only those until the
    map is metric (one reading at initialisation, to measure how the scale drifts without DFF)."""

    EVERY = "every"
    UNTIL_METRIC = "until-metric"


@dataclass(frozen=True)
class PipelineConfig:
    """mapping: the map maker and its GTSAM back end (``mapping.backend``: incremental iSAM2 or batch LM); mode:
    parallel (a worker process: real time) or deterministic (in-process, reproducible); history_interval_s: the
    map's state is sampled for the scale-over-time evaluation at most this often (and after each DFF reading);
    opencv_threads: OpenCV's thread count in the tracking loop during the run (1: the mapping worker has the other
    core; 0: OpenCV's default); dff_readings: every DFF reading, or only until the map is metric;
    playback_max_keyframes_in_flight: a recording is read as fast as the tracker goes, faster than its camera ran, so
    before each frame the loop waits while more keyframes than this are with the mapper (a live camera gives the
    mapper that time between frames; the frame's tracking latency does not include the wait, the wall time does;
    None: never wait, and the map may fall behind the camera); playback_catch_up_below_inliers: while the last
    frame kept fewer PnP inliers than this, the playback waits until the mapper has taken in every keyframe (the new
    points are what keeps a thinning track alive; 0: no catch-up); playback_real_time: a recording is instead
    played at the rate its camera ran, as a live camera gives its frames (each frame handed to the tracker no earlier
    than its timestamp after the first one's; the playback never waits for the mapper, so the parallel mapper has
    the time a live session gives it and no more; a tracker slower than the camera falls behind, no frame is
    dropped: the results give the lateness); rolling_shutter_from_recording: a recording that
    records its rows' readout time (``Sequence.rolling_shutter_readout_s``: VideoIMUCapture's frame_readout_ns) is
    corrected for it when ``tracker.rolling_shutter_readout_s`` is 0 (a readout given there wins; false: never);
    synthetic_focus:
    for the code that opens the sequence (module docstring), run_pipeline refuses it enabled on a sequence that it
    was not applied to."""

    tracker: TrackerConfig = TrackerConfig()
    mapping: LocalMappingConfig = field(default_factory=LocalMappingConfig)
    mode: MappingMode = MappingMode.PARALLEL
    dff: LockObservationConfig = LockObservationConfig()
    synthetic_focus: SyntheticFocusConfig = SyntheticFocusConfig()
    min_focused_points: int = 3
    max_frames: int = 0  # 0 = all
    history_interval_s: float = 1.0
    opencv_threads: int = 1
    dff_readings: DffReadingPolicy = DffReadingPolicy.EVERY
    playback_max_keyframes_in_flight: int | None = 3
    playback_catch_up_below_inliers: int = 120
    playback_real_time: bool = False
    rolling_shutter_from_recording: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.mode, MappingMode):
            raise InvalidInputError(f"mode must be a MappingMode, got {self.mode!r}")
        if not isinstance(self.dff_readings, DffReadingPolicy):
            raise InvalidInputError(f"dff_readings must be a DffReadingPolicy, got {self.dff_readings!r}")
        if not isinstance(self.mapping, LocalMappingConfig) or not isinstance(self.mapping.backend, BackendKind):
            raise InvalidInputError(f"mapping must be a LocalMappingConfig with a BackendKind, got {self.mapping!r}")
        if isinstance(self.max_frames, bool) or not isinstance(self.max_frames, int) or self.max_frames < 0:
            raise InvalidInputError(f"max_frames must be an integer >= 0 (0: all), got {self.max_frames!r}")
        if isinstance(self.playback_catch_up_below_inliers, bool) or not isinstance(
                self.playback_catch_up_below_inliers, int) or self.playback_catch_up_below_inliers < 0:
            raise InvalidInputError(f"playback_catch_up_below_inliers must be an integer >= 0, got "
                                    f"{self.playback_catch_up_below_inliers!r}")
        if not isinstance(self.playback_real_time, bool):
            raise InvalidInputError(f"playback_real_time must be true or false, got {self.playback_real_time!r}")
        lag = self.playback_max_keyframes_in_flight
        if lag is not None and (isinstance(lag, bool) or not isinstance(lag, int) or lag < 0):
            raise InvalidInputError(f"playback_max_keyframes_in_flight must be an integer >= 0 or None, got {lag!r}")

    def with_backend(self, backend: BackendKind) -> "PipelineConfig":
        return replace(self, mapping=replace(self.mapping, backend=backend))


@dataclass(frozen=True, eq=False)
class ScaleSample:
    """The map's keyframes at one moment: their timestamps (K,) and camera centres (K, 3) (map units until
    metric)."""

    timestamp_s: float
    is_metric: bool
    keyframe_times_s: np.ndarray
    centres_world: np.ndarray


@dataclass(frozen=True, eq=False)
class PipelineResult:
    """frame_times_ms: tracking latency per frame (map updates applied, tracking, keyframe sent); frame_cpu_ms: the
    tracking thread's CPU time for it (the latency without the waits for a core); io_times_ms: reading each frame;
    mapping_stats: what the tracker saw of the mapper (status FAILED with the reason when the mapper failed: the
    trajectory is then tracked without optimisation from there on); mapper_waits_s: each wait of the playback for
    the mapper (``PipelineConfig.playback_max_keyframes_in_flight``); lateness_s: with real-time playback
    (``PipelineConfig.playback_real_time``), how late each frame reached the tracker (None: not played in real
    time)."""

    camera: PinholeCamera
    trajectory: Trajectory | None  # every tracked frame, world_from_cam; metric when ``is_metric``
    keyframes: Trajectory | None
    points_world: np.ndarray  # (N, 3)
    is_metric: bool
    dff: tuple[DffReading, ...]
    scale_history: tuple[ScaleSample, ...]
    n_frames: int
    n_tracked: int
    init_frame: int | None
    frame_times_ms: np.ndarray
    mapping: BackendKind
    mode: MappingMode
    elapsed_s: float
    mapping_stats: MappingStats
    io_times_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    frame_cpu_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    skipped_frames: tuple[tuple[int, str], ...] = ()
    notes: tuple[str, ...] = ()
    earlier_maps: tuple[EarlierMap, ...] = ()  # maps set aside by re-initialisations (trajectory is the last map's)
    mapper_waits_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lateness_s: np.ndarray | None = None


def _af_roi(roi: Roi | None, camera: PinholeCamera) -> Roi:
    """The recording's AF window, or the centre quarter."""
    return roi if roi is not None else Roi.centered((camera.height_px, camera.width_px), 0.25)


class _Readings:
    """The DFF readings of the run: per frame, the latest state (the tracker's and the mapper's news win)."""

    def __init__(self) -> None:
        self.records: dict[int, DffReading] = {}

    def add(self, reading: DffReading) -> None:
        self.records[reading.frame_index] = reading

    def final(self, tracker: Tracker) -> tuple[DffReading, ...]:
        merged = dict(self.records)
        merged.update(tracker.dff_records)
        out = []
        for f in sorted(merged):
            r = merged[f]
            if r.status is DffReadingStatus.PENDING:
                r = skipped(r, "its keyframe never reached the mapper")
            out.append(r)
        return tuple(out)


def run_pipeline(sequence, config: PipelineConfig = PipelineConfig(), *, calibration=None, lens: ThinLens | None = None,
                 coc_mm: float | None = None, progress: Callable[[int, int], None] | None = None) -> PipelineResult:
    """Track, map and scale ``sequence`` (a slamscale.sequences.Sequence): the tracking loop here, the mapping
    worker beside it (``config.mode``), the focus readings fed to both through ``slamscale.online_dff``.

    calibration: the lens-position model for the sequence's focus readings (default: the one the sequence's
    ``focus_setup`` records); lens: the thin lens (default: the sequence's LensInfo); coc_mm: circle of confusion
    for the depth of field (default: the focus setup's, else two pixels of the recorded image's pitch). A frame that
    cannot be read is skipped (listed in ``skipped_frames``); the run always finishes.
    """
    t_start = time.perf_counter()
    camera = sequence.camera.without_distortion()
    n = len(sequence) if config.max_frames <= 0 else min(len(sequence), config.max_frames)
    if n == 0:
        raise InvalidInputError(f"the sequence {getattr(sequence, 'name', '')!r} has no frames")
    setup = sequence.focus_setup
    if config.synthetic_focus.enabled and not setup.synthesized:
        raise InvalidInputError("synthetic_focus is enabled but the sequence has no synthesized focus: open it with "
                                "slamscale.sim.synthetic_focus.with_synthetic_focus(sequence, config.synthetic_focus)")
    locks, notes = _lock_readings(setup, calibration, config)
    dff = _dff_context(sequence, camera, lens, coc_mm, config)
    mapping = open_mapping(config.mode, MappingSpec(camera, config.mapping, dff))
    tracker_config, readout_note = _rolling_shutter(sequence, config)
    if readout_note:
        notes.append(readout_note)
    tracker = Tracker(camera, tracker_config, mapping=mapping)
    readings = _Readings()
    waits = config.mode is not MappingMode.DETERMINISTIC and not config.playback_real_time  # (in process the mapper
    # is never behind: nothing to wait for; a live camera does not wait)
    loop = _TrackingLoop(sequence, tracker, readings, locks, config.history_interval_s, config.dff_readings,
                         config.playback_max_keyframes_in_flight if waits else None,
                         config.playback_catch_up_below_inliers if waits else 0, config.playback_real_time)
    threads = cv2.getNumThreads()
    host_froze = gc.get_freeze_count() > 0  # a host's own gc.freeze is left as it was
    gc.freeze()  # what is alive now (modules, the libraries' objects) stays out of the collector's full passes: one
    # over them cost 50-60 ms, inside a frame
    try:
        if config.opencv_threads > 0:
            cv2.setNumThreads(config.opencv_threads)
        loop.run(n, progress)
        tracker.finish()
        loop.sample(force=True)
    finally:
        tracker.close()
        cv2.setNumThreads(threads)
        if not host_froze:
            gc.unfreeze()
    notes += _run_notes(loop, tracker)
    ts, cam_from_world = tracker.trajectory()
    trajectory = None if len(ts) == 0 else Trajectory.from_matrices(ts, invert_rigid(cam_from_world))
    _, points = tracker.map.points_array()
    return PipelineResult(
        camera=camera, trajectory=trajectory, keyframes=_keyframe_trajectory(tracker), points_world=points,
        is_metric=tracker.is_metric, dff=readings.final(tracker), scale_history=tuple(loop.history), n_frames=n,
        n_tracked=loop.n_tracked, init_frame=loop.init_frame, frame_times_ms=np.asarray(loop.times),
        mapping=config.mapping.backend, mode=config.mode, elapsed_s=time.perf_counter() - t_start,
        mapping_stats=tracker.mapping_stats, io_times_ms=np.asarray(loop.io_times),
        frame_cpu_ms=np.asarray(loop.cpu_times), skipped_frames=tuple(loop.skipped_frames), notes=tuple(notes),
        earlier_maps=tracker.earlier_maps, mapper_waits_s=np.asarray(loop.waits_s),
        lateness_s=np.asarray(loop.lateness_s) if config.playback_real_time else None)


def _lock_readings(setup, calibration, config: PipelineConfig) -> tuple[LockReadings | None, list[str]]:
    """The reader that turns the sequence's AF locks into DFF readings (None without a calibration) and the notes
    that say where the readings come from."""
    notes: list[str] = [setup.synthesized] if setup.synthesized else []
    if calibration is not None:
        return LockReadings(calibration, config.dff, synthesized=bool(setup.synthesized)), notes
    calibration = setup.calibration
    if calibration is None:
        return None, notes + [f"no DFF: {setup.no_calibration_reason}; the map stays up to scale"]
    if setup.calibration_level is not None:
        # a camera API's own distances (Camera2 dioptres): their sigma is the API level's, per reading, and the
        # hill-climb step sigma (lens-driver units) does not apply
        return LockReadings(calibration, replace(config.dff, lock_position_sigma=0.0),
                            calibration_sigma=setup.position_sigma_for, compensation=setup.compensation), notes
    return LockReadings(calibration, config.dff, calibration_sigma=setup.calibration_sigma,
                        compensation=setup.compensation, synthesized=bool(setup.synthesized)), notes


def _dff_context(sequence, camera: PinholeCamera, lens: ThinLens | None, coc_mm: float | None,
                 config: PipelineConfig) -> DffContext:
    """What the mapper needs to place a reading's focused plane: AF window, thin lens, circle of confusion."""
    info, setup = sequence.lens, sequence.focus_setup
    if lens is None and info is not None:
        lens = ThinLens(info.focal_length_mm, info.f_number)
    if coc_mm is None:
        coc_mm = setup.coc_mm
    if coc_mm is None and info is not None:
        coc_mm = 2.0 * info.pixel_pitch_um * 1e-3
    return DffContext(camera, _af_roi(setup.af_roi, camera), lens, coc_mm or 0.005, config.min_focused_points)


def _rolling_shutter(sequence, config: PipelineConfig) -> tuple[TrackerConfig, str]:
    """The tracker's configuration with the recording's rolling-shutter readout (``rolling_shutter_from_recording``),
    and the note that says so ("" when nothing changed)."""
    readout = sequence.rolling_shutter_readout_s
    if not config.rolling_shutter_from_recording or config.tracker.rolling_shutter_readout_s > 0 or not readout:
        return config.tracker, ""
    return (replace(config.tracker, rolling_shutter_readout_s=float(readout)),
            f"rolling shutter corrected: readout {1e3 * readout:.1f} ms, from the recording")


def _run_notes(loop: "_TrackingLoop", tracker: Tracker) -> list[str]:
    """What the results must say about the run beside its numbers: no map, a failed mapper, unreadable frames, maps
    set aside by re-initialisations."""
    notes = [loop.pacing_stopped] if loop.pacing_stopped else []
    if loop.init_frame is None:
        notes.append(f"the tracker never initialised a map ({loop.why_not_initialised()})")
    stats = tracker.mapping_stats
    if stats.status is not MapperStatus.OK:
        notes.append(f"{stats.reason}; the frames after it were tracked without optimisation")
    if loop.skipped_frames:
        notes.append(f"{len(loop.skipped_frames)} frame(s) could not be read and were skipped, e.g. frame "
                     f"{loop.skipped_frames[0][0]}: {loop.skipped_frames[0][1]}")
    for m in tracker.earlier_maps:
        notes.append(f"tracking was lost at frame {m.lost_at_frame} and not re-localised: a new map was started; the "
                     f"earlier map ({len(m.timestamps_s)} tracked frames, {m.n_keyframes} keyframes, "
                     f"{len(m.points_world)} points, {'metric' if m.is_metric else 'up to scale'}) is kept in the "
                     f"report (earlier_maps/map_{m.generation}); trajectory and evaluation are the last map's")
    return notes


def _keyframe_trajectory(tracker: Tracker) -> Trajectory | None:
    ids = tracker.map.keyframe_ids
    if not ids:
        return None
    times = np.array([tracker.map.keyframe_time(k)[1] for k in ids])
    order = np.argsort(times, kind="stable")  # a keyframe placed at a DFF lock during initialisation comes later
    return Trajectory.from_matrices(times[order], invert_rigid(tracker.map.poses(np.asarray(ids)[order])))


PACING_TIMEOUT_S = 30.0  # the longest the playback waits for the mapper at one frame


class _TrackingLoop:
    """The per-frame loop of run_pipeline: frame in, focus reading to online DFF, frame to the tracker."""

    def __init__(self, sequence, tracker: Tracker, readings: _Readings, locks: LockReadings | None,
                 history_interval_s: float, policy: DffReadingPolicy = DffReadingPolicy.EVERY,
                 max_in_flight: int | None = None, catch_up_below_inliers: int = 0, real_time: bool = False) -> None:
        self.sequence, self.tracker, self.readings, self.locks = sequence, tracker, readings, locks
        self.policy, self.history_interval_s, self.max_in_flight = policy, history_interval_s, max_in_flight
        self.catch_up_below_inliers = catch_up_below_inliers
        self.real_time = real_time
        self._clock: tuple[float, float] | None = None  # (wall clock, timestamp) of the first frame: real-time playback
        self.lateness_s: list[float] = []  # per frame, how late the tracker got it (real-time playback)
        self._weak = False  # the last frame was tracked on few inliers
        self.pacing_stopped = ""
        self.waits_s: list[float] = []
        self.times: list[float] = []
        self.cpu_times: list[float] = []
        self.io_times: list[float] = []
        self.skipped_frames: list[tuple[int, str]] = []
        self.history: list[ScaleSample] = []
        self.n_tracked, self.init_frame = 0, None
        self.init_reasons: dict[str, tuple[int, str]] = {}
        self._last_sample_t = -np.inf
        self._n_dff_seen = 0
        self._t = 0.0

    def run(self, n: int, progress) -> None:
        for i in range(n):
            t_io = time.perf_counter()
            try:
                image = self.sequence.image(i, grey=True, undistort=True)
            except DataFormatError as exc:
                log.warning("frame %d skipped: %s", i, exc)
                self.skipped_frames.append((i, str(exc)))
                continue
            self.io_times.append((time.perf_counter() - t_io) * 1e3)
            self._t = t = float(self.sequence.timestamps_s[i])
            self._feed_focus(i, t)
            if self.real_time:
                self._at_camera_time(t)
            self._pace()
            result = self.tracker.process(image, t)
            self._weak = result.state is TrackerState.TRACKING and result.n_inliers < self.catch_up_below_inliers
            self.times.append(result.timing_ms)
            self.cpu_times.append(result.cpu_ms)
            if result.init_status is not None and result.init_status is not InitStatus.OK:
                count, _ = self.init_reasons.get(result.init_status.value, (0, ""))
                self.init_reasons[result.init_status.value] = (count + 1, result.reason)
            if result.cam_from_world is not None:
                self.n_tracked += 1
                if self.init_frame is None:
                    self.init_frame = i
            if result.map_updates:
                self.sample()
            if progress is not None:
                progress(i + 1, n)

    def _at_camera_time(self, t: float) -> None:
        """Real-time playback: wait until the frame's time comes (its timestamp after the first frame's, on the
        wall clock); a frame already late is handed over at once and its lateness recorded."""
        now = time.perf_counter()
        if self._clock is None:
            self._clock = (now, t)
        due = self._clock[0] + (t - self._clock[1])
        if due > now:
            time.sleep(due - now)
        self.lateness_s.append(max(0.0, now - due))

    def _pace(self) -> None:
        if self.max_in_flight is None:
            return
        start = time.perf_counter()
        applied = self.tracker.wait_for_mapper(0 if self._weak else self.max_in_flight, timeout_s=PACING_TIMEOUT_S)
        waited = time.perf_counter() - start
        if applied:
            self.waits_s.append(waited)
            self.sample()
        elif waited >= PACING_TIMEOUT_S:  # a mapper that gives nothing for that long: stop waiting for it
            self.max_in_flight = None
            self.pacing_stopped = (f"the mapper sent nothing for {PACING_TIMEOUT_S:g} s; the playback stopped waiting "
                                   f"for it at frame {len(self.times)}")
            log.warning("%s", self.pacing_stopped)

    def _feed_focus(self, i: int, t: float) -> None:
        if self.locks is None:
            return
        seq = self.sequence
        reading = self.locks.feed(i, t, seq.focus(i), seq.focus_fom(i), seq.pitch_deg(i))
        if reading is None:
            return
        if reading.status is not DffReadingStatus.PENDING:
            self.readings.add(reading)
        elif self.policy is DffReadingPolicy.UNTIL_METRIC and self.tracker.is_metric:
            self.readings.add(skipped(reading, "the run uses DFF readings only until the map is metric "
                                               "(dff_readings until-metric)"))
        elif self.tracker.state in (TrackerState.TRACKING, TrackerState.INITIALISING):
            self.readings.add(reading)
            self.tracker.request_keyframe(reading)
        else:
            self.readings.add(skipped(reading, f"AF locked at frame {i} while the tracker was "
                                               f"{self.tracker.state.value}: the reading has no pose in the map"))

    def sample(self, force: bool = False) -> None:
        """The map's keyframe centres now, for the scale-over-time evaluation (bounded: at most one sample per
        history interval, plus one after each DFF reading the mapper resolved)."""
        n_dff = len(self.tracker.dff_records)
        if not force and n_dff == self._n_dff_seen and self._t - self._last_sample_t < self.history_interval_s:
            return
        self._n_dff_seen, self._last_sample_t = n_dff, self._t
        ids = self.tracker.map.keyframe_ids
        if not ids:
            return
        times = np.array([self.tracker.map.keyframe_time(k)[1] for k in ids])
        self.history.append(ScaleSample(self._t, self.tracker.is_metric, times,
                                        camera_centres(self.tracker.map.poses(ids))))

    def why_not_initialised(self) -> str:
        if not self.init_reasons:
            return "no frame had enough features to start"
        status, (count, reason) = max(self.init_reasons.items(), key=lambda kv: kv[1][0])
        return f"{status} on {count} frames, e.g. {reason}"
