"""PTAM's map maker: keyframe messages in, map updates out. Runs in the mapping worker process (or in-process in
the deterministic mode); it never touches the tracker's objects, only the messages of ``tracker.messages``.

Per batch of queued keyframes (``LocalMapping.process``):

1. each keyframe's initial pose: its pose relative to its reference keyframe (from the tracker, converted to the
   mapper's current unit) composed with the reference keyframe's current optimised pose;
2. candidate tracks (tracks that are not map points yet) collect their pixel in every keyframe; a candidate is
   triangulated (OpenCV DLT, ``tracker.triangulation``) between its first keyframe and the newest one as soon as
   their rays have ``min_parallax_deg``; a candidate with that parallax and no consistent point is rejected (a bad
   track); candidates the tracker no longer tracks are forgotten;
3. the DFF readings tied to the keyframe are attached (``slamscale.online_dff.attach_reading``: motion correction,
   the points on the focused plane) and go to the back end with its observations (at most
   ``max_observations_per_keyframe``, spread over the image);
4. with ``LocalMappingConfig.refind`` (``tracker.refind``, PTAM's re-finding in the mapping thread): the new
   points are looked for in the older kept keyframes, and the map's points in the previous keyframe (a candidate
   track found to be an old point is relabelled as it, and the tracker told); the finds are observations. As in
   PTAM's map maker, new keyframes come first: a re-find step (forward or backward) is skipped while another
   keyframe waits (``process``'s ``keyframe_waiting``; the worker process asks its socket, the deterministic mode
   never waits), so the mapper's cost adapts to the time it has instead of falling behind the camera (counted in
   ``MapUpdate.refind_steps``);
5. an update with the new points goes out at once (the tracker needs them to keep tracking), then the back end
   optimises (iSAM2 or LM) and an update with what moved follows.

A graph that stays small: a keyframe is *redundant* (ORB-SLAM's local-mapping criterion, applied when the keyframe
arrives) when at least ``redundant_fraction`` of the map points it sees are already seen by
``redundant_observed_by`` keyframes of the graph, it makes no new point, carries no DFF reading and adds no
viewpoint (its camera centre is within ``redundant_baseline`` x the scene depth of a keyframe of the graph, PTAM's
distance test: a keyframe that widens the baseline is never redundant) and sees fewer than
``MIN_ANCHORS_NOT_REDUNDANT`` frozen points again (a revisit ties the active map to the frozen one): it then stays
out of the graph (its pose
follows its reference keyframe's; its candidates' pixels still count for triangulation).
The observations a keyframe puts into the graph are capped (``max_observations_per_keyframe``), and a point enters
the graph only once triangulated with parallax from two keyframes.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from slamscale.focus import Roi
from slamscale.geometry import camera_centres, invert_rigid, orthonormalised, scale_translation, transform_points
from slamscale.lens import ThinLens
from slamscale.online_dff import DffReading, DffReadingStatus, attach_reading
from tracker.id_arrays import IdArray
from tracker.interfaces import KeyframeData, MapPointData
from tracker.matching import one_to_one, pairs_within
from tracker.mapping import (BatchMapper, BatchMapperConfig, IncrementalMapper, IncrementalMapperConfig,
                             NoOptimisationMapper, MapperConfig)
from tracker.messages import KeyframeMessage, MapUpdate, empty_ids
from tracker.refind import KeyframeRing, RefindConfig, find_pairs
from tracker.triangulation import TriangulationConfig, triangulate

logger = logging.getLogger(__name__)


ACTIVE_KEYFRAMES = 120  # about 30 s of a hand-held session at 4 keyframes a second
MIN_ANCHORS_NOT_REDUNDANT = 10  # frozen points a keyframe sees again that make it a revisit, never redundant


class BackendKind(enum.Enum):
    INCREMENTAL = "incremental"  # iSAM2
    BATCH = "batch"  # Levenberg-Marquardt, local windows + global solves
    NONE = "none"  # no optimisation: the tracker's poses, triangulated points


@dataclass(frozen=True)
class LocalMappingConfig:
    """The back end and its graph: both back ends keep the newest ``ACTIVE_KEYFRAMES`` keyframes in the
    optimisation (older ones are frozen: ``tracker.mapping``); max_observations_per_keyframe: map-point
    observations of one keyframe put into the graph (spread over an image grid; the tracker keeps tracking all of
    them); max_observations_per_point: keyframes whose observation of a point goes into the graph (the point's
    clique in the Bayes tree grows with their square), except to give a keyframe at least
    min_observations_per_keyframe (with its new points) and min_tied_observations_per_keyframe of points that other
    keyframes fix (frozen, or seen by two keyframes or more: new points and points seen once leave its scale free;
    30: the tracker's min_map_points); max_frozen_observations_per_keyframe: frozen points (``tracker.mapping``) the
    keyframe sees again that go into the graph, held where the frozen map put them (0: a frozen point takes no new
    observation), before the other points; motion_tolerance: a pose or point moved by less than this
    fraction of the scene depth is not sent again; unit_change_tolerance: a relative scale change of the map below
    this is not a change of unit; refind: the mapper's re-find of its points in its kept keyframes (``tracker.refind``:
    new points in the older keyframes, the map's points in each new one, candidates found to be old points
    relabelled; the tracker then sends each keyframe's image)."""

    backend: BackendKind = BackendKind.INCREMENTAL
    incremental: IncrementalMapperConfig = field(default_factory=lambda: IncrementalMapperConfig(
        mapper=MapperConfig(active_keyframes=ACTIVE_KEYFRAMES)))
    batch: BatchMapperConfig = field(default_factory=lambda: BatchMapperConfig(
        mapper=MapperConfig(active_keyframes=ACTIVE_KEYFRAMES)))
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    max_observations_per_keyframe: int = 250
    max_observations_per_point: int = 5  # 0: no limit
    max_frozen_observations_per_keyframe: int = 50  # frozen points seen again that re-enter the graph, anchored
    min_observations_per_keyframe: int = 80
    min_tied_observations_per_keyframe: int = 30
    grid_cols: int = 8
    grid_rows: int = 6
    motion_tolerance: float = 1e-4
    unit_change_tolerance: float = 1e-3
    cull_redundant_keyframes: bool = True
    redundant_observed_by: int = 3
    redundant_fraction: float = 0.9
    redundant_baseline: float = 0.05
    refind: RefindConfig = field(default_factory=RefindConfig)


@dataclass(frozen=True)
class DffContext:
    """What attaching a DFF reading needs: the undistorted camera, its AF window (a slamscale.focus.Roi), the thin lens
    (None: unknown, +-10 % depth of field), the circle of confusion, the minimum number of focused points and, once
    the map is metric, the scale error allowed for when points are chosen by their absolute depth."""

    camera: PinholeCamera
    roi_px: Roi
    lens: ThinLens | None = None
    coc_mm: float = 0.005
    min_points: int = 3
    scale_tolerance: float = 0.25  # a metric map's scale error allowed for when its points are tied to a reading


def _grid_pick(px: np.ndarray, n_keep: int, width: int, height: int, cols: int, rows: int) -> np.ndarray:
    """Indices of at most ``n_keep`` of the (N, 2) pixels, taken round-robin over a cols x rows image grid (so the
    kept observations stay spread over the image), lowest index first within a cell."""
    if len(px) <= n_keep:
        return np.arange(len(px))
    cx = np.clip((px[:, 0] * cols / width).astype(int), 0, cols - 1)
    cy = np.clip((px[:, 1] * rows / height).astype(int), 0, rows - 1)
    cell = cy * cols + cx
    order = np.lexsort((np.arange(len(px)), cell))
    sorted_cells = cell[order]
    starts = np.searchsorted(sorted_cells, sorted_cells, side="left")
    rank = np.arange(len(px)) - starts  # position within its cell
    pick = order[np.lexsort((sorted_cells, rank))][:n_keep]
    return np.sort(pick)


class LocalMapping:
    """The mapping side of PTAM (module docstring). ``process`` a list of queued keyframe messages; ``finish`` at the
    end of the sequence (batch: the final global solve)."""

    def __init__(self, camera: PinholeCamera, config: LocalMappingConfig = LocalMappingConfig(),
                 dff: DffContext | None = None) -> None:
        self.camera, self.config = camera, config
        self._K = camera.K
        self.dff = dff
        self._version = 0
        self._unit_at_version: dict[int, float] = {0: 1.0}  # cumulative unit scale after each update
        self.current_keyframe = -1  # the keyframe being taken in (or the last one, during the optimisation)
        self._reset(generation=0)

    # ---- state ------------------------------------------------------------------------------------------------
    def _reset(self, generation: int) -> None:
        cfg = self.config
        if cfg.backend is BackendKind.BATCH:
            self.backend = BatchMapper(self.camera, cfg.batch)
        elif cfg.backend is BackendKind.INCREMENTAL:
            self.backend = IncrementalMapper(self.camera, cfg.incremental)
        else:
            self.backend = NoOptimisationMapper(self.camera, MapperConfig())
        self.generation = generation
        self._poses: dict[int, np.ndarray] = {}  # keyframe -> cam_from_world, current unit
        self._culled: dict[int, tuple[int, np.ndarray]] = {}  # redundant keyframe -> (reference, cam_from_reference)
        self._candidates: dict[int, list[tuple[int, float, float]]] = {}  # track -> [(keyframe, x, y)]
        self._points: set[int] = set()
        self._dead: set[int] = set()
        self._readings: dict[int, DffReading] = {}  # keyframe -> reading (latest status)
        self._reported: dict[int, tuple[DffReadingStatus, str]] = {}  # keyframe -> status sent last
        self._sent_poses = IdArray((4, 4))  # what the tracker holds
        self._sent_points = IdArray((3,))
        self._scene_depth = 1.0
        self._last_keyframe = -1
        self._ring = KeyframeRing(self.config.refind.keyframes)  # the newest graph keyframes' images, for the re-find
        self._refound: list[np.ndarray] = []  # one point id per re-found observation, for the next update
        self._latest_points = (np.zeros(0, np.int64), np.zeros((0, 3)))  # the last solve's points
        self._forward_done = -1  # the last keyframe the map's points were looked for in
        self._alias: dict[int, int] = {}  # relabelled candidate track -> the map point it is
        self._relabelled: list[tuple[int, int]] = []  # (candidate, point) for the next update
        self._refind_steps = [0, 0]  # re-find steps (forward or backward): done, skipped because a keyframe waited
        self._refind_s = 0.0  # time in the re-find during the current batch

    @property
    def version(self) -> int:
        return self._version

    def seed(self, generation: int, version: int, keyframe_poses: dict[int, np.ndarray], point_ids: np.ndarray,
             points_world: np.ndarray, is_metric: bool) -> None:
        """Go on from a map as the tracker holds it (after its mapper failed): keyframes (cam_from_world) and points in
        the unit of the tracker's last applied update ``version`` of map ``generation``. Only without optimisation
        (``BackendKind.NONE``): the stand-in triangulates the new points in that unit and never rescales it."""
        if self.config.backend is not BackendKind.NONE:
            raise InvalidInputError(f"only a mapper without optimisation can be seeded, not {self.config.backend}")
        self._reset(generation)
        self._version, self._unit_at_version = int(version), {int(version): 1.0}
        ids = np.asarray(point_ids, np.int64)
        pts = np.asarray(points_world, np.float64).reshape(-1, 3)
        self._poses = {int(k): np.asarray(v, np.float64) for k, v in keyframe_poses.items()}
        self._points = set(ids.tolist())
        self._last_keyframe = max(self._poses, default=-1)
        self._sent_poses.set(np.fromiter(self._poses, np.int64, len(self._poses)),
                             np.stack(list(self._poses.values())) if self._poses else np.zeros((0, 4, 4)))
        self._sent_points.set(ids, pts)
        self.backend.seed(self._poses, ids, pts, is_metric)

    def _unit_ratio(self, map_version: int) -> float:
        """Current units per unit of update ``map_version``."""
        return self._unit_at_version[self._version] / self._unit_at_version.get(map_version, 1.0)

    # ---- one batch --------------------------------------------------------------------------------------------
    def process(self, messages: list[KeyframeMessage],
                keyframe_waiting: Callable[[], bool] = lambda: False) -> Iterator[MapUpdate]:
        """Take in the queued keyframes; yields the updates to send, in order: the new points first, before the
        solve, so that the transport sends them while the solve runs. keyframe_waiting: whether another keyframe
        has arrived meanwhile (asked before each re-find step: the re-find is done only for the last keyframe of
        the batch, and only while nothing waits)."""
        if not messages:
            return
        if messages[-1].generation != self.generation:
            logger.info("mapper: new map (generation %d)", messages[-1].generation)
            self._reset(messages[-1].generation)
        messages = [m for m in messages if m.generation == self.generation]
        new_ids: list[np.ndarray] = []
        new_pos: list[np.ndarray] = []
        rejected: list[np.ndarray] = []
        t_ingest, self._refind_s = time.perf_counter(), 0.0
        for i, msg in enumerate(messages):
            last = i == len(messages) - 1
            ids, pos, bad = self._ingest(msg, lambda last=last: last and not keyframe_waiting())
            new_ids.append(ids)
            new_pos.append(pos)
            rejected.append(bad)
        ids, pos, bad = np.concatenate(new_ids), np.concatenate(new_pos).reshape(-1, 3), np.concatenate(rejected)
        refound, self._refound = np.concatenate([np.zeros(0, np.int64)] + self._refound), []
        relabelled, self._relabelled = np.asarray(self._relabelled, np.int64).reshape(-1, 2), []
        if len(ids) or len(bad) or len(refound) or len(relabelled):
            self._sent_points.set(ids, pos)
            yield self._update(empty_ids(), np.zeros((0, 4, 4)), ids, pos, bad, refound_point_ids=refound,
                               relabelled_track_ids=relabelled)  # before the solve
        start = time.perf_counter()
        ingest_s = start - t_ingest
        self.backend.solve()
        yield self._state_update(time.perf_counter() - start, len(messages), ingest_time_s=ingest_s,
                                 refind_time_s=self._refind_s)

    def finish(self) -> MapUpdate:
        """The final update (batch: after the global solve), with every pose and point."""
        start = time.perf_counter()
        self.backend.finish()
        return self._state_update(time.perf_counter() - start, 0, complete=True)

    # ---- ingest -----------------------------------------------------------------------------------------------
    def _initial_pose(self, msg: KeyframeMessage) -> np.ndarray:
        if msg.reference_keyframe_id < 0 or msg.reference_keyframe_id not in self._poses:
            return np.asarray(msg.cam_from_reference, dtype=np.float64)
        rel = scale_translation(msg.cam_from_reference, self._unit_ratio(msg.map_version))
        return orthonormalised(rel @ self._poses[msg.reference_keyframe_id])

    def _may_refind(self, has_time: Callable[[], bool]) -> bool:
        """Whether a re-find step runs now (counted either way)."""
        run = bool(has_time())
        self._refind_steps[0 if run else 1] += 1
        return run

    def _ingest(self, msg: KeyframeMessage, has_time: Callable[[], bool] = lambda: True
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One keyframe into the back end; returns (new point ids, their positions, rejected track ids).
        has_time: asked before each re-find step (False: skipped, a keyframe waits)."""
        kf = int(msg.keyframe_id)
        self.current_keyframe = kf
        pose = self._initial_pose(msg)
        self._poses[kf] = pose
        self._last_keyframe = kf
        self._dead.update(int(i) for i in msg.culled_point_ids)
        # the late observations are of an earlier keyframe: taken in even when this one stays out of the graph
        self._add_late_observations(msg)
        refind = self.config.refind.enabled and msg.image is not None
        if refind and self.config.refind.forward and self._ring.ids() and self._ring.ids()[-1] > self._forward_done:
            # the map's points in the previous graph keyframe: now, with its late observations in and the points
            # as the solve after it placed them (a candidate found to be an old point is relabelled: below)
            self._forward_done = self._ring.ids()[-1]
            if self._may_refind(has_time):
                t0 = time.perf_counter()
                self._refind_forward(self._forward_done)
                self._refind_s += time.perf_counter() - t0
        ids, px = self._aliased(np.asarray(msg.track_ids, dtype=np.int64),
                                np.asarray(msg.points_px, dtype=np.float64).reshape(-1, 2))
        alive = np.array([i not in self._dead for i in ids.tolist()], dtype=bool)
        ids, px = ids[alive], px[alive]
        is_point = np.array([i in self._points for i in ids.tolist()], dtype=bool)

        new_points: dict[int, MapPointData] = {}
        if msg.new_points_world is not None:
            ratio = self._unit_ratio(msg.map_version)
            for pid, X in zip(np.asarray(msg.new_points_world[0]).tolist(), np.asarray(msg.new_points_world[1])):
                obs = {k: (x, y) for k, x, y in self._candidates.get(pid, ())}
                new_points[pid] = MapPointData(pid, np.asarray(X, dtype=np.float64) * ratio, obs)
        bad = self._triangulate_candidates(kf, pose, ids[~is_point], px[~is_point], new_points)
        # the candidates' pixels in this keyframe; forget the ones no longer tracked
        cand_ids, cand_px = ids[~is_point], px[~is_point]
        store = {}
        for i, (x, y) in zip(cand_ids.tolist(), cand_px.tolist()):
            if i in new_points or i in self._dead:
                continue
            store[i] = self._candidates.get(i, []) + [(kf, x, y)]
        self._candidates = store
        for pid in new_points:
            self._points.add(pid)
        is_new = np.array([i in new_points for i in ids.tolist()], dtype=bool)
        old = np.flatnonzero(is_point)
        use = np.concatenate([self._graph_observations(ids, px, old, int(is_new.sum())), np.flatnonzero(is_new)])
        observations = {int(ids[j]): (float(px[j, 0]), float(px[j, 1])) for j in use}
        if self._redundant(msg, ids[old], new_points):
            self._culled[kf] = (msg.reference_keyframe_id, pose @ invert_rigid(self._poses[msg.reference_keyframe_id]))
            return np.zeros(0, np.int64), np.zeros((0, 3)), bad
        if refind:
            self._ring.add(kf, msg.image, ids[is_point | is_new], px[is_point | is_new])
            if new_points and self._may_refind(has_time):
                t0 = time.perf_counter()
                new_points = self._refind_backward(kf, new_points)
                self._refind_s += time.perf_counter() - t0
        metric = self._attach_dff(msg, kf, pose, ids[is_point | is_new], new_points)
        merged = {int(b): int(a) for b, a in np.asarray(msg.merged_point_ids, np.int64).reshape(-1, 2).tolist()
                  if b in self._points and a in self._points}
        self.backend.ingest(KeyframeData(kf, msg.frame_index, msg.timestamp_s, pose, observations, merged),
                            list(new_points.values()), metric)
        self._refresh_dff_statuses()
        if len(new_points):
            z = transform_points(pose, np.stack([p.position_world for p in new_points.values()]))[:, 2]
            self._scene_depth = float(np.median(z[z > 0])) if np.any(z > 0) else self._scene_depth
        pids = np.fromiter(new_points, dtype=np.int64, count=len(new_points))
        positions = np.stack([p.position_world for p in new_points.values()]) if new_points else np.zeros((0, 3))
        return pids, positions, bad

    def _add_late_observations(self, msg: KeyframeMessage) -> None:
        """The map points an earlier keyframe saw that the tracker's search found after sending it (a keyframe
        kept out of the graph as redundant takes none)."""
        if msg.late_observations is None:
            return
        kf, ids, px = msg.late_observations
        if int(kf) in self._culled or not self.backend.has_keyframe(int(kf)):
            return
        ids, px = self._aliased(np.asarray(ids, np.int64), np.asarray(px, np.float64).reshape(-1, 2))
        self._ring.add_observations(int(kf), ids, px)  # the re-find does not look for them there again
        obs = self._capped({int(i): (float(x), float(y)) for i, (x, y) in
                            zip(np.asarray(ids).tolist(), np.asarray(px).tolist())})
        if obs:
            self.backend.add_observations(int(kf), obs)

    def _capped(self, obs: dict[int, tuple[float, float]]) -> dict[int, tuple[float, float]]:
        """Observations found after their keyframe was taken in (the tracker's late ones, the re-find's) as the graph
        takes them, with its caps as for any keyframe: of live points, frozen ones up to
        max_frozen_observations_per_keyframe, the others only while fewer than max_observations_per_point keyframes
        see them (a point's clique grows with them)."""
        obs = {i: xy for i, xy in obs.items() if i in self._points and i not in self._dead}
        cfg = self.config
        keys = np.fromiter(obs, dtype=np.int64, count=len(obs))
        frozen = self.backend.is_frozen(keys)
        seen = self.backend.observation_counts(keys)
        keep = set(keys[frozen][:int(cfg.max_frozen_observations_per_keyframe)].tolist())
        if cfg.max_observations_per_point > 0:
            keep |= set(keys[~frozen & (seen < cfg.max_observations_per_point)].tolist())
        else:
            keep |= set(keys[~frozen].tolist())
        return {i: xy for i, xy in obs.items() if i in keep}

    def _refind_backward(self, kf: int, new_points: dict[int, MapPointData]) -> dict[int, MapPointData]:
        """The new points of keyframe ``kf``, each with the observations the re-find made of it in the older kept
        keyframes, looked for from its earliest kept observation (``tracker.refind``; at most
        ``RefindConfig.max_in_graph`` finds into the graph, the oldest first; every find is counted for the
        tracker)."""
        cfg = self.config.refind
        pids = np.fromiter(new_points, np.int64, len(new_points))
        X = np.stack([new_points[int(p)].position_world for p in pids])
        by_keyframe: dict[int, list[tuple[int, tuple[float, float]]]] = {}
        for pid in pids.tolist():  # the candidate's pixels in the keyframes that followed it: its sources
            for k, xy in new_points[pid].observations.items():
                by_keyframe.setdefault(int(k), []).append((pid, xy))
        for k, obs in by_keyframe.items():
            self._ring.add_observations(k, [pid for pid, _ in obs], [xy for _, xy in obs])
        source, source_px = self._ring.sources(pids)
        point_l, target_l = [], []
        for k in self._ring.ids():
            if k != kf and self.backend.has_keyframe(k):
                todo = np.flatnonzero((source >= 0) & ~self._ring.observes(k, pids))
                point_l.append(todo)
                target_l.append(np.full(len(todo), k, np.int64))
        if not point_l:
            return new_points
        point, target = np.concatenate(point_l), np.concatenate(target_l)
        rows, px = self._find(pids[point], X[point], target, source[point], source_px[point])
        finds: dict[int, dict[int, tuple[float, float]]] = {}
        for r, xy in zip(rows.tolist(), px.tolist()):
            finds.setdefault(int(pids[point[r]]), {})[int(target[r])] = (float(xy[0]), float(xy[1]))
        for k in np.unique(target[rows]).tolist():
            self._ring.add_finds(k, pids[point[rows[target[rows] == k]]])
        self._refound.append(pids[point[rows]])
        out = dict(new_points)
        for pid, found in finds.items():
            take = dict(sorted(found.items())[:int(cfg.max_in_graph)])
            out[pid] = replace(new_points[pid], observations={**new_points[pid].observations, **take})
        return out

    def _refind_forward(self, kf: int) -> None:
        """The map's points (as the last solve placed them) that keyframe ``kf`` does not observe, looked for in it
        from their earliest kept observation (``tracker.refind``); the finds are observations of ``kf``, into the
        graph within its caps (``_capped``)."""
        ids, X = self._latest_points
        z = transform_points(self._poses[kf], X)[:, 2]
        ids, X = ids[z > 0], X[z > 0]  # (cheap, before the per-point checks)
        alive = ~self._ring.observes(kf, ids) & np.array([i in self._points for i in ids.tolist()], dtype=bool)
        ids, X = ids[alive], X[alive]
        source, source_px = self._ring.sources(ids)
        has = source >= 0
        ids, X, source, source_px = ids[has], X[has], source[has], source_px[has]
        rows, px = self._find(ids, X, np.full(len(ids), kf, np.int64), source, source_px)
        if len(rows) == 0:
            return
        self._ring.add_finds(kf, ids[rows])
        self._refound.append(ids[rows])
        obs = self._capped({int(i): (float(x), float(y)) for i, (x, y) in zip(ids[rows].tolist(), px.tolist())})
        if obs:
            self.backend.add_observations(kf, obs)
        self._relabel_candidates(kf, ids[rows], X[rows], px)

    def _find(self, point_ids: np.ndarray, points_world: np.ndarray, target: np.ndarray, source: np.ndarray,
              source_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``tracker.refind.find_pairs`` on the kept keyframes (the points' ids: what a benchmark records)."""
        return find_pairs(self._ring, self._poses, self._K, points_world, target, source, source_px,
                          self.config.refind)

    def _relabel_candidates(self, kf: int, point_ids: np.ndarray, points_world: np.ndarray,
                            found_px: np.ndarray) -> None:
        """A candidate track of keyframe ``kf`` within ``RefindConfig.relabel_px`` of where the re-find found an old
        point there (the nearest, one to one) is that point, detected again: if every pixel of its track reprojects
        within ``relabel_reprojection_px`` of the point, its pixels become the point's observations, the tracker is
        told to follow it as the point (``MapUpdate.relabelled_track_ids``), and the mapper reads its id as the
        point's from then on (``_aliased``): the point gains views, and is not made a second time."""
        cfg = self.config.refind
        cands = [(c, obs[-1][1:]) for c, obs in self._candidates.items() if obs and obs[-1][0] == kf]
        if not cands or len(point_ids) == 0:
            return
        cand_ids = np.array([c for c, _ in cands], np.int64)
        cand_px = np.array([xy for _, xy in cands], np.float64)
        a, b = pairs_within(found_px, cand_px, float(cfg.relabel_px))
        order = np.argsort(np.hypot(*(found_px[a] - cand_px[b]).T), kind="stable")
        rows, cols = one_to_one(a[order].tolist(), b[order].tolist())
        for r, c in zip(rows.tolist(), cols.tolist()):
            cid, pid = int(cand_ids[c]), int(point_ids[r])
            track = [(k, x, y) for k, x, y in self._candidates[cid] if k in self._poses and k not in self._culled]
            if not track:
                continue
            uv = np.array([self._project(k, points_world[r]) for k, _, _ in track])
            if np.max(np.hypot(*(uv - np.array([(x, y) for _, x, y in track])).T)) > float(cfg.relabel_reprojection_px):
                continue
            del self._candidates[cid]
            self._alias[cid] = pid
            self._relabelled.append((cid, pid))
            for k, x, y in track:
                if self._ring.observes(k, [pid])[0] and k != kf:
                    continue
                self._ring.add_observations(k, [pid], [(x, y)])
                if k != kf:  # in kf, the find is the point's observation already
                    self._refound.append(np.array([pid], np.int64))
                    obs = self._capped({pid: (float(x), float(y))})
                    if obs and self.backend.has_keyframe(k):
                        self.backend.add_observations(k, obs)

    def _project(self, kf: int, X: np.ndarray) -> np.ndarray:
        pc = transform_points(self._poses[kf], X)[0]
        return (self._K @ pc)[:2] / pc[2]

    def _aliased(self, ids: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Track ids as the mapper reads them (a relabelled candidate's id is its point's), one pixel per id (the
        first: a point the tracker follows itself and as the relabelled candidate keeps the tracker's own)."""
        if not self._alias:
            return ids, px
        ids = np.array([self._alias.get(i, i) for i in ids.tolist()], np.int64)
        _, first = np.unique(ids, return_index=True)
        keep = np.sort(first)
        return ids[keep], px[keep]

    def _graph_observations(self, ids: np.ndarray, px: np.ndarray, old: np.ndarray, n_new: int) -> np.ndarray:
        """Which existing points this keyframe observes in the graph (indices into ids / px): the points seen by
        fewer than ``max_observations_per_point`` keyframes so far (frozen points seen again first, up to
        ``max_frozen_observations_per_keyframe``), spread over the image, up to
        ``max_observations_per_keyframe`` with the new points; points seen enough only to reach
        ``min_observations_per_keyframe`` observations with the new points, and ``min_tied_observations_per_keyframe``
        of points other keyframes fix (frozen, or seen by two keyframes or more). (A point's clique in the Bayes tree
        grows with the square of the number of keyframes that see it: this bounds the graph's memory and update
        time.)"""
        cfg = self.config
        w, h, cols, rows = self.camera.width_px, self.camera.height_px, cfg.grid_cols, cfg.grid_rows
        n_keep = max(0, int(cfg.max_observations_per_keyframe) - n_new)
        frozen = self.backend.is_frozen(ids[old])
        anchors = old[frozen][_grid_pick(px[old[frozen]], min(n_keep, int(cfg.max_frozen_observations_per_keyframe)),
                                         w, h, cols, rows)]
        old, n_keep = old[~frozen], n_keep - len(anchors)
        if cfg.max_observations_per_point <= 0:
            return np.concatenate([anchors, old[_grid_pick(px[old], n_keep, w, h, cols, rows)]])
        seen = self.backend.observation_counts(ids[old])
        is_fresh = seen < cfg.max_observations_per_point
        fresh, full = old[is_fresh], old[~is_fresh]
        pick = _grid_pick(px[fresh], n_keep, w, h, cols, rows)
        take = np.concatenate([anchors, fresh[pick]])
        # a keyframe's scale comes from points that other keyframes have fixed already: frozen ones, or seen by two
        # keyframes or more. A new point, or one seen by one other keyframe only, leaves the pair's baseline free in
        # scale: a keyframe that saw only those, beside one that saw only its own new points (their first
        # observations in a keyframe kept out of the graph as redundant), was an island of the graph that no prior
        # on the pose iSAM2 named could determine (300 s session, keyframe 1054)
        tied = len(anchors) + int(np.sum(seen[is_fresh][pick] >= 2))
        missing = max(min(n_keep + len(anchors), int(cfg.min_observations_per_keyframe)) - len(take) - n_new,
                      int(cfg.min_tied_observations_per_keyframe) - tied)
        if missing > 0 and len(full):
            take = np.concatenate([take, full[_grid_pick(px[full], missing, w, h, cols, rows)]])
        return take

    def _redundant(self, msg: KeyframeMessage, point_ids: np.ndarray, new_points: dict) -> bool:
        cfg = self.config
        if (not cfg.cull_redundant_keyframes or msg.dff is not None or new_points or msg.new_points_world is not None
                or self.backend.n_keyframes < 3 or len(point_ids) == 0
                or msg.reference_keyframe_id not in self._poses):
            return False
        if int(np.sum(self.backend.is_frozen(point_ids))) >= MIN_ANCHORS_NOT_REDUNDANT:
            return False  # it ties the active map to the frozen one (a revisit): a constraint, not a repetition
        seen_by = self.backend.observation_counts(point_ids)
        if float(np.mean(seen_by >= cfg.redundant_observed_by)) < cfg.redundant_fraction:
            return False
        graph = [k for k in self._poses if k not in self._culled and self.backend.has_keyframe(k)]
        centres = camera_centres(np.stack([self._poses[k] for k in graph]))
        here = camera_centres(self._initial_pose(msg)[None])[0]
        return float(np.min(np.linalg.norm(centres - here, axis=1))) < cfg.redundant_baseline * self._scene_depth

    @property
    def n_culled_keyframes(self) -> int:
        return len(self._culled)

    def _triangulate_candidates(self, kf: int, pose: np.ndarray, ids: np.ndarray, px: np.ndarray,
                                new_points: dict[int, MapPointData]) -> np.ndarray:
        """Triangulate candidates between their first keyframe and ``kf``; fills ``new_points``; returns the ids
        of candidates rejected as inconsistent."""
        origin = np.array([self._candidates[i][0][0] if i in self._candidates else -1 for i in ids.tolist()])
        rejected: list[int] = []
        cfg = self.config.triangulation
        for o in np.unique(origin[origin >= 0]).tolist():
            if o not in self._poses:
                continue
            sel = np.flatnonzero(origin == o)
            sel = np.array([j for j in sel if int(ids[j]) not in new_points], dtype=int)
            if len(sel) == 0:
                continue
            first_px = np.array([self._candidates[int(ids[j])][0][1:] for j in sel])
            tri = triangulate(self._K, self._poses[o], pose, first_px, px[sel], cfg)
            enough = tri.parallax_deg >= cfg.min_parallax_deg
            for j in np.flatnonzero(enough & ~tri.good):
                rejected.append(int(ids[sel[j]]))
            for j in np.flatnonzero(tri.good):
                pid = int(ids[sel[j]])
                obs = {k: (x, y) for k, x, y in self._candidates[pid] if self.backend.has_keyframe(k)}
                new_points[pid] = MapPointData(pid, tri.points_world[j], obs)
        self._dead.update(rejected)
        return np.asarray(rejected, dtype=np.int64)

    def _positions_of(self, ids: np.ndarray, new_points: dict[int, MapPointData]) -> tuple[np.ndarray, np.ndarray]:
        """(ids, positions) of the given points with a current position (the back end's estimate or just
        triangulated)."""
        out_ids, out = [], []
        for pid in ids.tolist():
            X = new_points[pid].position_world if pid in new_points else self.backend.point_position(pid)
            if X is not None:
                out_ids.append(pid)
                out.append(X)
        return np.asarray(out_ids, dtype=np.int64), np.asarray(out, dtype=np.float64).reshape(-1, 3)

    def _attach_dff(self, msg: KeyframeMessage, kf: int, pose: np.ndarray, seen_ids: np.ndarray,
                    new_points: dict[int, MapPointData]) -> list:
        if msg.dff is None:
            return []
        if self.config.backend is BackendKind.NONE:
            self._readings[kf] = msg.dff.rejected("the map is not optimised (mapping without a back end, e.g. after "
                                                  "a mapper failure): no metric scale from it")
            return []
        if self.dff is None:
            self._readings[kf] = msg.dff.rejected("the mapper has no DFF context (camera, AF window)")
            return []
        ids, X = self._positions_of(seen_ids, new_points)
        hunt = None
        if msg.hunt_from_keyframe is not None:
            rel = scale_translation(msg.hunt_from_keyframe, self._unit_ratio(msg.map_version))
            hunt = [T @ pose for T in rel]
        ctx = self.dff
        att = attach_reading(msg.dff, keyframe_id=kf, cam_from_world=pose, point_ids=ids, points_world=X,
                             camera=ctx.camera, roi_px=ctx.roi_px, lens=ctx.lens, coc_mm=ctx.coc_mm,
                             min_points=ctx.min_points, hunt_cam_from_world=hunt, map_is_metric=self.backend.estimate_is_metric,
                             scale_tolerance=ctx.scale_tolerance)
        self._readings[kf] = att.reading
        return [att.observation] if att.observation is not None else []

    def _refresh_dff_statuses(self) -> None:
        """The back end's reading-level gate may reject a used reading (or re-admit a rejected one)."""
        gated = {r.keyframe_id: r.reason for r in self.backend.rejected_dff}
        for kf, reading in self._readings.items():
            if reading.status is DffReadingStatus.USED and kf in gated:
                self._readings[kf] = replace(reading, status=DffReadingStatus.REJECTED,
                                             reason=f"mapper gate: {gated[kf]}")
            elif (reading.status is DffReadingStatus.REJECTED and reading.reason.startswith("mapper gate:")
                  and kf not in gated):
                self._readings[kf] = replace(reading, status=DffReadingStatus.USED, reason="")

    # ---- updates ----------------------------------------------------------------------------------------------
    def _update(self, kf_ids, poses, pt_ids, points, rejected, merged=0, **kw) -> MapUpdate:
        self._version += 1
        unit = kw.pop("unit_change", 1.0)
        self._unit_at_version[self._version] = self._unit_at_version[self._version - 1] * unit
        return MapUpdate(self._version, self.generation, self._last_keyframe, np.asarray(kf_ids, np.int64), poses,
                         np.asarray(pt_ids, np.int64), points, kw.pop("removed", empty_ids()),
                         np.asarray(rejected, np.int64), unit_change=unit, is_metric=self.backend.is_metric,
                         n_keyframes_merged=merged, refind_steps=tuple(self._refind_steps),
                         graph_keyframes=self.backend.n_keyframes,
                         graph_points=self.backend.n_points, **kw)

    def _state_update(self, solve_time_s: float, merged: int, complete: bool = False, **times) -> MapUpdate:
        state = self.backend.state()
        kf_ids, poses, pt_ids, points = state.keyframe_ids, state.poses, state.point_ids, state.positions
        self._latest_points = (pt_ids, points)
        self._poses.update(zip(kf_ids.tolist(), poses))
        if self._culled:  # the redundant keyframes follow their references (in id order: a reference comes first)
            culled = sorted(self._culled)
            for k in culled:
                ref, rel = self._culled[k]
                self._poses[k] = orthonormalised(rel @ self._poses[ref])
            kf_ids = np.concatenate([kf_ids, np.asarray(culled, np.int64)])
            poses = np.concatenate([poses, np.stack([self._poses[k] for k in culled])])
        unit = self._unit_change(kf_ids, poses)
        complete = complete or unit != 1.0
        removed = np.asarray(self.backend.take_removed_points(), dtype=np.int64)
        self._dead.update(removed.tolist())
        self._points.difference_update(removed.tolist())
        if not complete:
            tol = self.config.motion_tolerance * self._scene_depth
            last = self._sent_poses.get(kf_ids)
            moved_k = ~((np.abs(last[:, :3, 3] - poses[:, :3, 3]).max(axis=1) <= tol)
                        & (np.abs(last[:, :3, :3] - poses[:, :3, :3]).max(axis=(1, 2)) <= self.config.motion_tolerance))
            kf_ids, poses = kf_ids[moved_k], poses[moved_k]
            moved_p = ~(np.abs(self._sent_points.get(pt_ids) - points).max(axis=1) <= tol)
            pt_ids, points = pt_ids[moved_p], points[moved_p]
        self._sent_poses.set(kf_ids, poses)
        self._sent_points.set(pt_ids, points)
        return self._update(kf_ids, poses, pt_ids, points, empty_ids(), merged, unit_change=unit, complete=complete,
                            removed=removed, dff=self._changed_readings(), solve_time_s=solve_time_s, **times)

    def _changed_readings(self) -> tuple[DffReading, ...]:
        out = []
        for kf, r in self._readings.items():
            if self._reported.get(kf) != (r.status, r.reason):
                self._reported[kf] = (r.status, r.reason)
                out.append(r)
        return tuple(out)

    def _unit_change(self, kf_ids: np.ndarray, poses: np.ndarray) -> float:
        """The map's scale change since the last update (median ratio of consecutive keyframe baselines), 1.0 when
        below the tolerance."""
        old_poses = self._sent_poses.get(kf_ids)
        common = np.flatnonzero(np.isfinite(old_poses[:, 3, 3]))
        if len(common) < 2:
            return 1.0
        new = camera_centres(poses[common])
        old = camera_centres(old_poses[common])
        d_old = np.linalg.norm(np.diff(old, axis=0), axis=1)
        ok = d_old > 1e-12
        if not np.any(ok):
            return 1.0
        ratio = float(np.median(np.linalg.norm(np.diff(new, axis=0), axis=1)[ok] / d_old[ok]))
        return ratio if abs(math.log(ratio)) > self.config.unit_change_tolerance else 1.0
