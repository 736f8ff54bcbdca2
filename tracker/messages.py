"""The messages between the tracking loop and the mapping worker (PTAM's two threads, here two processes).

Tracker -> mapper: one :class:`KeyframeMessage` per keyframe. Mapper -> tracker: :class:`MapUpdate` s, applied by the
tracker in order, every one of them (each update's unit change refers to the previous update).

Frames and units. Every pose is cam_from_world (4, 4) or relative (``cam_from_reference``: the keyframe's camera from
its reference keyframe's camera). The map has one unit at a time (map units until DFF makes it metric); each update
says by how much it changed the unit (``unit_change``: new units per old unit, 1.0 almost always). Relative
translations in a keyframe message are in the unit of the update the tracker had applied last
(``map_version``); the mapper converts them to its current unit with the product of the unit changes since.

Ids: one id space for tracks and map points. The tracker gives every new 2D track an id; when the mapper
triangulates it, the map point gets that id, so the tracker knows which of its tracks became map points.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from slamscale.online_dff import DffReading
from tracker.refind import KeyframeImage


class MapperStatus(enum.Enum):
    OK = "ok"
    FAILED = "failed"  # the mapper raised or its process died: the tracker's own estimates are all there is


@dataclass(frozen=True, eq=False)
class KeyframeMessage:
    """A keyframe for the mapper.

    generation: the map it belongs to (a re-initialisation starts a new one; the mapper then starts over);
    reference_keyframe_id: the keyframe the pose was tracked against (-1 for the map's first keyframe);
    cam_from_reference: (4, 4) pose relative to it; map_version: the last MapUpdate the tracker had applied;
    track_ids (M,) int64 and points_px (M, 2) float64: every live track's undistorted pixel in this keyframe
    (map points and candidates alike); new_points_world: (ids (P,), positions (P, 3)) of points the tracker made
    itself (the two-view initialisation), in the unit of ``map_version``; culled_point_ids: points the tracker
    dropped since its last keyframe (PnP outliers too often); dff: a DFF reading to tie to this keyframe, with
    hunt_from_keyframe: (3, 4, 4) the hunt frames' cameras (first, reference, last) from this keyframe's camera
    (None when unknown); merged_point_ids (M, 2): (duplicate, kept) map points the tracker found to be one point
    (``tracker.map_search``): it follows the kept id from this keyframe on; late_observations: (keyframe id, point
    ids (L,), pixels (L, 2)) of map points an earlier keyframe saw that the search found only after it was sent;
    image: the keyframe's image, for the mapper's re-find of its new points in older keyframes (``tracker.refind``;
    None when the mapper does not re-find).
    """

    generation: int
    keyframe_id: int
    frame_index: int
    timestamp_s: float
    reference_keyframe_id: int
    cam_from_reference: np.ndarray
    map_version: int
    track_ids: np.ndarray
    points_px: np.ndarray
    new_points_world: tuple[np.ndarray, np.ndarray] | None = None
    culled_point_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    dff: DffReading | None = None
    hunt_from_keyframe: np.ndarray | None = None
    merged_point_ids: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    late_observations: tuple[int, np.ndarray, np.ndarray] | None = None
    image: KeyframeImage | None = None


@dataclass(frozen=True, eq=False)
class MapUpdate:
    """What the mapper changed.

    version: increases by one per update; generation: the map it belongs to; keyframes_done: the last keyframe id
    the mapper has taken in; keyframe_ids (K,) / cam_from_world (K, 4, 4): poses that changed; point_ids (P,) /
    points_world (P, 3): points that are new or moved; removed_point_ids: points the mapper dropped;
    rejected_track_ids: candidate tracks the mapper found inconsistent (enough parallax, no consistent point);
    unit_change: new map units per old (the whole map was rescaled by it: the tracker rescales what it holds
    itself); complete: every pose and point of the map is in this update; is_metric: the scale comes from DFF;
    dff: readings the mapper resolved (USED / REJECTED) in this update; solve_time_s: its optimisation time;
    ingest_time_s / refind_time_s: the time the batch took to take in before it (the re-find's part of it);
    n_keyframes_merged: how many queued keyframes this update took in at once; refound_point_ids: one id per
    observation the mapper's re-find added to an older keyframe (``tracker.refind``; the tracker counts them as the
    keyframes' observations of those points); relabelled_track_ids (R, 2): (candidate track, map point) pairs, a
    candidate the re-find found to be an old point (the tracker follows it as the point from then on);
    refind_steps: (done, skipped) re-find steps of this map so far (a step is skipped while a keyframe waits).
    """

    version: int
    generation: int
    keyframes_done: int
    keyframe_ids: np.ndarray
    cam_from_world: np.ndarray
    point_ids: np.ndarray
    points_world: np.ndarray
    removed_point_ids: np.ndarray
    rejected_track_ids: np.ndarray
    unit_change: float = 1.0
    complete: bool = False
    is_metric: bool = False
    dff: tuple[DffReading, ...] = ()
    solve_time_s: float = 0.0
    ingest_time_s: float = 0.0
    refind_time_s: float = 0.0
    n_keyframes_merged: int = 0
    refound_point_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    relabelled_track_ids: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    refind_steps: tuple[int, int] = (0, 0)
    graph_keyframes: int = 0
    graph_points: int = 0
    status: MapperStatus = MapperStatus.OK
    reason: str = ""


def empty_ids() -> np.ndarray:
    return np.zeros(0, dtype=np.int64)


def failure_update(version: int, generation: int, reason: str) -> MapUpdate:
    """The update that tells the tracker the mapper has failed (no map changes)."""
    return MapUpdate(version, generation, -1, empty_ids(), np.zeros((0, 4, 4)), empty_ids(), np.zeros((0, 3)),
                     empty_ids(), empty_ids(), status=MapperStatus.FAILED, reason=reason)
