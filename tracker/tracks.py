"""The tracker's set of live 2D tracks: mapped ones (point_id >= 0) and candidates awaiting triangulation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Tracks:
    """px (M, 2) current pixels; point_id (M,) map point or -1; origin_keyframe (M,) and origin_px (M, 2): where a
    track started (a keyframe id, or -1 for the initialisation reference frame)."""

    px: np.ndarray
    point_id: np.ndarray
    origin_keyframe: np.ndarray
    origin_px: np.ndarray

    @staticmethod
    def empty() -> "Tracks":
        return Tracks(np.zeros((0, 2)), np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)))

    @staticmethod
    def new(px: np.ndarray, origin_keyframe: int) -> "Tracks":
        px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        n = len(px)
        return Tracks(px.copy(), np.full(n, -1, int), np.full(n, origin_keyframe, int), px.copy())

    def __len__(self) -> int:
        return len(self.px)

    def select(self, mask: np.ndarray) -> "Tracks":
        return Tracks(self.px[mask], self.point_id[mask], self.origin_keyframe[mask], self.origin_px[mask])

    def moved(self, px: np.ndarray) -> "Tracks":
        return Tracks(np.asarray(px, dtype=np.float64).reshape(-1, 2), self.point_id, self.origin_keyframe,
                      self.origin_px)

    def with_points(self, point_id: np.ndarray) -> "Tracks":
        """Set the map point ids of every row (``point_id`` has one entry per track)."""
        pid = np.asarray(point_id, dtype=int).reshape(-1)
        if len(pid) != len(self):
            raise ValueError(f"{len(pid)} point ids for {len(self)} tracks")
        return Tracks(self.px, pid.copy(), self.origin_keyframe, self.origin_px)

    def concat(self, other: "Tracks") -> "Tracks":
        return Tracks(np.vstack([self.px, other.px]), np.concatenate([self.point_id, other.point_id]),
                      np.concatenate([self.origin_keyframe, other.origin_keyframe]),
                      np.vstack([self.origin_px, other.origin_px]))

    def alive(self, map_) -> np.ndarray:
        """(M,) False for tracks whose map point has been culled."""
        return (self.point_id < 0) | map_.has_points(self.point_id)
