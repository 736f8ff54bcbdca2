"""The small interface between the tracker (front end) and a mapping back end.

Conventions: ``cam_from_world`` is a (4, 4) float64 rigid transform taking world points into the camera frame
(OpenCV / pycolmap convention). Pixel observations are *undistorted* pixel coordinates (N, 2). Before slamscale
gives the map a metric scale, positions are in map units (the initialisation normalises median depth to 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Protocol, Sequence

import numpy as np


@dataclass(frozen=True)
class KeyframeData:
    """A keyframe handed to the mapper: its initial pose and the map points it observes."""

    keyframe_id: int
    frame_index: int
    timestamp_s: float
    cam_from_world: np.ndarray  # (4, 4) float64
    observations: Mapping[int, tuple[float, float]] = field(default_factory=dict)  # point_id -> (x_px, y_px)


@dataclass(frozen=True)
class MapPointData:
    """A map point created by the tracker (triangulated between keyframes)."""

    point_id: int
    position_world: np.ndarray  # (3,) float64, map units
    # earlier keyframes that also observe the point (e.g. its triangulation partner): keyframe_id -> (x_px, y_px)
    observations: Mapping[int, tuple[float, float]] = field(default_factory=dict)


@dataclass(frozen=True)
class MapperState:
    """What a mapper returns after an update: optimised poses and points, and how long it took."""

    cam_from_world: Mapping[int, np.ndarray]  # keyframe_id -> (4, 4)
    points_world: Mapping[int, np.ndarray]  # point_id -> (3,)
    update_time_s: float = 0.0


class Mapper(Protocol):
    """A mapping back end. The tracker calls ``add_keyframe`` for each new keyframe."""

    def add_keyframe(
        self,
        keyframe: KeyframeData,
        new_points: Sequence[MapPointData] = (),
        metric_observations: Sequence[object] = (),
    ) -> MapperState: ...

    def state(self) -> MapperState: ...


class NullMapper:
    """A mapper that keeps the tracker's own estimates unchanged (no optimisation)."""

    def __init__(self) -> None:
        self._poses: dict[int, np.ndarray] = {}
        self._points: dict[int, np.ndarray] = {}

    def add_keyframe(self, keyframe, new_points=(), metric_observations=()) -> MapperState:
        self._poses[keyframe.keyframe_id] = np.asarray(keyframe.cam_from_world, dtype=np.float64)
        for p in new_points:
            self._points[p.point_id] = np.asarray(p.position_world, dtype=np.float64)
        return self.state()

    def state(self) -> MapperState:
        return MapperState(dict(self._poses), dict(self._points))
