"""A PTAM-style monocular tracker: two-view initialisation, KLT tracking, PnP, keyframes; mapping runs elsewhere.

State machine: WAITING (no reference frame) -> INITIALISING (tracking from a reference frame until the two-view
initialisation accepts) -> TRACKING <-> LOST (the tracks at the loss are followed on by KLT and resume tracking once
enough of them are map points, e.g. when a mapper that fell behind sends its points; re-localisation against the
recent keyframes' images, every track of theirs that is a point by then, then against every keyframe of the map
through :mod:`tracker.keyframe_index`; after
``TrackingConfig.reinitialise_after_lost_frames`` failed frames the map is set aside (kept as an
:class:`EarlierMap`) and initialisation restarts).

Tracking against the map (opt-in): after every keyframe, in the tracked frames that follow it (the frame after the
keyframe indexes it, each of the next ones searches one vertical band of the image), the map's points the tracker no
longer follows are projected and searched for among the frame's corners (:mod:`tracker.map_search`): a point found
again takes its old id (an observation for the mapper instead of a new point), a new track found on an old point is
merged into it (``merge_duplicates``), and points too often searched for and not found are culled.

The tracker never waits for the mapper (PTAM's parallel tracking and mapping): a keyframe goes to the mapping
transport as a :class:`tracker.messages.KeyframeMessage` (``submit`` never blocks) and the mapper's
:class:`tracker.messages.MapUpdate` s are applied at the start of the next frames, as they arrive. New map points
come only from the mapper (it triangulates the candidate tracks); the two-view initialisation's points are the
tracker's own. With the deterministic transport every keyframe is mapped before the next frame.

Images must be undistorted (H, W) uint8 grey frames of the camera's size; poses are (4, 4) cam_from_world in map
units (median depth 1 at initialisation) until the mapper makes the map metric. Bad frames (blank, wrong size,
non-increasing timestamp) are skipped with a ``FrameStatus`` and never change the tracker's state.

Trajectory: each tracked frame is stored relative to its reference keyframe (and the map unit it was tracked in),
so the final trajectory follows the optimised keyframes: ``trajectory()``.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, replace
from enum import Enum

import cv2
import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from slamscale.geometry import camera_centre, invert_rigid, orthonormalised, scale_translation, transform_points
from slamscale.online_dff import DffReading, skipped
from tracker.features import FeatureConfig, box_around, detect_features
from tracker.keyframe_index import ORB_SCALE, KeyframeIndex, KeyframeIndexConfig
from tracker.matching import one_to_one, pairs_within
from tracker.keyframes import KeyframeConfig, KeyframeReason, decide_keyframe
from tracker.map_search import (MapSearchConfig, SearchMatcher, classify_matches, image_band, in_image,
                                match_at_octaves, octave_shift, refine_corners, search_corners, seen_alike, spread)
from tracker.klt import KltConfig, track
from tracker.local_mapping import BackendKind, LocalMappingConfig
from tracker.map import TrackerMap
from tracker.mapping_worker import MappingSpec, SynchronousMapping
from tracker.messages import KeyframeMessage, MapperStatus, MapUpdate
from tracker.patch_search import affine_warps, search_patches, warp_patches
from tracker.pnp import PnpConfig, PoseStatus, estimate_pose
from tracker.refind import KeyframeImage
from tracker.triangulation import TriangulationConfig, parallax_deg
from tracker.tracks import Tracks
from tracker.two_view import InitStatus, TwoViewConfig, TwoViewModel, initialise_two_view

logger = logging.getLogger(__name__)


class TrackerState(Enum):
    WAITING = "waiting"
    INITIALISING = "initialising"
    TRACKING = "tracking"
    LOST = "lost"


class FrameStatus(Enum):
    OK = "ok"
    BLANK_FRAME = "blank_frame"
    WRONG_SIZE = "wrong_size"
    BAD_TIMESTAMP = "bad_timestamp"
    INVALID_IMAGE = "invalid_image"


@dataclass(frozen=True)
class TrackingConfig:
    """State-machine thresholds.

    max_keyframes_in_flight: keyframes sent to the mapper and not yet taken in, above which a keyframe the policy
    only wants for baseline (parallax, interval) waits (PTAM: no new keyframe while the map maker's queue is full);
    a keyframe for too few tracked points, a requested one (a DFF reading) and a tracking emergency do not wait:
    the tracker's new points come from the mapper, and a slow mapper takes queued keyframes in one batch."""

    min_map_points: int = 30  # tracked map-point inliers below which the frame is LOST
    max_init_frames: int = 30  # the initialisation reference is replaced after this many frames
    relocalisation_keyframes: int = 5
    reinitialise_after_lost_frames: int = 60  # 0 never re-initialises
    min_image_std: float = 2.0  # grey-level standard deviation below which a frame is BLANK
    max_motion_gap_s: float = 0.2  # the constant-velocity model is not trusted across longer gaps
    cull_min_inlier_ratio: float = 0.6
    cull_min_visible: int = 4
    max_keyframes_in_flight: int = 2
    recent_frames: int = 240  # frame poses kept for the DFF hunt-to-keyframe motion correction
    follow_tracks_when_lost: bool = True  # a lost tracker follows its tracks on and resumes from them (_resume_following)


@dataclass(frozen=True)
class TrackerConfig:
    features: FeatureConfig = FeatureConfig()
    klt: KltConfig = KltConfig()
    two_view: TwoViewConfig = TwoViewConfig()
    triangulation: TriangulationConfig = TriangulationConfig()
    pnp: PnpConfig = PnpConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    tracking: TrackingConfig = TrackingConfig()
    relocalisation: KeyframeIndexConfig = KeyframeIndexConfig()
    map_search: MapSearchConfig = MapSearchConfig()
    # rolling shutter: the time from the exposure of the first image row to the last one's (0: a global shutter).
    # With a rolling shutter each row sees the camera at another moment, so a moving camera's frame is not one
    # pinhole view; the pixels that go to PnP, the two-view initialisation and the mapper are moved to where they
    # would be at the centre row's time, along their image velocity (first order; the KLT pixels stay as tracked;
    # re-localisation uses the image pixels)
    rolling_shutter_readout_s: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= float(self.rolling_shutter_readout_s) < 1.0:
            raise InvalidInputError(f"TrackerConfig.rolling_shutter_readout_s must be in [0, 1) s, got "
                                    f"{self.rolling_shutter_readout_s!r}")


@dataclass(frozen=True)
class FrameResult:
    """What happened to one frame. cam_from_world (4, 4) is None unless the frame was tracked; timing_ms is the
    tracking latency (map updates applied, tracking, the keyframe message sent); map_updates: how many mapper
    updates were applied during this frame."""

    frame_index: int
    timestamp_s: float
    state: TrackerState
    frame_status: FrameStatus
    reason: str
    cam_from_world: np.ndarray | None
    n_tracked: int
    n_inliers: int
    keyframe_created: bool
    init_status: InitStatus | None
    timing_ms: float
    init_model: TwoViewModel | None = None  # the two-view model chosen when this frame initialised the map
    map_updates: int = 0
    cpu_ms: float = 0.0  # CPU time of the tracking thread for this frame (timing_ms minus waiting for a core)


@dataclass(frozen=True)
class MappingStats:
    """What the tracker saw of the mapper."""

    keyframes_sent: int
    updates_applied: int
    max_keyframes_merged: int
    keyframes_deferred: int
    status: MapperStatus
    reason: str
    solve_times_s: tuple[float, ...]
    graph_keyframes: int = 0  # in the GTSAM graph at the last update (redundant keyframes stay out)
    graph_points: int = 0
    points_made: int = 0  # map points the current map has had (live or not)
    observations_per_point: float = 0.0  # keyframes that observed each of them, mean (tracker.map.TrackerMap)
    points_found_again: int = 0  # by the search of the map after keyframes (tracker.map_search)
    points_merged: int = 0
    refind_steps: tuple[int, int] = (0, 0)  # the mapper's re-find steps (done, skipped: a keyframe waited)


@dataclass(frozen=True, eq=False)
class EarlierMap:
    """A map the tracker set aside to re-initialise after being lost for too long: kept with its trajectory, never
    silently dropped. Its world frame (and unit, unless ``is_metric``) is its own: it cannot be joined to the next
    map without a relocalisation across them (not built yet)."""

    generation: int
    lost_at_frame: int  # the first frame of the loss that ended the map
    timestamps_s: np.ndarray  # (N,) tracked frames of the map
    cam_from_world: np.ndarray  # (N, 4, 4) their poses at the time the map was set aside
    points_world: np.ndarray  # (P, 3)
    n_keyframes: int
    is_metric: bool


class _InitialisationFrames:
    """The tracks of the frames between a map's initialisation reference and its initialisation frame, placed by
    PnP against the two-view points on demand (each frame once). A placed pose is cam_from_world in the map's first
    unit, relative to its first keyframe ``kf0`` (the identity when placed)."""

    def __init__(self, kf0: int, point_ids: np.ndarray, points: np.ndarray,
                 frames: dict[int, tuple[float, np.ndarray, np.ndarray]]) -> None:
        self.kf0 = kf0
        order = np.argsort(point_ids)
        self._sorted_ids, self._sorted_points = point_ids[order], points[order]
        self._frames = frames  # frame -> (t, track ids, px)
        self._placed: dict[int, tuple[float, np.ndarray, np.ndarray, np.ndarray] | None] = {}
        self.first_tracked_frame = max(frames, default=-1) + 1

    def place(self, frame: int, K: np.ndarray, pnp: PnpConfig, min_points: int):
        """(t, cam_from_world, inlier track ids, their px) of ``frame``, or None (not stored, too few map points
        or the PnP failed)."""
        if frame not in self._placed:
            self._placed[frame] = self._solve(frame, K, pnp, min_points)
        return self._placed[frame]

    def _solve(self, frame, K, pnp, min_points):
        if frame not in self._frames or len(self._sorted_ids) == 0:
            return None
        t, tids, px = self._frames[frame]
        pos = np.searchsorted(self._sorted_ids, tids).clip(0, len(self._sorted_ids) - 1)
        keep = self._sorted_ids[pos] == tids
        if keep.sum() < min_points:
            return None
        est = estimate_pose(self._sorted_points[pos[keep]], px[keep], K, pnp, np.eye(4))
        if est.status is not PoseStatus.OK or est.n_inliers < min_points:
            return None
        return t, est.cam_from_world, tids[keep][est.inliers], px[keep][est.inliers]


def _no_optimisation(camera: PinholeCamera) -> SynchronousMapping:
    return SynchronousMapping(MappingSpec(camera.without_distortion(), LocalMappingConfig(backend=BackendKind.NONE)))


class Tracker:
    """Monocular tracker. ``process`` one undistorted grey frame at a time; ``finish`` at the end (waits for the
    mapper's last update); ``trajectory()`` and ``map`` expose the result.

    mapping: the mapping transport (``tracker.mapping_worker``: SynchronousMapping or ProcessMapping); None: an
    in-process mapper without optimisation (triangulation only)."""

    def __init__(self, camera: PinholeCamera, config: TrackerConfig = TrackerConfig(), mapping=None) -> None:
        if camera.has_distortion:
            raise InvalidInputError("Tracker needs undistorted frames: undistort them (cv2.undistort) and pass "
                                    "camera.without_distortion()")
        self.camera, self.config = camera, config
        self._mapping = mapping if mapping is not None else _no_optimisation(camera)
        # the search needs a back end: without one, nothing reconciles an old point's drifted position with the
        # view that finds it again (its residual would stay on every later keyframe)
        self._search_map_points = config.map_search.enabled and self._mapping.optimises
        self._send_images = self._mapping.refinds
        self._K = camera.K
        self.map = TrackerMap(keep_images=config.tracking.relocalisation_keyframes)
        self._index = self._new_index()  # every keyframe of the map
        self._state = TrackerState.WAITING
        self._frame_index = -1
        self._last_input_ts: float | None = None
        self._prev_img: np.ndarray | None = None
        self._prev_ts = 0.0
        self._tracks = Tracks.empty()
        self._following = Tracks.empty()  # the tracks at a loss, followed frame to frame while lost
        self._last_pose = np.eye(4)
        self._velocity: np.ndarray | None = None  # cam_now_from_cam_previous
        self._kf_id, self._kf_frame, self._kf_ts, self._n_at_kf = -1, 0, 0.0, 0
        self._kf_track_ids: np.ndarray | None = None  # the tracks at the reference keyframe
        self._ref: tuple | None = None  # (frame_index, t, image) of the initialisation reference
        self._lost_frames = 0
        self._requested: list[DffReading] = []
        self._init_readings: list[DffReading] = []
        self._init_frames: list[tuple[int, float, np.ndarray, np.ndarray]] = []  # (frame, t, track ids, px)
        self._unplaced: _InitialisationFrames | None = None  # the current map's initialisation frames
        self._keyframe_requested = False
        self._culled: list[np.ndarray] = []
        # trajectory of the current map: per tracked frame (t, reference keyframe, cam_from_reference, unit epoch)
        self._traj: list[tuple[float, int, np.ndarray, int]] = []
        self._earlier: list[EarlierMap] = []
        self._recent: deque = deque(maxlen=max(1, config.tracking.recent_frames))  # (frame, kf, rel, epoch)
        self._unit_scale = [1.0]  # cumulative unit scale of each epoch of the current map
        self._version = 0  # last MapUpdate applied
        self._sent_keyframes: deque[int] = deque()
        self._mapper_done_kf = -1
        self.is_metric = False
        self.dff_records: dict[int, DffReading] = {}  # frame_index -> latest state of each reading
        self._n_sent = self._n_applied = self._max_merged = self._n_deferred = 0
        self._n_found = self._n_merged = 0
        self._bands_due = 0  # the map search runs in the tracked frames after each keyframe, one band in each
        self._next_band = 0  # the image band the next search frame searches (cyclic over keyframes)
        self._index_due: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None  # (kf, image, ids, px)
        self._pending_merges: list[np.ndarray] = []  # (duplicate, kept) pairs for the next keyframe message
        self._reserved_ids = np.zeros(0, np.int64)  # visible points the last search did not find
        self._kf_image: np.ndarray | None = None  # the last keyframe's image (the search's finds are traced back)
        self._late: tuple[int, np.ndarray, np.ndarray] | None = None  # (keyframe, ids, px) for the next message
        self._updates_this_frame = 0
        self._graph_size = (0, 0)
        self._refind_steps = (0, 0)
        self._solve_times: list[float] = []
        self._mapper_status, self._mapper_reason = MapperStatus.OK, ""

    def _new_index(self) -> KeyframeIndex:
        """An empty keyframe index; each map point's descriptor is kept at the map search's ORB octaves (1 without
        it), and its patch when the search matches patches."""
        cfg = self.config.map_search
        if not self._search_map_points:
            return KeyframeIndex(self.config.relocalisation, 1)
        patch = int(cfg.stored_patch_px) if cfg.matcher is SearchMatcher.PATCH else 0
        return KeyframeIndex(self.config.relocalisation, int(cfg.scale_levels), patch)

    def request_keyframe(self, reading: DffReading | None = None) -> None:
        """Make the next successfully tracked frame a keyframe (the frame of an autofocus lock, so that its DFF
        reading refers to a pose in the map); ``reading`` goes to the mapper with that keyframe.

        While INITIALISING, a reading waits for the initialisation: its lock frame then gets a keyframe of its own,
        placed by PnP against the new map from the tracks stored since the reference frame (the autofocus usually
        locks right at the start of a session, before the map exists)."""
        if self._state is TrackerState.INITIALISING and reading is not None:
            self._init_readings.append(reading)
            return
        self._keyframe_requested = True
        if reading is not None:
            self._requested.append(reading)

    @property
    def state(self) -> TrackerState:
        return self._state

    @property
    def earlier_maps(self) -> tuple[EarlierMap, ...]:
        """The maps set aside by re-initialisations, oldest first (the current map is ``map``)."""
        return tuple(self._earlier)

    @property
    def mapping_stats(self) -> MappingStats:
        made, per_point = self.map.observation_stats()
        return MappingStats(self._n_sent, self._n_applied, self._max_merged, self._n_deferred, self._mapper_status,
                            self._mapper_reason, tuple(self._solve_times), self._graph_size[0], self._graph_size[1],
                            made, per_point, self._n_found, self._n_merged, self._refind_steps)

    # ---- public -----------------------------------------------------------------------------------------------
    def process(self, image_grey: np.ndarray, timestamp_s: float) -> FrameResult:
        """Track one frame: image_grey (H, W) uint8 undistorted, timestamp_s strictly increasing."""
        t0, c0 = time.perf_counter(), time.thread_time()
        self._frame_index += 1
        self._updates_this_frame = 0
        self._apply_updates(self._mapping.poll())
        img, status, reason = self._check_input(image_grey, timestamp_s)
        if status is not FrameStatus.OK:
            logger.info("frame %d skipped: %s", self._frame_index, reason)
            return self._result(float(timestamp_s) if np.isfinite(timestamp_s) else float("nan"), (t0, c0),
                                frame_status=status, reason=reason, map_updates=self._updates_this_frame)
        ts = float(timestamp_s)
        handler = {TrackerState.WAITING: self._wait, TrackerState.INITIALISING: self._initialise,
                   TrackerState.TRACKING: self._track, TrackerState.LOST: self._relocalise}[self._state]
        out = handler(img, ts)
        self._prev_img, self._prev_ts = img, ts
        return self._result(ts, (t0, c0), map_updates=self._updates_this_frame, **out)

    def wait_for_mapper(self, max_in_flight: int, timeout_s: float = 10.0) -> int:
        """Offline playback's pacing: apply the mapper's updates as they come until at most ``max_in_flight``
        keyframes are with it (or ``timeout_s`` passes, or it failed). A live camera gives the mapper this time
        between frames; a recording read as fast as the tracker goes would otherwise run ahead of its map. Returns
        how many updates were applied. ``process`` itself never waits."""
        applied = 0
        deadline = time.perf_counter() + timeout_s
        while (len(self._sent_keyframes) > max_in_flight and self._mapper_status is MapperStatus.OK
               and time.perf_counter() < deadline):
            updates = self._mapping.wait(0.005)
            self._apply_updates(updates)
            applied += len(updates)
        return applied

    def finish(self) -> None:
        """End of the sequence: every remaining mapper update (the batch mapper's final solve among them) applied."""
        self._apply_updates(self._mapping.finish())
        for reading in self._requested:
            self._skip(reading, "the sequence ended before a keyframe could be made at the reading's frame")
        self._requested = []

    def close(self) -> None:
        self._mapping.close()

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Tracked frames of the current map: timestamps_s (N,), cam_from_world (N, 4, 4) (keyframe-relative poses
        composed with the keyframes' current, possibly optimised, poses)."""
        if not self._traj:
            return np.zeros(0), np.zeros((0, 4, 4))
        ts = np.array([e[0] for e in self._traj])
        kfs = np.array([e[1] for e in self._traj], dtype=np.int64)
        rel = np.stack([e[2] for e in self._traj])
        ratio = self._unit_scale[-1] / np.array([self._unit_scale[e[3]] for e in self._traj])
        rel[:, :3, 3] *= ratio[:, None]
        return ts, rel @ self.map.poses(kfs)

    # ---- map updates ------------------------------------------------------------------------------------------
    def _apply_updates(self, updates: list[MapUpdate]) -> None:
        for u in updates:
            self._apply(u)
        self._updates_this_frame += len(updates)

    def _stand_in_mapping(self) -> SynchronousMapping:
        """The mapping after a mapper failure: triangulation only, started from the map as it is here (every keyframe
        pose, the points being tracked, the unit of the last update and whether it is metric), so that tracking goes
        on in the same frame and unit; DFF readings are not used any more."""
        mapping = _no_optimisation(self.camera)
        ids = self._tracks.track_id[self.map.is_point(self._tracks.track_id)]
        kfs = self.map.keyframe_ids
        mapping.core.seed(self.map.generation, self._version, dict(zip(kfs, self.map.poses(kfs))), ids,
                          self.map.positions(ids), self.is_metric)
        return mapping

    def _apply(self, u: MapUpdate) -> None:
        if u.status is not MapperStatus.OK:
            logger.error("%s; tracking goes on without optimisation", u.reason)
            self._mapper_status, self._mapper_reason = u.status, u.reason
            self._mapping.close()
            self._mapping = self._stand_in_mapping()
            self._search_map_points = self._send_images = False
            return
        for r in u.dff:
            self.dff_records[r.frame_index] = r
        if u.generation != self.map.generation:
            return
        self._n_applied += 1
        self.map.count_observations(u.refound_point_ids)
        self._graph_size = (u.graph_keyframes, u.graph_points)
        self._refind_steps = tuple(u.refind_steps)
        self._max_merged = max(self._max_merged, u.n_keyframes_merged)
        if u.n_keyframes_merged:
            self._solve_times.append(u.solve_time_s)
        self._mapper_done_kf = max(self._mapper_done_kf, u.keyframes_done)
        while self._sent_keyframes and self._sent_keyframes[0] <= self._mapper_done_kf:
            self._sent_keyframes.popleft()
        tracking = self._kf_id >= 0 and self._state in (TrackerState.TRACKING, TrackerState.LOST)
        rel = self._last_pose @ invert_rigid(self.map.pose(self._kf_id)) if tracking else None
        # keyframes the mapper has not taken in yet follow its correction of the last one it has (a chain
        # relative to it), so that the tracker's map stays in one frame and one unit
        anchor = u.keyframes_done
        newer = [k for k in self.map.keyframe_ids if k > anchor]
        newer_rel = self.map.poses(newer) @ invert_rigid(self.map.pose(anchor)) if newer and anchor >= 0 else None
        self.map.set_poses(u.keyframe_ids, u.cam_from_world)
        if u.unit_change != 1.0:
            logger.info("map rescaled by %.4g (update %d)", u.unit_change, u.version)
            self._unit_scale.append(self._unit_scale[-1] * u.unit_change)
            if self._velocity is not None:
                self._velocity = scale_translation(self._velocity, u.unit_change)
            if rel is not None:
                rel = scale_translation(rel, u.unit_change)
            if newer_rel is not None:
                newer_rel = scale_translation(newer_rel, u.unit_change)
        if newer_rel is not None:
            self.map.set_poses(newer, orthonormalised(newer_rel @ self.map.pose(anchor)))
        self.map.kill(u.removed_point_ids)
        self.map.kill(u.rejected_track_ids)
        self.map.set_points(u.point_ids, u.points_world)
        self._relabel(u.relabelled_track_ids)
        self._recount_reference()
        if rel is not None:
            self._last_pose = orthonormalised(rel @ self.map.pose(self._kf_id))
        self._version = u.version
        self.is_metric = u.is_metric

    def _relabel(self, pairs: np.ndarray) -> None:
        """(candidate track, map point) pairs the mapper's re-find found to be one point (``tracker.refind``): the
        candidate's track follows the point from now on (PnP uses it); where the point is tracked already, or is no
        live point here, the candidate's track is dropped."""
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        if len(pairs) == 0:
            return
        ids = self._tracks.track_id.copy()
        tracked = set(ids.tolist())
        row = {int(i): r for r, i in enumerate(ids.tolist())}
        for c, p in pairs.tolist():
            if c not in row:
                continue
            if p in tracked or not self.map.is_point([p])[0]:
                ids[row[c]] = -1
            else:
                ids[row[c]] = p
                tracked.add(p)
        self._tracks = replace(self._tracks, track_id=ids).select(ids >= 0)
        self.map.kill(pairs[:, 0])

    # ---- input --------------------------------------------------------------------------------------------------
    def _check_input(self, image, timestamp_s) -> tuple[np.ndarray | None, FrameStatus, str]:
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
            what = type(image).__name__ if not isinstance(image, np.ndarray) else f"{image.dtype} {image.shape}"
            return None, FrameStatus.INVALID_IMAGE, f"expected a (H, W) uint8 grey image, got {what}"
        if image.ndim == 3:
            if image.shape[2] == 1:
                image = image[:, :, 0]
            elif image.shape[2] == 3:
                image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            else:
                return None, FrameStatus.INVALID_IMAGE, f"expected 1 or 3 channels, got shape {image.shape}"
        h, w = image.shape
        if (w, h) != self.camera.size:
            return None, FrameStatus.WRONG_SIZE, (f"frame is {w}x{h} but the camera is {self.camera.width_px}x"
                                                  f"{self.camera.height_px}; resize it or use camera.scaled()")
        try:
            t = float(timestamp_s)
        except (TypeError, ValueError):
            return None, FrameStatus.BAD_TIMESTAMP, f"timestamp {timestamp_s!r} is not a number"
        if not np.isfinite(t) or (self._last_input_ts is not None and t <= self._last_input_ts):
            return None, FrameStatus.BAD_TIMESTAMP, (f"timestamp {t!r} is not finite or not after the previous "
                                                     f"{self._last_input_ts!r}")
        self._last_input_ts = t
        std = float(cv2.meanStdDev(image)[1][0, 0])
        if std < self.config.tracking.min_image_std:
            return None, FrameStatus.BLANK_FRAME, f"image contrast (std {std:.2f}) too low"
        return np.ascontiguousarray(image), FrameStatus.OK, ""

    def _result(self, ts, start, frame_status=FrameStatus.OK, reason="", pose=None, n_tracked=0, n_inliers=0,
                keyframe=False, init_status=None, init_model=None, map_updates=0) -> FrameResult:
        t0, c0 = start
        return FrameResult(self._frame_index, ts, self._state, frame_status, reason,
                           None if pose is None else pose.copy(), int(n_tracked), int(n_inliers), bool(keyframe),
                           init_status, (time.perf_counter() - t0) * 1e3, init_model, map_updates,
                           (time.thread_time() - c0) * 1e3)

    # ---- initialisation -----------------------------------------------------------------------------------------
    def _wait(self, img, ts) -> dict:
        pts = detect_features(img, self.config.features)
        if len(pts) < self.config.two_view.min_tracks:
            self._state = TrackerState.WAITING
            return dict(reason=f"{len(pts)} features, need {self.config.two_view.min_tracks} to start")
        self._ref = (self._frame_index, ts, img)
        self._tracks = Tracks.new(pts, self.map.new_ids(len(pts)))
        self._init_frames = []
        for reading in self._init_readings:
            self._skip(reading, f"AF locked at frame {reading.frame_index}, before the tracker's initialisation "
                                f"reference frame {self._frame_index}: the reading has no pose in the map")
        self._init_readings = []
        self._state = TrackerState.INITIALISING
        return dict(reason="reference frame set", n_tracked=len(pts))

    def _initialise(self, img, ts) -> dict:
        klt = replace(self.config.klt, window_px=self.config.klt.init_window_px)
        r = track(self._prev_img, img, self._tracks.px, klt)
        self._tracks = self._tracks.moved(r.points_px, ts - self._prev_ts).select(r.ok)
        self._init_frames.append((self._frame_index, ts, self._tracks.track_id, self._tracks.px))
        cfg = self.config.two_view
        if len(self._tracks) < cfg.min_tracks:
            out = self._wait(img, ts)
            return dict(out, init_status=InitStatus.TOO_FEW_TRACKS, reason="tracks lost; new reference frame")
        ref_px = self._geometric_px(self._tracks.origin_px, self._tracks.origin_velocity_px_s)
        res = initialise_two_view(ref_px, self._geometric_px(), self._K, cfg, seed=self._frame_index)
        if res.status is not InitStatus.OK:
            if self._frame_index - self._ref[0] >= self.config.tracking.max_init_frames:
                self._wait(img, ts)
            return dict(init_status=res.status, reason=res.reason, n_tracked=len(ref_px))
        ref_index, ref_ts, ref_img = self._ref
        self._tracks = self._tracks.select(res.good)
        ref_px = ref_px[res.good]
        ids = self._tracks.track_id
        kf0 = self.map.add_keyframe(ref_index, ref_ts, np.eye(4), ref_img)
        kf1 = self.map.add_keyframe(self._frame_index, ts, res.cam2_from_cam1, img)
        points = res.points_world[res.good]
        self.map.set_points(ids, points)
        self.map.set_keyframe_points(kf0, ids, self._tracks.origin_px)  # image pixels: re-localisation tracks them
        self._traj = [(ref_ts, kf0, np.eye(4), 0), (ts, kf1, np.eye(4), 0)]
        self.map.set_keyframe_points(kf1, ids, self._tracks.px)
        self._index.add(kf0, ref_img, ids, self._tracks.origin_px)
        self._index.add(kf1, img, ids, self._tracks.px)
        self._send(kf0, ref_index, ref_ts, -1, np.eye(4), ids, ref_px, image=self._keyframe_image(ref_img))
        self._add_candidates(img)
        self.map.count_keyframe_observations(ids)  # kf0
        self.map.count_keyframe_observations(self._tracks.track_id)
        self._send(kf1, self._frame_index, ts, kf0, res.cam2_from_cam1, self._tracks.track_id, self._geometric_px(),
                   new_points=(ids.copy(), points.copy()), image=self._keyframe_image(img))
        self._set_reference(kf1, ts)
        self._last_pose = self.map.pose(kf1)
        self._velocity = None
        self._state = TrackerState.TRACKING
        self._place_initialisation_frames(kf0, kf1, ids, points)
        logger.info("initialised at frame %d: %s", self._frame_index, res.reason)
        return dict(init_status=InitStatus.OK, init_model=res.model, reason=res.reason, pose=self._last_pose,
                    n_tracked=len(ids), n_inliers=len(ids), keyframe=True)

    def _place_initialisation_frames(self, kf0: int, kf1: int, point_ids: np.ndarray, points: np.ndarray) -> None:
        """The frames between the reference and the initialisation frame are placed by PnP against the new points
        when a pose of one is asked for (``_pose_of_frame``: a DFF hunt that began during the initialisation), not
        all at once: 26 PnPs cost ~30 ms on the initialisation frame. Each DFF reading taken meanwhile gets a
        keyframe at its lock frame (sent after kf1), with its hunt frames' poses."""
        self._unplaced = _InitialisationFrames(kf0, point_ids, points, {f: (t, tids, px) for f, t, tids, px in
                                                                        self._init_frames[:-1]})
        self._recent.append((self._frame_index, kf1, np.eye(4), 0))
        readings, self._init_readings, self._init_frames = self._init_readings, [], []
        for reading in readings:
            f = reading.frame_index
            placed = self._unplaced.place(f, self._K, self.config.pnp, self.config.tracking.min_map_points)
            if f == self._frame_index:  # locked at the initialisation frame: the next keyframe carries it
                self.request_keyframe(reading)
            elif placed is not None:
                t, T, tids, px = placed
                kf = self.map.add_keyframe(f, t, T)
                self.map.count_keyframe_observations(tids)
                self._send(kf, f, t, kf0, T, tids, px, dff=reading, hunt_from_keyframe=self._hunt_from_keyframe(
                    reading, T))
            else:
                self._skip(reading, f"AF locked at frame {f} during the initialisation, but that frame could not be "
                                    "placed in the new map (too few of its tracks became map points)")

    # ---- tracking -----------------------------------------------------------------------------------------------
    def _predict(self, ts) -> np.ndarray:
        if self._velocity is None or ts - self._prev_ts > self.config.tracking.max_motion_gap_s:
            return self._last_pose.copy()
        return self._velocity @ self._last_pose

    def _predicted_px(self, pose: np.ndarray, mapped: np.ndarray) -> np.ndarray | None:
        """Where the motion model expects each track; None without a velocity (KLT then starts at the old px)."""
        if self._velocity is None or len(self._tracks) == 0:
            return None
        pred = self._tracks.px.copy()
        idx = np.flatnonzero(mapped)
        pc = transform_points(pose, self.map.positions(self._tracks.track_id[idx]))
        front = pc[:, 2] > 1e-6
        if front.sum() < 3:
            return None
        uv = (pc[front] @ self._K.T)[:, :2] / pc[front, 2:3]
        pred[idx[front]] = uv
        shift = np.median(uv - self._tracks.px[idx[front]], axis=0)
        other = np.ones(len(pred), dtype=bool)
        other[idx[front]] = False
        pred[other] += shift
        return pred

    def _track(self, img, ts) -> dict:
        tcfg = self.config.tracking
        self._tracks = self._tracks.select(~self.map.is_dead(self._tracks.track_id))
        pred_pose = self._predict(ts)
        mapped = self.map.is_point(self._tracks.track_id)
        backward = ~mapped if self.config.klt.backward_check == "candidates" else None
        r = track(self._prev_img, img, self._tracks.px, self.config.klt, self._predicted_px(pred_pose, mapped),
                  backward)
        self._tracks = self._tracks.moved(r.points_px, ts - self._prev_ts).select(r.ok)
        mapped = self.map.is_point(self._tracks.track_id)
        n_tracked = int(mapped.sum())
        if n_tracked < tcfg.min_map_points:
            return self._lose(img, ts, f"{n_tracked} map points tracked, need {tcfg.min_map_points}")
        ids = self._tracks.track_id[mapped]
        X = self.map.positions(ids)
        est = estimate_pose(X, self._geometric_px()[mapped], self._K, self.config.pnp, pred_pose)
        if est.status is not PoseStatus.OK or est.n_inliers < tcfg.min_map_points:
            return self._lose(img, ts, f"pose: {est.reason}")
        culled = self.map.record_visibility(ids, est.inliers, tcfg.cull_min_inlier_ratio, tcfg.cull_min_visible)
        if len(culled):
            self._culled.append(culled)
        keep = np.ones(len(self._tracks), dtype=bool)
        keep[np.flatnonzero(mapped)[~est.inliers]] = False  # PnP outliers stop being tracked
        self._tracks = self._tracks.select(keep & ~self.map.is_dead(self._tracks.track_id))
        pose = est.cam_from_world
        if self._index_due is not None:  # one piece of the keyframe's work in each frame after it
            self._index_keyframe()
        elif self._bands_due:
            self._bands_due -= 1
            band, self._next_band = self._next_band, (self._next_band + 1) % self.config.map_search.bands
            self._search_map(img, pose, band)
        gap_ok = ts - self._prev_ts <= tcfg.max_motion_gap_s
        self._velocity = pose @ invert_rigid(self._last_pose) if gap_ok else None
        self._last_pose = pose
        ref_pose = self.map.pose(self._kf_id)
        par = parallax_deg(X[est.inliers], camera_centre(ref_pose), camera_centre(pose))
        decision = decide_keyframe(est.n_inliers, self._n_at_kf, float(np.median(par)), ts - self._kf_ts,
                                   self._frame_index - self._kf_frame, self.config.keyframes)
        create = decision.create
        if create and decision.reason in (KeyframeReason.PARALLAX, KeyframeReason.INTERVAL) \
                and len(self._sent_keyframes) >= tcfg.max_keyframes_in_flight \
                and est.n_inliers >= 2 * tcfg.min_map_points:
            create = False  # the mapper is busy: wait for it (PTAM), unless tracking is about to fail
            self._n_deferred += 1
        requested = self._keyframe_requested and not create
        if create or self._keyframe_requested:
            self._keyframe_requested = False
            self._create_keyframe(img, ts, pose)
        self._record_pose(ts, self._last_pose)
        reason = decision.reason.value if create else "requested" if requested else est.reason
        return dict(pose=self._last_pose, n_tracked=n_tracked, n_inliers=est.n_inliers, keyframe=create or requested,
                    reason=reason)

    def _record_pose(self, ts: float, pose: np.ndarray) -> None:
        rel = pose @ invert_rigid(self.map.pose(self._kf_id))
        epoch = len(self._unit_scale) - 1
        self._traj.append((ts, self._kf_id, rel, epoch))
        self._recent.append((self._frame_index, self._kf_id, rel, epoch))

    def _pose_of_frame(self, frame_index: int) -> np.ndarray | None:
        """cam_from_world of a recent tracked frame in the current unit (None when not tracked or too old)."""
        if self._unplaced is not None and frame_index < self._unplaced.first_tracked_frame:
            placed = self._unplaced.place(frame_index, self._K, self.config.pnp, self.config.tracking.min_map_points)
            if placed is None:
                return None
            kf0 = self._unplaced.kf0
            return scale_translation(placed[1], self._unit_scale[-1] / self._unit_scale[0]) @ self.map.pose(kf0)
        for f, kf, rel, epoch in reversed(self._recent):
            if f == frame_index:
                return scale_translation(rel, self._unit_scale[-1] / self._unit_scale[epoch]) @ self.map.pose(kf)
            if f < frame_index:
                return None
        return None

    def _create_keyframe(self, img, ts, pose) -> None:
        ref = self._kf_id
        kf = self.map.add_keyframe(self._frame_index, ts, pose, img)
        mapped = self.map.is_point(self._tracks.track_id)
        # every track, candidates too: the points the mapper makes of them are what re-localises a tracker that the
        # mapper's lag left short of points (re-localisation takes the keyframe's tracks that are points by then)
        self.map.set_keyframe_points(kf, self._tracks.track_id, self._tracks.px)
        self._index_due = (kf, img, self._tracks.track_id[mapped].copy(), self._tracks.px[mapped].copy())
        self._add_candidates(img, pose)
        self.map.count_keyframe_observations(self._tracks.track_id)
        merged = np.concatenate(self._pending_merges) if self._pending_merges else np.zeros((0, 2), np.int64)
        late, self._late = self._late, None
        self._pending_merges = []
        self._bands_due = self.config.map_search.bands if self._search_map_points else 0
        self._kf_image = img
        reading, hunt = None, None
        if self._requested:
            reading = self._requested.pop()
            for older in self._requested:
                self._skip(older, f"a newer reading (frame {reading.frame_index}) took the keyframe")
            self._requested = []
            hunt = self._hunt_from_keyframe(reading, pose)
            if hunt is None and self._hunt_was_lost(reading):
                first, _, last = reading.measured_frames
                self.dff_records[reading.frame_index] = reading.rejected(
                    f"tracking was lost during the AF hunt (frames {first}-{last}): the focus may have measured "
                    "another view")
                reading = None
        rel = pose @ invert_rigid(self.map.pose(ref))
        self._send(kf, self._frame_index, ts, ref, rel, self._tracks.track_id, self._geometric_px(), dff=reading,
                   hunt_from_keyframe=hunt, merged=merged, late=late, image=self._keyframe_image(img))
        self._set_reference(kf, ts)
        self._last_pose = self.map.pose(kf)  # this frame is the keyframe (its pose may just have been optimised)

    def _hunt_from_keyframe(self, reading: DffReading, cam_from_world: np.ndarray) -> np.ndarray | None:
        if reading.measured_frames is None:
            return None
        # the keyframe's own frame (a hunt often ends at the lock frame) is not among the recorded frames yet
        poses = [cam_from_world if f == self._frame_index else self._pose_of_frame(f) for f in reading.measured_frames]
        if any(p is None for p in poses):
            return None
        return np.stack([p @ invert_rigid(cam_from_world) for p in poses])

    def _hunt_was_lost(self, reading: DffReading) -> bool:
        """Whether a frame of the reading's hunt, since this map began, has no tracked pose (frames before the
        map's first keyframe have none either, but the map did not exist then: such a reading stays, uncorrected)."""
        if reading.measured_frames is None or not self.map.keyframe_ids:
            return False
        start = self.map.keyframe_time(self.map.keyframe_ids[0])[0]
        return any(f >= start and f != self._frame_index and self._pose_of_frame(f) is None
                   for f in reading.measured_frames)

    def _set_reference(self, keyframe_id: int, ts: float) -> None:
        self._kf_id, self._kf_frame, self._kf_ts = keyframe_id, self._frame_index, ts
        self._kf_track_ids = self._tracks.track_id.copy()
        self._n_at_kf = int(np.sum(self.map.is_point(self._kf_track_ids)))

    def _recount_reference(self) -> None:
        """The reference keyframe's tracked map points, counted again once the mapper's new points have arrived: a
        worker returns the points it triangulated from the keyframe's candidates a few frames after it, and counted
        at the keyframe only, the keyframe policy's tracked ratio would be measured against too few points."""
        if self._kf_track_ids is not None:
            self._n_at_kf = max(self._n_at_kf, int(np.sum(self.map.is_point(self._kf_track_ids))))

    def _send(self, kf: int, frame_index: int, ts: float, ref: int, cam_from_reference: np.ndarray,
              track_ids: np.ndarray, points_px: np.ndarray, new_points=None, dff: DffReading | None = None,
              hunt_from_keyframe: np.ndarray | None = None, merged: np.ndarray | None = None,
              late: tuple[int, np.ndarray, np.ndarray] | None = None, image: KeyframeImage | None = None) -> None:
        culled = np.concatenate(self._culled) if self._culled else np.zeros(0, np.int64)
        self._culled = []
        msg = KeyframeMessage(self.map.generation, kf, frame_index, ts, ref, np.asarray(cam_from_reference).copy(),
                              self._version, np.asarray(track_ids, np.int64).copy(),
                              np.asarray(points_px, np.float64).copy(), new_points, culled, dff, hunt_from_keyframe,
                              np.zeros((0, 2), np.int64) if merged is None else np.asarray(merged, np.int64), late,
                              image)
        self._sent_keyframes.append(kf)
        self._n_sent += 1
        self._mapping.submit(msg)
        self._apply_updates(self._mapping.poll())

    def _geometric_px(self, px: np.ndarray | None = None, velocity_px_s: np.ndarray | None = None) -> np.ndarray:
        """The pixels (default: the tracks') where the camera would have seen them at the time of the image's centre
        row (``TrackerConfig.rolling_shutter_readout_s``; unchanged for a global shutter): row v is exposed
        (v - cy) / height x readout later than the centre row, and the point moved by its image velocity meanwhile."""
        px = self._tracks.px if px is None else px
        readout = float(self.config.rolling_shutter_readout_s)
        if readout == 0.0 or len(px) == 0:
            return px
        v = self._tracks.velocity_px_s if velocity_px_s is None else velocity_px_s
        dt_row = (px[:, 1:2] - self.camera.cy_px) / self.camera.height_px * readout
        return px - v * dt_row

    def _keyframe_image(self, img) -> KeyframeImage | None:
        """The keyframe's image for the mapper's re-find (``tracker.refind``), with its readout and the tracks' median
        velocity (which relate its raw pixels to the geometric ones of the message); None when the mapper does not
        re-find."""
        if not self._send_images:
            return None
        return KeyframeImage(np.array(img, np.uint8, copy=True), float(self.config.rolling_shutter_readout_s),
                             self._median_velocity())

    def _median_velocity(self) -> np.ndarray:
        """The tracks' median image velocity (px/s): a new track's until its first KLT step measures its own."""
        moving = self._tracks.steps > 0
        return np.median(self._tracks.velocity_px_s[moving], axis=0) if moving.any() else np.zeros(2)

    def _add_candidates(self, img, pose: np.ndarray | None = None) -> None:
        """New corners of a keyframe become candidate tracks; with ``pose``, none starts where a map point the
        last search did not find projects (``MapSearchConfig.reserve_unfound``)."""
        existing = self._tracks.px
        if pose is not None and len(self._reserved_ids):
            ids = self._reserved_ids[self.map.is_point(self._reserved_ids)]
            ids = ids[~np.isin(ids, self._tracks.track_id)]
            _, uv = in_image(pose, self.map.positions(ids), self._K, self.camera.size, 0.0)
            existing = np.vstack([existing, uv])
        self._reserved_ids = np.zeros(0, np.int64)
        new = detect_features(img, self.config.features, existing_px=existing)
        self._tracks = self._tracks.concat(Tracks.new(new, self.map.new_ids(len(new)), self._median_velocity()))

    def _index_keyframe(self) -> None:
        """The last keyframe into the keyframe index (its ORB descriptors at every octave, ~4 ms), in the frame
        after it (or on losing the track, before re-localising; the map search's bands follow in the frames after
        that): the keyframe's own frame detects corners and sends the keyframe, and its latency is the highest."""
        if self._index_due is not None:
            kf, img, ids, px = self._index_due
            self._index_due = None
            self._index.add(kf, img, ids, px)

    def _search_map(self, img, pose: np.ndarray, band: int) -> None:
        """The map's untracked points projecting into vertical image band ``band`` (of
        ``MapSearchConfig.bands``) searched for among this frame's tracks and search corners (module
        ``tracker.map_search``; run in the tracked frames after a keyframe, one band in each, so that no frame pays
        for the whole search, nor the keyframe's own, which detects corners and sends the keyframe): the points
        found become tracks (their observations go with the next keyframe), duplicates are merged (told to the
        mapper with the next keyframe), points too often not found are culled, and the visible points not found
        are kept for the next keyframe's corner detection (``reserve_unfound``)."""
        cfg = self.config.map_search
        point_ids, X = self.map.points_array()
        inside, uv = in_image(pose, X, self._K, self.camera.size, cfg.border_px)  # cheap: every point
        in_band = image_band(uv, band, cfg.bands, self.camera.size[0])
        inside[np.flatnonzero(inside)[~in_band]] = False
        uv = uv[in_band]
        untracked = ~np.isin(point_ids[inside], self._tracks.track_id)
        point_ids, X, uv = point_ids[inside][untracked], X[inside][untracked], uv[untracked]
        point_desc, desc_kf = self._index.point_descriptors(point_ids)
        desc_pose = self.map.poses(desc_kf)
        visible = np.flatnonzero(seen_alike(pose, X, desc_pose, cfg))
        n_band = -(-int(cfg.max_points) // int(cfg.bands))
        visible = visible[spread(uv[visible], n_band, self.camera.size)]  # ids ascend: oldest first
        uv = uv[visible]
        if len(uv) == 0:
            return
        if cfg.matcher is SearchMatcher.PATCH:
            r, c, dense = self._match_patches(img, pose, point_ids[visible], X[visible], desc_pose[visible], uv)
        else:
            dense = search_corners(img, self._tracks.px, uv, cfg)
            shift = octave_shift(pose, X[visible], desc_pose[visible], self._index.point_levels, ORB_SCALE)
            r, c = match_at_octaves(uv, point_desc[visible], shift, np.vstack([self._tracks.px, dense]),
                                    lambda p, o: self._index.describe(img, p, o), cfg.radius_px, cfg.max_hamming)
        same_point = self._same_point(pose, X[visible]) if cfg.merge_duplicates else (lambda col, row: False)
        found = classify_matches(point_ids[visible], uv, r, c, self._tracks.track_id,
                                 self.map.is_point(self._tracks.track_id), self._tracks.px, cfg.merge_radius_px,
                                 same_point)
        found_px = dense[found.search_rows]
        if cfg.matcher is SearchMatcher.ORB:
            found_px = refine_corners(img, found_px)  # the patch search's pixels are sub-pixel already
        self._tracks = replace(self._tracks, track_id=found.track_ids).concat(
            Tracks.new(found_px, found.search_ids, self._median_velocity()))
        self._trace_to_keyframe(img, found.search_ids, found_px)
        self.map.kill(found.merged[:, 0])
        if len(found.merged):
            self._pending_merges.append(found.merged)
        hit = np.zeros(len(uv), dtype=bool)
        hit[r] = True
        culled = self.map.record_search(point_ids[visible], hit, cfg.cull_after_searches, cfg.cull_min_found_ratio)
        if len(culled):
            self._culled.append(culled)
        if cfg.reserve_unfound:
            self._reserved_ids = np.concatenate([self._reserved_ids, point_ids[visible][~hit]])
        self._n_found += found.n_found
        self._n_merged += len(found.merged)

    def _match_patches(self, img, pose: np.ndarray, point_ids: np.ndarray, X: np.ndarray, desc_pose: np.ndarray,
                       uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The patch matcher (``SearchMatcher.PATCH``): each point's keyframe patch warped into this frame and
        looked for at every pixel around its projection ``uv`` (``tracker.patch_search``). A find within
        ``search_min_distance_px`` of a live track is that track: a candidate's (it was the point, made again), or
        a map point's, where the find is dropped (two tracks would follow one corner); elsewhere it is a new feature.
        Returns (rows into the points, their feature columns as ``classify_matches`` takes them: the live tracks,
        then the new features), the new features' pixels)."""
        cfg = self.config.map_search
        predicted, ok = warp_patches(self._index.point_patches(point_ids), affine_warps(pose, desc_pose, X, self._K),
                                     int(cfg.patch_px))
        rows = np.flatnonzero(ok)
        hit, px = search_patches(img, predicted[rows], uv[rows], cfg.radius_px, cfg.min_ncc, cfg.min_margin,
                                 cfg.min_contrast)
        rows = rows[hit]
        n_tracks = len(self._tracks)
        cols = np.full(len(rows), -1, np.int64)
        gap = np.full(len(rows), np.inf)
        for k, t in zip(*pairs_within(px, self._tracks.px, cfg.search_min_distance_px)):
            d = float(np.linalg.norm(px[k] - self._tracks.px[t]))
            if d < gap[k]:
                cols[k], gap[k] = t, d
        near = cols >= 0
        keep = ~near | ~self.map.is_point(self._tracks.track_id[np.maximum(cols, 0)])
        new = keep & ~near
        cols[new] = n_tracks + np.arange(int(new.sum()))
        r, c = one_to_one(rows[keep].tolist(), cols[keep].tolist())  # a candidate claimed twice goes to neither
        return r, c, px[new]

    def _same_point(self, pose: np.ndarray, points_world: np.ndarray):
        """(track col, point row) -> whether the tracked map point and the searched point ``points_world[row]`` are
        within ``max_merge_distance_ratio`` of its depth of each other in 3D (a candidate track never is)."""
        track_X = self.map.positions(self._tracks.track_id)  # NaN: a candidate
        centre, ratio = camera_centre(pose), float(self.config.map_search.max_merge_distance_ratio)

        def same_point(col: int, row: int) -> bool:
            gap = np.linalg.norm(track_X[col] - points_world[row])
            return bool(gap <= ratio * np.linalg.norm(points_world[row] - centre))

        return same_point

    def _trace_to_keyframe(self, img, ids: np.ndarray, px: np.ndarray) -> None:
        """The points the search found in this frame, traced back by KLT into the keyframe just made (two to
        ``MapSearchConfig.bands`` + 1 frames earlier): observations of that keyframe, sent late with the next one
        (the mapper adds them to the keyframe it already has). A found point that disagrees with the current map by
        more than the PnP's tolerance is an outlier of the next frames' poses and would not reach the next keyframe
        by itself: this observation is where its correction of the map comes from."""
        if self._kf_image is None or len(ids) == 0:
            return
        # on the box around the points only (LK's pyramids cost as much as the images are large), wide enough for
        # the coarsest level's window and the few frames' motion since the keyframe
        klt = self.config.klt
        h, w = img.shape[:2]
        reach = (int(klt.window_px) // 2 + 1) * 2 ** int(klt.max_level) + 16
        x0, y0, x1, y1 = box_around(px, reach, (w, h))
        r = track(img[y0:y1, x0:x1], self._kf_image[y0:y1, x0:x1], px - (x0, y0), klt)
        ids, px = np.asarray(ids, np.int64)[r.ok], r.points_px[r.ok] + (x0, y0)
        px = self._geometric_px(px, np.broadcast_to(self._median_velocity(), px.shape))  # as the keyframe's own
        self.map.count_keyframe_observations(ids)
        if self._late is not None and self._late[0] == self._kf_id:  # an earlier band's, of the same keyframe
            ids, px = np.concatenate([self._late[1], ids]), np.vstack([self._late[2], px])
        self._late = (self._kf_id, ids, px)

    def _skip(self, reading: DffReading, reason: str) -> None:
        self.dff_records[reading.frame_index] = skipped(reading, reason)

    # ---- lost / re-localisation -----------------------------------------------------------------------------
    def _lose(self, img, ts, reason: str) -> dict:
        logger.info("frame %d lost: %s", self._frame_index, reason)
        self._state = TrackerState.LOST
        self._lost_frames = 0
        following, self._tracks = self._tracks, Tracks.empty()
        self._velocity = None
        for reading in self._requested:
            self._skip(reading, f"tracking was lost at frame {self._frame_index} before the reading's keyframe")
        self._requested, self._keyframe_requested = [], False
        self._bands_due, self._reserved_ids, self._late = 0, np.zeros(0, np.int64), None
        self._index_keyframe()
        out = self._relocalise(img, ts)
        if out.get("pose") is None:
            if self.config.tracking.follow_tracks_when_lost:
                self._following = following  # (in this frame already)
            return dict(out, reason=reason)
        return out

    def _relocalise(self, img, ts) -> dict:
        """From the tracks followed since the loss first (``_resume_following``), then against the recent keyframes
        (KLT from their images: precise near them), then against every keyframe of the map (the index's closest
        thumbnails, ORB matches, PnP RANSAC)."""
        tcfg = self.config.tracking
        resumed = self._resume_following(img, ts)
        if resumed is not None:
            return resumed
        for kf in self.map.recent_keyframes():
            alive = self.map.is_point(kf.point_ids)
            ids, obs = kf.point_ids[alive], kf.points_px[alive]
            if len(ids) < tcfg.min_map_points:
                continue
            r = track(kf.image, img, obs, self.config.klt)
            if r.ok.sum() < tcfg.min_map_points:
                continue
            kf_pose = self.map.pose(kf.keyframe_id)
            est = self._relocalisation_pose(ids[r.ok], r.points_px[r.ok], kf_pose, self.config.pnp)
            if est is not None:
                return self._relocalised(ts, kf.keyframe_id, ids[r.ok], r.points_px[r.ok], est, "a recent keyframe")
        if len(self._index):
            found = self._relocalise_by_index(img)
            if found is not None:
                kf_id, ids, px, est = found
                return self._relocalised(ts, kf_id, ids, px, est, "the keyframe index")
        self._lost_frames += 1
        if 0 < tcfg.reinitialise_after_lost_frames <= self._lost_frames:
            logger.warning("lost for %d frames: setting the map aside and re-initialising", self._lost_frames)
            self._earlier.append(EarlierMap(self.map.generation, self._frame_index - self._lost_frames + 1,
                                            *self.trajectory(), self.map.points_array()[1],
                                            len(self.map.keyframe_ids), self.is_metric))
            self.map = TrackerMap(self.map.generation + 1, *self.map.next_ids, keep_images=tcfg.relocalisation_keyframes)
            self._traj, self._unit_scale, self._kf_id, self._kf_track_ids = [], [1.0], -1, None
            self._recent.clear()
            self._following = Tracks.empty()
            self._unplaced = None
            self._index = self._new_index()
            self._pending_merges = []
            self._sent_keyframes.clear()
            self.is_metric = False
            self._state = TrackerState.WAITING
            return dict(self._wait(img, ts), reason="re-initialising after being lost")
        return dict(reason=f"lost for {self._lost_frames} frames; re-localisation failed")

    def _resume_following(self, img, ts) -> dict | None:
        """The tracks at the loss, followed on from the previous frame by KLT: a tracker lost for lack of map points
        (a mapper that fell behind a fast motion sends the points of the keyframes' candidate tracks late) resumes
        from them as soon as enough of them are points and PnP places the frame; the candidates stay tracks. None
        while that is not so (the following stops once fewer than ``min_map_points`` tracks are left)."""
        following = self._following
        if len(following) == 0 or self._prev_img is None:
            return None
        min_points = self.config.tracking.min_map_points
        following = following.select(~self.map.is_dead(following.track_id))
        r = track(self._prev_img, img, following.px, self.config.klt)
        following = following.moved(r.points_px, ts - self._prev_ts).select(r.ok)
        self._following = following if len(following) >= min_points else Tracks.empty()
        mapped = self.map.is_point(following.track_id)
        if int(mapped.sum()) < min_points:
            return None
        ids = following.track_id[mapped]
        px = self._geometric_px(following.px[mapped], following.velocity_px_s[mapped])
        est = estimate_pose(self.map.positions(ids), px, self._K, self.config.pnp, self._last_pose)
        if est.status is not PoseStatus.OK or est.n_inliers < min_points:
            return None
        keep = np.ones(len(following), dtype=bool)
        keep[np.flatnonzero(mapped)[~est.inliers]] = False
        self._tracks, self._following = following.select(keep), Tracks.empty()
        self._last_pose, self._velocity = est.cam_from_world, None
        self._kf_track_ids, self._n_at_kf = self._tracks.track_id.copy(), est.n_inliers
        self._record_pose(ts, self._last_pose)
        self._state = TrackerState.TRACKING
        logger.info("frame %d re-localised by the tracks followed since the loss", self._frame_index)
        return dict(pose=self._last_pose, n_tracked=len(ids), n_inliers=est.n_inliers,
                    reason=f"re-localised by the tracks followed for {self._lost_frames + 1} lost frame(s)")

    def _relocalise_by_index(self, img):
        """(keyframe id, point ids, pixels, pose) from the keyframe index, or None: the matches of the keyframes
        whose thumbnails are closest to the frame, pooled, give a first PnP pose (RANSAC, ``pnp.min_inliers``);
        the points of those keyframes projected with it are then searched for around their projections, and the
        pose of the matches found must keep ``min_map_points`` inliers."""
        index = self._index
        frame = index.frame_features(img, detect_features(img, self.config.features))
        candidates = index.candidates(img)
        pooled = [index.match(k, frame) for k in candidates]
        ids = np.concatenate([p[0] for p in pooled])
        px = np.concatenate([p[1] for p in pooled])
        ids, first = np.unique(ids, return_index=True)
        px = px[first]
        alive = self.map.is_point(ids)
        ids, px = ids[alive], px[alive]
        pnp = replace(self.config.pnp, ransac_iterations=max(300, self.config.pnp.ransac_iterations))
        if len(ids) < pnp.min_points:
            return None
        first_est = estimate_pose(self.map.positions(ids), px, self._K, pnp, self.map.pose(candidates[0]))
        if first_est.status is not PoseStatus.OK:
            return None
        obs_ids, desc = index.observations(candidates)
        alive = self.map.is_point(obs_ids)
        obs_ids, desc = obs_ids[alive], desc[alive]
        pc = transform_points(first_est.cam_from_world, self.map.positions(obs_ids))
        front = pc[:, 2] > 1e-9
        projected = self.camera.project(pc[front])
        ids, px = index.match_projected(obs_ids[front], desc[front], projected, frame)
        est = self._relocalisation_pose(ids, px, first_est.cam_from_world, pnp)
        if est is None:
            return None
        return candidates[0], ids, px, est

    def _relocalisation_pose(self, ids: np.ndarray, px: np.ndarray, seed_cam_from_world: np.ndarray, pnp: PnpConfig):
        """The PnP pose of the frame from matches with map points (seeded by a keyframe's or a first estimate's
        pose), or None when it keeps fewer than ``min_map_points`` inliers."""
        min_points = self.config.tracking.min_map_points
        if len(ids) < min_points:
            return None
        est = estimate_pose(self.map.positions(ids), px, self._K, pnp, seed_cam_from_world)
        return est if est.status is PoseStatus.OK and est.n_inliers >= min_points else None

    def _relocalised(self, ts: float, kf_id: int, ids: np.ndarray, px: np.ndarray, est, how: str) -> dict:
        self._tracks, self._following = Tracks.new(px[est.inliers], ids[est.inliers]), Tracks.empty()
        self._last_pose, self._velocity = est.cam_from_world, None
        self._kf_id, self._kf_frame, self._kf_ts = kf_id, self._frame_index, ts
        self._kf_track_ids, self._n_at_kf = self._tracks.track_id.copy(), est.n_inliers
        self._record_pose(ts, self._last_pose)
        self._state = TrackerState.TRACKING
        logger.info("frame %d re-localised against keyframe %d (%s)", self._frame_index, kf_id, how)
        return dict(pose=self._last_pose, n_tracked=len(ids), n_inliers=est.n_inliers,
                    reason=f"re-localised against keyframe {kf_id} ({how})")
