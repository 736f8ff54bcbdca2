"""The small interface between the mapping logic and a GTSAM back end (``tracker.mapping``).

Conventions: ``cam_from_world`` is a (4, 4) float64 rigid transform taking world points into the camera frame
(OpenCV / pycolmap convention). Pixel observations are *undistorted* pixel coordinates (N, 2). Before slamscale
gives the map a metric scale, positions are in map units (the initialisation normalises median depth to 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Mapping, Protocol, Sequence

import numpy as np


@dataclass(frozen=True)
class KeyframeData:
    """A keyframe handed to a back end: its initial pose and the map points it observes."""

    keyframe_id: int
    frame_index: int
    timestamp_s: float
    cam_from_world: np.ndarray  # (4, 4) float64
    observations: Mapping[int, tuple[float, float]] = field(default_factory=dict)  # point_id -> (x_px, y_px)
    # duplicate point_id -> the point it is the same as (found by the tracker's search of the map): tied together
    merged_points: Mapping[int, int] = field(default_factory=dict)


@dataclass(frozen=True)
class MapPointData:
    """A new map point (triangulated between keyframes) with its initial position."""

    point_id: int
    position_world: np.ndarray  # (3,) float64, map units
    # earlier keyframes that also observe the point (e.g. its triangulation partner): keyframe_id -> (x_px, y_px)
    observations: Mapping[int, tuple[float, float]] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class MapperState:
    """A back end's optimised poses and points as arrays: keyframe_ids (K,), poses (K, 4, 4) cam_from_world,
    point_ids (P,), positions (P, 3); ``cam_from_world`` / ``points_world`` give them as id -> array mappings."""

    keyframe_ids: np.ndarray
    poses: np.ndarray
    point_ids: np.ndarray
    positions: np.ndarray
    update_time_s: float = 0.0

    @cached_property
    def cam_from_world(self) -> dict[int, np.ndarray]:
        return {int(k): T for k, T in zip(self.keyframe_ids, self.poses)}

    @cached_property
    def points_world(self) -> dict[int, np.ndarray]:
        return {int(p): X for p, X in zip(self.point_ids, self.positions)}


class Mapper(Protocol):
    """A mapping back end, fed keyframe by keyframe."""

    def add_keyframe(
        self,
        keyframe: KeyframeData,
        new_points: Sequence[MapPointData] = (),
        metric_observations: Sequence[object] = (),
    ) -> MapperState: ...

    def state(self) -> MapperState: ...
