"""The tracker's copy of the map: keyframe poses and map-point positions in id-indexed arrays, in map units until a
metric scale is known. The mapper owns the map; the tracker applies its updates (``tracker.messages.MapUpdate``) and
adds only what it must have at once (the two-view initialisation's points and every new keyframe's pose).

Memory stays bounded by the map, not by the video: a keyframe keeps its image and its tracked pixels only while it
is one of the ``keep_images`` most recent (for re-localisation); points and poses are rows of arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracker.id_arrays import IdArray


@dataclass(frozen=True, eq=False)
class RecentKeyframe:
    """What re-localisation needs of a recent keyframe: its image (H, W) uint8 and its tracked map points."""

    keyframe_id: int
    image: np.ndarray
    point_ids: np.ndarray  # (M,) int64
    points_px: np.ndarray  # (M, 2)


class TrackerMap:
    """Points and keyframes of one map (``generation``); ids are never reused, also across generations."""

    def __init__(self, generation: int = 0, first_id: int = 0, first_keyframe_id: int = 0,
                 keep_images: int = 5) -> None:
        self.generation = generation
        self._next_id, self._next_keyframe_id = first_id, first_keyframe_id
        self._keep = max(0, int(keep_images))
        self._positions = IdArray((3,))
        self._state = IdArray((), fill=0, dtype=np.int8)  # 0 unknown / candidate, 1 point, -1 dead
        self._visible = IdArray((), fill=0, dtype=np.int32)
        self._inlier = IdArray((), fill=0, dtype=np.int32)
        self._keyframes_seen = IdArray((), fill=0, dtype=np.int32)  # keyframes whose tracks carried the id
        self._was_point = IdArray((), fill=False, dtype=bool)
        self._searched = IdArray((), fill=0, dtype=np.int32)  # keyframes that searched for the point (map search)
        self._found = IdArray((), fill=0, dtype=np.int32)  # ... and found it
        self._poses = IdArray((4, 4))
        self._keyframe_ids: list[int] = []
        self._keyframe_frames: dict[int, tuple[int, float]] = {}  # keyframe -> (frame_index, timestamp_s)
        self._recent: dict[int, RecentKeyframe] = {}
        self.n_points = 0

    @property
    def next_ids(self) -> tuple[int, int]:
        return self._next_id, self._next_keyframe_id

    # ---- ids ---------------------------------------------------------------------------------------------------
    def new_ids(self, n: int) -> np.ndarray:
        """``n`` fresh track ids (a track keeps its id when it becomes a map point)."""
        out = np.arange(self._next_id, self._next_id + int(n), dtype=np.int64)
        self._next_id += int(n)
        return out

    # ---- points ------------------------------------------------------------------------------------------------
    def is_point(self, ids) -> np.ndarray:
        return self._state.get(ids) == 1

    def is_dead(self, ids) -> np.ndarray:
        return self._state.get(ids) == -1

    def was_point(self, ids) -> np.ndarray:
        """Whether each id is or was a map point of this map (live, or since culled or merged)."""
        return self._was_point.get(ids)

    def positions(self, ids) -> np.ndarray:
        """(N, 3) positions (NaN for ids that are not points)."""
        return self._positions.get(ids)

    def set_points(self, ids, positions) -> None:
        """Add or move points; ids that are dead stay dead."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if len(ids) == 0:
            return
        live = ~self.is_dead(ids)
        ids = ids[live]
        self.n_points += int(np.sum(~self.is_point(ids)))
        self._was_point.set(ids, True)
        self._positions.set(ids, np.asarray(positions, dtype=np.float64).reshape(-1, 3)[live])
        self._state.set(ids, 1)

    def kill(self, ids) -> None:
        """Points (or candidate tracks) that must never come back: culled, removed by the mapper, bad tracks."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if len(ids) == 0:
            return
        self.n_points -= int(np.sum(self.is_point(ids)))
        self._state.set(ids, -1)

    def record_visibility(self, ids: np.ndarray, inliers: np.ndarray, min_inlier_ratio: float,
                          min_visible: int) -> np.ndarray:
        """Count a tracking of the points ``ids`` (PnP inlier or not); returns the ids culled now (seen at least
        ``min_visible`` times and an inlier less than ``min_inlier_ratio`` of them). Touches only these points."""
        return self._count_and_cull(self._visible, self._inlier, ids, inliers, min_visible, min_inlier_ratio)

    def record_search(self, searched_ids: np.ndarray, found: np.ndarray, after: int, min_found_ratio: float) -> np.ndarray:
        """Count a search of the points ``searched_ids`` (``found`` (N,) bool); returns the ids culled now (searched
        at least ``after`` times and found less than ``min_found_ratio`` of them)."""
        return self._count_and_cull(self._searched, self._found, searched_ids, found, after, min_found_ratio)

    def _count_and_cull(self, tries: IdArray, hits: IdArray, ids, hit: np.ndarray, min_tries: int,
                        min_ratio: float) -> np.ndarray:
        """One more try of each of ``ids`` (``hit`` (N,) bool: it succeeded); kills and returns the ids tried at least
        ``min_tries`` times that succeeded less than ``min_ratio`` of them."""
        ids = np.asarray(ids, dtype=np.int64)
        n_tries = tries.get(ids) + 1
        n_hits = hits.get(ids) + np.asarray(hit, dtype=np.int32)
        tries.set(ids, n_tries)
        hits.set(ids, n_hits)
        bad = ids[(n_tries >= min_tries) & (n_hits < min_ratio * n_tries)]
        self.kill(bad)
        return bad

    def count_keyframe_observations(self, track_ids) -> None:
        """A keyframe tracks these ids (map points and candidates: a candidate's views count once it is a point)."""
        ids = np.asarray(track_ids, dtype=np.int64).reshape(-1)
        self._keyframes_seen.set(ids, self._keyframes_seen.get(ids) + 1)

    def count_observations(self, point_ids) -> None:
        """Observations of map points added to keyframes after they were made (the mapper's re-find,
        ``tracker.refind``): one id per observation, an id repeated once per keyframe."""
        ids, n = np.unique(np.asarray(point_ids, dtype=np.int64).reshape(-1), return_counts=True)
        if len(ids):
            self._keyframes_seen.set(ids, self._keyframes_seen.get(ids) + n)

    def observation_stats(self) -> tuple[int, float]:
        """(map points this map has had, live or not; the mean number of keyframes that observed each)."""
        ids = np.flatnonzero(self._was_point.prefix(self._next_id))
        return len(ids), float(np.mean(self._keyframes_seen.get(ids))) if len(ids) else 0.0

    # ---- keyframes ---------------------------------------------------------------------------------------------
    def add_keyframe(self, frame_index: int, timestamp_s: float, cam_from_world: np.ndarray,
                     image: np.ndarray | None = None, point_ids: np.ndarray | None = None,
                     points_px: np.ndarray | None = None) -> int:
        kf = self._next_keyframe_id
        self._next_keyframe_id += 1
        self._poses.set([kf], np.asarray(cam_from_world, dtype=np.float64)[None])
        self._keyframe_ids.append(kf)
        self._keyframe_frames[kf] = (int(frame_index), float(timestamp_s))
        if image is not None and self._keep:
            self._recent[kf] = RecentKeyframe(kf, image, np.zeros(0, np.int64), np.zeros((0, 2)))
            for old in sorted(self._recent)[:-self._keep]:
                del self._recent[old]
        return kf

    def set_keyframe_points(self, keyframe_id: int, point_ids: np.ndarray, points_px: np.ndarray) -> None:
        """The map points a recent keyframe tracks (for re-localisation against it)."""
        if keyframe_id in self._recent:
            kf = self._recent[keyframe_id]
            self._recent[keyframe_id] = RecentKeyframe(keyframe_id, kf.image, np.asarray(point_ids, np.int64).copy(),
                                                       np.asarray(points_px, np.float64).reshape(-1, 2).copy())

    def pose(self, keyframe_id: int) -> np.ndarray:
        return self._poses[keyframe_id].copy()

    def poses(self, keyframe_ids) -> np.ndarray:
        return self._poses.get(keyframe_ids)

    def set_poses(self, keyframe_ids, cam_from_world) -> None:
        ids = np.asarray(keyframe_ids, dtype=np.int64).reshape(-1)
        known = np.isfinite(self._poses.get(ids)[:, 3, 3])  # a pose of an older map generation is not ours
        self._poses.set(ids[known], np.asarray(cam_from_world, dtype=np.float64).reshape(-1, 4, 4)[known])

    @property
    def keyframe_ids(self) -> list[int]:
        return list(self._keyframe_ids)

    def keyframe_time(self, keyframe_id: int) -> tuple[int, float]:
        return self._keyframe_frames[keyframe_id]

    def recent_keyframes(self) -> list[RecentKeyframe]:
        """The recent keyframes with an image, newest first."""
        return [self._recent[k] for k in sorted(self._recent, reverse=True)]

    def points_array(self) -> tuple[np.ndarray, np.ndarray]:
        """point_ids (N,), positions_world (N, 3) of every live point."""
        ids = np.flatnonzero(self._state.prefix(self._next_id) == 1).astype(np.int64)
        return ids, self.positions(ids)

    @property
    def nbytes(self) -> int:
        arrays = (self._positions, self._state, self._visible, self._inlier, self._poses, self._keyframes_seen,
                  self._was_point, self._searched, self._found)
        return sum(a.nbytes for a in arrays) + sum(k.image.nbytes for k in self._recent.values())
