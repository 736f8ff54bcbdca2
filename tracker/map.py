"""The tracker's map: keyframes (poses, observations) and 3D points, in map units until a metric scale is known."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tracker.interfaces import MapperState


@dataclass
class MapPoint:
    """A 3D point. n_visible counts frames where it was tracked and used; n_inlier those where PnP agreed."""

    point_id: int
    position_world: np.ndarray  # (3,)
    observations: dict[int, tuple[float, float]] = field(default_factory=dict)  # keyframe_id -> (x_px, y_px)
    n_visible: int = 0
    n_inlier: int = 0
    created_keyframe_id: int = -1


@dataclass
class Keyframe:
    """A keyframe; ``image`` (H, W) uint8 is kept for the most recent ones only (re-localisation)."""

    keyframe_id: int
    frame_index: int
    timestamp_s: float
    cam_from_world: np.ndarray  # (4, 4)
    observations: dict[int, tuple[float, float]] = field(default_factory=dict)  # point_id -> (x_px, y_px)
    image: np.ndarray | None = None


class Map:
    """Points and keyframes with ids that are never reused (so a mapper never sees a duplicate id)."""

    def __init__(self, first_point_id: int = 0, first_keyframe_id: int = 0) -> None:
        self.points: dict[int, MapPoint] = {}
        self.keyframes: dict[int, Keyframe] = {}
        self._next_point_id = first_point_id
        self._next_keyframe_id = first_keyframe_id

    @property
    def next_ids(self) -> tuple[int, int]:
        return self._next_point_id, self._next_keyframe_id

    def add_keyframe(self, frame_index: int, timestamp_s: float, cam_from_world: np.ndarray,
                     image: np.ndarray | None = None, keep_images: int = 5) -> Keyframe:
        kf = Keyframe(self._next_keyframe_id, frame_index, float(timestamp_s),
                      np.asarray(cam_from_world, dtype=np.float64).copy(), {}, image)
        self._next_keyframe_id += 1
        self.keyframes[kf.keyframe_id] = kf
        ids = sorted(self.keyframes)
        for old in ids[:-keep_images] if keep_images > 0 else ids:
            self.keyframes[old].image = None
        return kf

    def add_point(self, position_world: np.ndarray, observations: dict[int, tuple[float, float]],
                  created_keyframe_id: int) -> MapPoint:
        p = MapPoint(self._next_point_id, np.asarray(position_world, dtype=np.float64).copy(), {}, 0, 0,
                     created_keyframe_id)
        self._next_point_id += 1
        self.points[p.point_id] = p
        for kf_id, xy in observations.items():
            self.add_observation(kf_id, p.point_id, xy)
        return p

    def add_observation(self, keyframe_id: int, point_id: int, xy_px: tuple[float, float]) -> None:
        xy = (float(xy_px[0]), float(xy_px[1]))
        self.points[point_id].observations[keyframe_id] = xy
        self.keyframes[keyframe_id].observations[point_id] = xy

    def remove_point(self, point_id: int) -> None:
        p = self.points.pop(point_id, None)
        if p is None:
            return
        for kf_id in p.observations:
            kf = self.keyframes.get(kf_id)
            if kf is not None:
                kf.observations.pop(point_id, None)

    def positions(self, point_ids: np.ndarray) -> np.ndarray:
        """(N, 3) positions of the given point ids (all must exist)."""
        if len(point_ids) == 0:
            return np.zeros((0, 3))
        return np.array([self.points[int(i)].position_world for i in point_ids])

    def has_points(self, point_ids: np.ndarray) -> np.ndarray:
        return np.array([int(i) in self.points for i in point_ids], dtype=bool)

    def observations(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All keyframe observations: keyframe_ids (M,), point_ids (M,), points_px (M, 2)."""
        rows = [(k, pid, xy) for k, kf in self.keyframes.items() for pid, xy in kf.observations.items()]
        if not rows:
            return np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2))
        return (np.array([r[0] for r in rows]), np.array([r[1] for r in rows]), np.array([r[2] for r in rows]))

    def points_array(self) -> tuple[np.ndarray, np.ndarray]:
        """point_ids (N,), positions_world (N, 3)."""
        ids = np.array(sorted(self.points), dtype=int)
        return ids, self.positions(ids)

    def recent_keyframes(self, n: int) -> list[Keyframe]:
        return [self.keyframes[k] for k in sorted(self.keyframes)[-n:]]

    def cull_points(self, min_inlier_ratio: float, min_visible: int) -> list[int]:
        """Remove points that PnP rejected too often once seen ``min_visible`` times; returns removed ids."""
        bad = [pid for pid, p in self.points.items()
               if p.n_visible >= min_visible and p.n_inlier < min_inlier_ratio * p.n_visible]
        for pid in bad:
            self.remove_point(pid)
        return bad

    def adopt(self, state: MapperState) -> float:
        """Take the mapper's optimised keyframe poses and point positions (unknown ids are ignored).

        When the update changes the map's scale (the first DFF observation makes a map-unit map metric), the points
        the mapper does not hold yet are moved by the same similarity, so the whole map stays in one unit. Returns
        that scale factor (new units per old unit; 1.0 when the keyframes did not change scale).
        """
        common = sorted(k for k in state.cam_from_world if k in self.keyframes)
        old_poses = {k: self.keyframes[k].cam_from_world.copy() for k in common}
        new_poses = {k: np.asarray(state.cam_from_world[k], dtype=np.float64) for k in common}
        scale = _scale_change(old_poses, new_poses)
        for kf_id in common:
            self.keyframes[kf_id].cam_from_world = np.asarray(state.cam_from_world[kf_id], dtype=np.float64).copy()
        updated = set()
        for pid, X in state.points_world.items():
            if pid in self.points:
                self.points[pid].position_world = np.asarray(X, dtype=np.float64).copy()
                updated.add(pid)
        if abs(np.log(scale)) > 1e-3:
            # old world -> new world through the first keyframe's camera frame, scaled: exact for that keyframe
            k0 = common[0]
            R0o, t0o = old_poses[k0][:3, :3], old_poses[k0][:3, 3]
            R0n, t0n = new_poses[k0][:3, :3], new_poses[k0][:3, 3]
            for pid, p in self.points.items():
                if pid not in updated:
                    p.position_world = R0n.T @ (scale * (R0o @ p.position_world + t0o) - t0n)
            return float(scale)
        return 1.0


def _centre(cam_from_world: np.ndarray) -> np.ndarray:
    return -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]


def _scale_change(old_poses: dict, new_poses: dict) -> float:
    """Median ratio of new to old distances between consecutive keyframe centres (1.0 with fewer than two keyframes)."""
    keys = sorted(old_poses)
    ratios = []
    for a, b in zip(keys[:-1], keys[1:]):
        d_old = np.linalg.norm(_centre(old_poses[a]) - _centre(old_poses[b]))
        if d_old > 1e-9:
            ratios.append(np.linalg.norm(_centre(new_poses[a]) - _centre(new_poses[b])) / d_old)
    return float(np.median(ratios)) if ratios else 1.0
