"""A PTAM-style monocular tracker: two-view initialisation, KLT tracking, PnP, keyframes, triangulation.

State machine: WAITING (no reference frame) -> INITIALISING (tracking from a reference frame until the two-view
initialisation accepts) -> TRACKING <-> LOST (re-localisation against recent keyframes; after
``TrackingConfig.reinitialise_after_lost_frames`` failed frames the map is dropped and initialisation restarts).

Images must be undistorted (H, W) uint8 grey frames of the camera's size; poses are (4, 4) cam_from_world in map
units (median depth 1 at initialisation). Bad frames (blank, wrong size, non-increasing timestamp) are skipped with
a ``FrameStatus`` and never change the tracker's state.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from tracker.features import FeatureConfig, detect_features
from tracker.interfaces import KeyframeData, Mapper, MapPointData, NullMapper
from tracker.keyframes import KeyframeConfig, decide_keyframe
from tracker.klt import KltConfig, track
from tracker.map import Map
from tracker.pnp import PnpConfig, PoseStatus, estimate_pose
from tracker.triangulation import TriangulationConfig, camera_centre, parallax_deg, triangulate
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
    """State-machine thresholds."""

    min_map_points: int = 30  # tracked map-point inliers below which the frame is LOST
    max_init_frames: int = 30  # the initialisation reference is replaced after this many frames
    relocalisation_keyframes: int = 5
    reinitialise_after_lost_frames: int = 60  # 0 never re-initialises
    min_image_std: float = 2.0  # grey-level standard deviation below which a frame is BLANK
    max_motion_gap_s: float = 0.2  # the constant-velocity model is not trusted across longer gaps
    cull_min_inlier_ratio: float = 0.6
    cull_min_visible: int = 4


@dataclass(frozen=True)
class TrackerConfig:
    features: FeatureConfig = FeatureConfig()
    klt: KltConfig = KltConfig()
    two_view: TwoViewConfig = TwoViewConfig()
    triangulation: TriangulationConfig = TriangulationConfig()
    pnp: PnpConfig = PnpConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    tracking: TrackingConfig = TrackingConfig()


@dataclass(frozen=True)
class FrameResult:
    """What happened to one frame. cam_from_world (4, 4) is None unless the frame was tracked."""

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


class Tracker:
    """Monocular tracker. ``process`` one undistorted grey frame at a time; ``map`` and ``trajectory()`` expose
    the result. Keyframes (with their new points) go to ``mapper``, whose optimised state is adopted."""

    def __init__(self, camera: PinholeCamera, config: TrackerConfig = TrackerConfig(),
                 mapper: Mapper | None = None) -> None:
        if camera.has_distortion:
            raise InvalidInputError("Tracker needs undistorted frames: undistort them (cv2.undistort) and pass "
                                    "camera.without_distortion()")
        self.camera, self.config = camera, config
        self.mapper: Mapper = mapper if mapper is not None else NullMapper()
        self._K = camera.K
        self.map = Map()
        self._state = TrackerState.WAITING
        self._frame_index = -1
        self._last_input_ts: float | None = None
        self._prev_pyr: list | None = None
        self._prev_ts = 0.0
        self._tracks = Tracks.empty()
        self._trajectory: list[tuple[float, int, np.ndarray]] = []  # (t, keyframe_id, cam_from_keyframe)
        self._last_pose = np.eye(4)
        self._velocity: np.ndarray | None = None  # cam_now_from_cam_previous
        self._kf_id, self._kf_frame, self._kf_ts, self._n_at_kf = -1, 0, 0.0, 0
        self._ref: tuple | None = None  # (frame_index, t, image, reference pixels (N, 2))
        self._lost_frames = 0
        self._keyframe_requested = False

    def request_keyframe(self) -> None:
        """Make the next successfully tracked frame a keyframe (e.g. the frame of an autofocus lock, so that its
        DFF observation refers to a pose in the map)."""
        self._keyframe_requested = True

    @property
    def state(self) -> TrackerState:
        return self._state

    # ---- public -----------------------------------------------------------------------------------------------
    def process(self, image_grey: np.ndarray, timestamp_s: float) -> FrameResult:
        """Track one frame: image_grey (H, W) uint8 undistorted, timestamp_s strictly increasing."""
        t0 = time.perf_counter()
        self._frame_index += 1
        img, status, reason = self._check_input(image_grey, timestamp_s)
        if status is not FrameStatus.OK:
            logger.info("frame %d skipped: %s", self._frame_index, reason)
            return self._result(float(timestamp_s) if np.isfinite(timestamp_s) else float("nan"), t0,
                                frame_status=status, reason=reason)
        ts = float(timestamp_s)
        pyr = img  # the previous frame, which KLT tracks from
        handler = {TrackerState.WAITING: self._wait, TrackerState.INITIALISING: self._initialise,
                   TrackerState.TRACKING: self._track, TrackerState.LOST: self._relocalise}[self._state]
        out = handler(img, pyr, ts)
        self._prev_pyr, self._prev_ts = pyr, ts
        return self._result(ts, t0, **out)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Tracked frames of the current map: timestamps_s (N,), cam_from_world (N, 4, 4) (keyframe-relative poses
        composed with the keyframes' current, possibly optimised, poses)."""
        if not self._trajectory:
            return np.zeros(0), np.zeros((0, 4, 4))
        ts = np.array([t for t, _, _ in self._trajectory])
        poses = np.stack([rel @ self.map.keyframes[k].cam_from_world for _, k, rel in self._trajectory])
        return ts, poses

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
        if float(image.std()) < self.config.tracking.min_image_std:
            return None, FrameStatus.BLANK_FRAME, f"image contrast (std {float(image.std()):.2f}) too low"
        return np.ascontiguousarray(image), FrameStatus.OK, ""

    def _result(self, ts, t0, frame_status=FrameStatus.OK, reason="", pose=None, n_tracked=0, n_inliers=0,
                keyframe=False, init_status=None, init_model=None) -> FrameResult:
        return FrameResult(self._frame_index, ts, self._state, frame_status, reason,
                           None if pose is None else pose.copy(), int(n_tracked), int(n_inliers), bool(keyframe),
                           init_status, (time.perf_counter() - t0) * 1e3, init_model)

    # ---- initialisation -----------------------------------------------------------------------------------------
    def _wait(self, img, pyr, ts) -> dict:
        pts = detect_features(img, self.config.features)
        if len(pts) < self.config.two_view.min_tracks:
            self._state = TrackerState.WAITING
            return dict(reason=f"{len(pts)} features, need {self.config.two_view.min_tracks} to start")
        self._ref = (self._frame_index, ts, img, pts)
        self._tracks = Tracks.new(pts, origin_keyframe=-1)
        self._state = TrackerState.INITIALISING
        return dict(reason="reference frame set", n_tracked=len(pts))

    def _initialise(self, img, pyr, ts) -> dict:
        r = track(self._prev_pyr, pyr, self._tracks.px, self.config.klt)
        self._tracks = self._tracks.moved(r.points_px).select(r.ok)
        ref_px = self._tracks.origin_px
        cfg = self.config.two_view
        if len(ref_px) < cfg.min_tracks:
            out = self._wait(img, pyr, ts)
            return dict(out, init_status=InitStatus.TOO_FEW_TRACKS, reason="tracks lost; new reference frame")
        res = initialise_two_view(ref_px, self._tracks.px, self._K, cfg, seed=self._frame_index)
        if res.status is not InitStatus.OK:
            if self._frame_index - self._ref[0] >= self.config.tracking.max_init_frames:
                self._wait(img, pyr, ts)
            return dict(init_status=res.status, reason=res.reason, n_tracked=len(ref_px))
        ref_index, ref_ts, ref_img, _ = self._ref
        keep = self.config.tracking.relocalisation_keyframes
        kf0 = self.map.add_keyframe(ref_index, ref_ts, np.eye(4), ref_img, keep)
        kf1 = self.map.add_keyframe(self._frame_index, ts, res.cam2_from_cam1, img, keep)
        good = np.flatnonzero(res.good)
        pids = [self.map.add_point(res.points_world[i], {kf0.keyframe_id: tuple(ref_px[i]),
                                                         kf1.keyframe_id: tuple(self._tracks.px[i])},
                                   kf0.keyframe_id).point_id for i in good]
        self._tracks = self._tracks.select(res.good).with_points(np.array(pids, dtype=int))
        self._trajectory = [(ref_ts, kf0.keyframe_id, np.eye(4)), (ts, kf1.keyframe_id, np.eye(4))]
        self._send_keyframe(kf0.keyframe_id, [self.map.points[p] for p in pids])
        self._add_candidates(img, kf1.keyframe_id)
        self._send_keyframe(kf1.keyframe_id, [])
        self._velocity = None
        self._state = TrackerState.TRACKING
        logger.info("initialised at frame %d: %s", self._frame_index, res.reason)
        return dict(init_status=InitStatus.OK, init_model=res.model, reason=res.reason, pose=self._last_pose,
                    n_tracked=len(pids),
                    n_inliers=len(pids), keyframe=True)

    # ---- tracking -----------------------------------------------------------------------------------------------
    def _predict(self, ts) -> np.ndarray:
        if self._velocity is None or ts - self._prev_ts > self.config.tracking.max_motion_gap_s:
            return self._last_pose.copy()
        return self._velocity @ self._last_pose

    def _predicted_px(self, pose: np.ndarray) -> np.ndarray | None:
        """Where the motion model expects each track; None without a velocity (KLT then starts at the old px)."""
        if self._velocity is None or len(self._tracks) == 0:
            return None
        pred = self._tracks.px.copy()
        mapped = np.flatnonzero(self._tracks.point_id >= 0)
        X = self.map.positions(self._tracks.point_id[mapped])
        pc = X @ pose[:3, :3].T + pose[:3, 3]
        front = pc[:, 2] > 1e-6
        if front.sum() < 3:
            return None
        uv = (pc[front] @ self._K.T)[:, :2] / pc[front, 2:3]
        pred[mapped[front]] = uv
        shift = np.median(uv - self._tracks.px[mapped[front]], axis=0)
        other = np.setdiff1d(np.arange(len(pred)), mapped[front])
        pred[other] += shift
        return pred

    def _track(self, img, pyr, ts) -> dict:
        tcfg = self.config.tracking
        self._tracks = self._tracks.select(self._tracks.alive(self.map))
        pred_pose = self._predict(ts)
        r = track(self._prev_pyr, pyr, self._tracks.px, self.config.klt, self._predicted_px(pred_pose))
        self._tracks = self._tracks.moved(r.points_px).select(r.ok)
        mapped = self._tracks.point_id >= 0
        n_tracked = int(mapped.sum())
        if n_tracked < tcfg.min_map_points:
            return self._lose(img, pyr, ts, f"{n_tracked} map points tracked, need {tcfg.min_map_points}")
        pids = self._tracks.point_id[mapped]
        X = self.map.positions(pids)
        est = estimate_pose(X, self._tracks.px[mapped], self._K, self.config.pnp, pred_pose)
        if est.status is not PoseStatus.OK or est.n_inliers < tcfg.min_map_points:
            return self._lose(img, pyr, ts, f"pose: {est.reason}")
        for pid, inl in zip(pids, est.inliers):
            p = self.map.points[int(pid)]
            p.n_visible += 1
            p.n_inlier += int(inl)
        keep = np.ones(len(self._tracks), dtype=bool)
        keep[np.flatnonzero(mapped)[~est.inliers]] = False
        self._tracks = self._tracks.select(keep)
        pose = est.cam_from_world
        gap_ok = ts - self._prev_ts <= tcfg.max_motion_gap_s
        self._velocity = pose @ np.linalg.inv(self._last_pose) if gap_ok else None
        self._last_pose = pose
        kf = self.map.keyframes[self._kf_id]
        par = parallax_deg(X[est.inliers], camera_centre(kf.cam_from_world), camera_centre(pose))
        decision = decide_keyframe(est.n_inliers, self._n_at_kf, float(np.median(par)), ts - self._kf_ts,
                                   self._frame_index - self._kf_frame, self.config.keyframes)
        create = decision.create or self._keyframe_requested
        if create:
            self._keyframe_requested = False
            self._create_keyframe(img, ts, pose)
        self._trajectory.append((ts, self._kf_id, self._last_pose @ np.linalg.inv(
            self.map.keyframes[self._kf_id].cam_from_world)))
        self.map.cull_points(tcfg.cull_min_inlier_ratio, tcfg.cull_min_visible)
        return dict(pose=self._last_pose, n_tracked=n_tracked, n_inliers=est.n_inliers, keyframe=create,
                    reason=decision.reason.value if decision.create else "requested" if create else est.reason)

    def _create_keyframe(self, img, ts, pose) -> None:
        kf = self.map.add_keyframe(self._frame_index, ts, pose, img, self.config.tracking.relocalisation_keyframes)
        tr = self._tracks
        for pid, xy in zip(tr.point_id[tr.point_id >= 0], tr.px[tr.point_id >= 0]):
            self.map.add_observation(kf.keyframe_id, int(pid), tuple(xy))
        new_pids = tr.point_id.copy()
        drop = np.zeros(len(tr), dtype=bool)
        cand = tr.point_id < 0
        for origin in np.unique(tr.origin_keyframe[cand]):
            sel = np.flatnonzero(cand & (tr.origin_keyframe == origin))
            if origin not in self.map.keyframes:
                drop[sel] = True
                continue
            tri = triangulate(self._K, self.map.keyframes[origin].cam_from_world, pose, tr.origin_px[sel],
                              tr.px[sel], self.config.triangulation)
            enough = tri.parallax_deg >= self.config.triangulation.min_parallax_deg
            drop[sel[enough & ~tri.good]] = True  # enough baseline yet inconsistent: a bad track
            for j in np.flatnonzero(tri.good):
                i = sel[j]
                p = self.map.add_point(tri.points_world[j], {int(origin): tuple(tr.origin_px[i]),
                                                             kf.keyframe_id: tuple(tr.px[i])}, kf.keyframe_id)
                new_pids[i] = p.point_id
        created = [self.map.points[int(p)] for p in new_pids[(new_pids >= 0) & (tr.point_id < 0)]]
        self._tracks = tr.with_points(new_pids).select(~drop)
        self._kf_id, self._kf_frame, self._kf_ts = kf.keyframe_id, self._frame_index, ts
        self._add_candidates(img, kf.keyframe_id)
        self._send_keyframe(kf.keyframe_id, created)

    def _add_candidates(self, img, keyframe_id: int) -> None:
        new = detect_features(img, self.config.features, existing_px=self._tracks.px)
        self._tracks = self._tracks.concat(Tracks.new(new, origin_keyframe=keyframe_id))

    def _send_keyframe(self, keyframe_id: int, new_points: list) -> None:
        kf = self.map.keyframes[keyframe_id]
        data = KeyframeData(kf.keyframe_id, kf.frame_index, kf.timestamp_s, kf.cam_from_world.copy(),
                            dict(kf.observations))
        points = [MapPointData(p.point_id, p.position_world.copy(),
                               {k: xy for k, xy in p.observations.items() if k != keyframe_id}) for p in new_points]
        state = self.mapper.add_keyframe(data, points)
        scale = self.map.adopt(state)
        if scale != 1.0:
            # the map changed unit (map units -> metres): keyframe-relative translations follow
            logger.info("map rescaled by %.4g at keyframe %d", scale, keyframe_id)
            self._trajectory = [(t, k, _scale_translation(rel, scale)) for t, k, rel in self._trajectory]
            self._velocity = None
        self._kf_id, self._kf_frame, self._kf_ts = kf.keyframe_id, kf.frame_index, kf.timestamp_s
        self._last_pose = self.map.keyframes[keyframe_id].cam_from_world.copy()
        self._n_at_kf = int(np.sum(self._tracks.point_id >= 0))

    # ---- lost / re-localisation -----------------------------------------------------------------------------
    def _lose(self, img, pyr, ts, reason: str) -> dict:
        logger.info("frame %d lost: %s", self._frame_index, reason)
        self._state = TrackerState.LOST
        self._lost_frames = 0
        self._tracks = Tracks.empty()
        self._velocity = None
        out = self._relocalise(img, pyr, ts)
        return out if out.get("pose") is not None else dict(out, reason=reason)

    def _relocalise(self, img, pyr, ts) -> dict:
        tcfg = self.config.tracking
        for kf in reversed(self.map.recent_keyframes(tcfg.relocalisation_keyframes)):
            if kf.image is None:
                continue
            pids = np.array([p for p in kf.observations if p in self.map.points], dtype=int)
            if len(pids) < tcfg.min_map_points:
                continue
            obs = np.array([kf.observations[int(p)] for p in pids])
            r = track(kf.image, img, obs, self.config.klt)
            if r.ok.sum() < tcfg.min_map_points:
                continue
            est = estimate_pose(self.map.positions(pids[r.ok]), r.points_px[r.ok], self._K, self.config.pnp,
                                kf.cam_from_world)
            if est.status is not PoseStatus.OK or est.n_inliers < tcfg.min_map_points:
                continue
            self._tracks = Tracks.new(r.points_px[r.ok][est.inliers], -1).with_points(pids[r.ok][est.inliers])
            self._last_pose, self._velocity = est.cam_from_world, None
            self._kf_id, self._kf_frame, self._kf_ts = kf.keyframe_id, self._frame_index, ts
            self._n_at_kf = est.n_inliers
            self._trajectory.append((ts, kf.keyframe_id, self._last_pose @ np.linalg.inv(kf.cam_from_world)))
            self._state = TrackerState.TRACKING
            logger.info("frame %d re-localised against keyframe %d", self._frame_index, kf.keyframe_id)
            return dict(pose=self._last_pose, n_tracked=int(r.ok.sum()), n_inliers=est.n_inliers,
                        reason=f"re-localised against keyframe {kf.keyframe_id}")
        self._lost_frames += 1
        if 0 < tcfg.reinitialise_after_lost_frames <= self._lost_frames:
            logger.warning("lost for %d frames: dropping the map and re-initialising", self._lost_frames)
            self.map = Map(*self.map.next_ids)
            self._trajectory = []
            self._state = TrackerState.WAITING
            return dict(self._wait(img, pyr, ts), reason="re-initialising after being lost")
        return dict(reason=f"lost for {self._lost_frames} frames; re-localisation failed")


def _scale_translation(transform: np.ndarray, scale: float) -> np.ndarray:
    out = transform.copy()
    out[:3, 3] *= scale
    return out
