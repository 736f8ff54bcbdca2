"""GTSAM mapping back ends: ``IncrementalMapper`` (iSAM2) and ``BatchMapper`` (Levenberg-Marquardt, local windows
and periodic global solves).

Both implement ``tracker.interfaces.Mapper`` and take keyframes one at a time (``ingest``) and optimise when asked
(``solve``), so several queued keyframes can go into one optimisation; ``add_keyframe`` is both. The graph holds
robust (Huber) projection factors (GenericProjectionFactorCal3_S2 on undistorted pixels) and one DFF factor per
reading (``slamscale.factors.reading_depth_factor``: a per-point m-estimator on the depth of each focused point).

Gauge and scale. A prior on the first pose fixes the 6 rigid degrees of freedom; there is no other pose prior and
no scale prior. The 7th gauge freedom (scale) is fixed by DFF factors only. Before the first DFF reading reaches the
graph the problem is scale-free and therefore singular, so the graph holds a *baseline gauge factor*: the distance
between the first two camera centres equals its initial value in map units. It is a pure gauge choice (it constrains
only the null direction, so it biases nothing). When the first DFF factors arrive, the initial values are rescaled
by the readings' closed-form scale (``_metric_start``) and the graph is solved again without the baseline factor
(iSAM2: a new ISAM2 built from every other factor, one batch step; batch: a global solve). From then on the scale of
the map comes from DFF and nowhere else. ``is_metric`` tells which regime the map is in.

Points enter the graph once ``min_observations_per_point`` keyframes observe them (a single view leaves the depth
free); their observations wait until then. DFF factors whose pose or point is not in the graph yet wait too.

Reading-level consistency check: once the map is metric, each new DFF reading is compared with the current map
before its factors enter the graph and rejected as a whole when its implied scale disagrees by more than
``dff_consistency_k`` sigma (``slamscale.dff_gate``; listed in ``rejected_dff``).

A back end that never crashes: GTSAM raises ``IndeterminantLinearSystemException`` (a RuntimeError in Python) when
a variable is not constrained (a point seen along one ray, a keyframe that sees nothing). The update is then
retried without that variable (a point: removed from the graph with its factors, listed in ``removed_point_ids``) or
with it constrained (a pose: a weak prior at its current estimate), up to ``max_recoveries`` times per update; the
graph is rebuilt from the factors kept on the Python side, because a failed ISAM2 update leaves ISAM2 inconsistent.

A graph that stays small (``MapperConfig.active_keyframes``): once more than that many keyframes are in the
optimisation, the oldest ``freeze_every`` of them are *frozen*, with every point that only frozen keyframes see.
Frozen variables keep their last estimate (they stay in the map and in ``state()``) and leave the optimiser; the
factors among frozen variables are dropped; a frozen keyframe that still sees active points stays as a *boundary*
pose held by a tight prior, so the active map keeps the scale and frame the frozen part gave it (ORB-SLAM's local
mapping keeps the same boundary). iSAM2 is rebuilt over the active graph after a freeze. Memory and update time are
then bounded by the window, not by the length of the session; the price is that a later DFF reading or correction
no longer moves the frozen part (there is no loop closure to need it).

Cost. iSAM2 re-linearises only variables that moved more than ``relinearize_threshold`` and re-eliminates only the
affected cliques. Batch LM solves a local window (the last ``local_window`` keyframes and the points they see, the
other keyframes that see those points held by strong priors, as ORB-SLAM's local mapping does) after each update
and the whole graph every ``global_every_n_keyframes`` keyframes, when the map first turns metric and on ``finish``.
"""

from __future__ import annotations

import logging
import math
import re
import time
from dataclasses import dataclass, field
from typing import Sequence

import gtsam
import numpy as np

from slamscale.validate import positive_float
from slamscale.camera import PinholeCamera
from slamscale.dff_gate import DffRejection, DffReadingGate
from slamscale.errors import InvalidInputError, SlamScaleError
from slamscale.factors import (
    DffMetricObservation,
    RobustKernel,
    metres_from_mm,
    pose3_from_cam_from_world,
    reading_depth_factor,
)
from slamscale.stats import HUBER_K
from tracker.interfaces import KeyframeData, MapperState, MapPointData

logger = logging.getLogger(__name__)

_X, _L = ord("x"), ord("l")


def pose_key(keyframe_id: int) -> int:
    return gtsam.symbol("x", int(keyframe_id))


def point_key(point_id: int) -> int:
    return gtsam.symbol("l", int(point_id))


class MappingError(SlamScaleError):
    """The back end could not recover from a degenerate system."""


@dataclass(frozen=True)
class MapperConfig:
    """Shared settings. Sigmas of the first-pose prior are in rad and map units; huber k in sigmas."""

    pixel_sigma_px: float = 1.0
    projection_huber_k: float = HUBER_K
    dff_robust: bool = True
    dff_kernel: RobustKernel = RobustKernel.HUBER
    dff_robust_k: float = HUBER_K
    first_pose_prior_sigma: float = 1e-6
    baseline_gauge_relative_sigma: float = 1e-3
    min_observations_per_point: int = 2
    dff_consistency_check: bool = True
    dff_consistency_k: float = 4.0
    dff_map_scale_rel_sigma: float = 0.02
    dff_max_consecutive_rejections: int = 3
    max_recoveries: int = 20  # degenerate variables removed / constrained per update before giving up
    recovery_pose_sigma: float = 0.05  # weak prior (rad and map units) on a pose found unconstrained
    active_keyframes: int = 0  # 0: every keyframe stays in the optimisation; N: the newest N (module docstring)
    freeze_every: int = 20  # keyframes frozen at once when the active window is full
    fixed_pose_sigma: float = 1e-6  # the prior that holds a frozen keyframe (or point) still where it is seen
    merge_sigma: float = 1e-4  # map units: the tie of two points found to be one

    def __post_init__(self) -> None:
        for name in ("pixel_sigma_px", "projection_huber_k", "dff_robust_k", "first_pose_prior_sigma",
                     "baseline_gauge_relative_sigma", "dff_consistency_k", "dff_map_scale_rel_sigma",
                     "recovery_pose_sigma", "fixed_pose_sigma", "merge_sigma"):
            positive_float(name, getattr(self, name))
        if not isinstance(self.dff_kernel, RobustKernel):
            raise InvalidInputError(f"dff_kernel must be a RobustKernel, got {self.dff_kernel!r}")
        if int(self.min_observations_per_point) < 2:
            raise InvalidInputError(f"min_observations_per_point must be >= 2, got {self.min_observations_per_point}")
        if int(self.active_keyframes) < 0 or int(self.freeze_every) < 1:
            raise InvalidInputError(f"active_keyframes must be >= 0 and freeze_every >= 1, got "
                                    f"{self.active_keyframes}, {self.freeze_every}")
        if int(self.dff_max_consecutive_rejections) < 1:
            raise InvalidInputError(
                f"dff_max_consecutive_rejections must be >= 1, got {self.dff_max_consecutive_rejections}")


@dataclass(frozen=True, eq=False)
class MappingState(MapperState):
    """MapperState plus the DFF bookkeeping of the GTSAM mappers."""

    is_metric: bool = False
    n_dff_factors: int = 0
    n_dff_readings_accepted: int = 0
    n_dff_readings_rejected: int = 0


@dataclass(frozen=True)
class BatchMapperConfig:
    """local_window: keyframes optimised after each update (0: the whole graph every time, the old behaviour);
    global_every_n_keyframes: a whole-graph solve after this many new keyframes (0: only on finish / first DFF)."""

    mapper: MapperConfig = field(default_factory=MapperConfig)
    max_iterations: int = 100  # the whole-graph solves on finish and when the map first turns metric
    periodic_max_iterations: int = 20  # the periodic whole-graph solves (warm-started: a few iterations suffice)
    local_max_iterations: int = 15
    relative_error_tol: float = 1e-9  # the whole-graph solves
    local_relative_error_tol: float = 1e-5  # local windows and periodic solves (warm-started: GTSAM's default)
    absolute_error_tol: float = 1e-12
    lambda_upper_bound: float = 1e12  # gtsam's default 1e5 can give up on the large move when DFF rescales the map
    local_window: int = 10
    global_every_n_keyframes: int = 100

    def __post_init__(self) -> None:
        for name in ("local_window", "global_every_n_keyframes"):
            if int(getattr(self, name)) < 0:
                raise InvalidInputError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class IncrementalMapperConfig:
    """relinearize_threshold: tangent-space magnitude above which iSAM2 re-linearises a variable;
    relinearize_skip: check for re-linearisation every this many updates; extra_updates: additional iSAM2
    iterations after each update (more after the map turns metric; none after the rebuild that follows a freeze)."""

    mapper: MapperConfig = field(default_factory=MapperConfig)
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    extra_updates: int = 1
    extra_updates_after_first_dff: int = 10


def baseline_gauge_factor(key_a: int, key_b: int, baseline: float, sigma: float) -> gtsam.CustomFactor:
    """|centre_b - centre_a| = baseline (map units), for two Pose3 world_from_cam. Translation tangent: dt = R dv."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        pa, pb = values.atPose3(this.keys()[0]), values.atPose3(this.keys()[1])
        diff = pb.translation() - pa.translation()
        norm = float(np.linalg.norm(diff))
        if jacobians is not None:
            unit = diff / norm if norm > 1e-12 else np.zeros(3)
            jacobians[0] = np.hstack([np.zeros(3), -unit @ pa.rotation().matrix()]).reshape(1, 6)
            jacobians[1] = np.hstack([np.zeros(3), unit @ pb.rotation().matrix()]).reshape(1, 6)
        return np.array([norm - baseline])

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [key_a, key_b], error)


def rescaled_values(values: gtsam.Values, ratio: float, anchor_world: np.ndarray) -> gtsam.Values:
    """``values`` (Pose3 world_from_cam under 'x' keys, Point3 otherwise) scaled by ``ratio`` about
    ``anchor_world`` (3,): positions and camera centres move, rotations stay."""
    anchor = np.asarray(anchor_world, dtype=np.float64)
    out = gtsam.Values()
    for key in values.keys():
        if gtsam.Symbol(key).chr() == _X:
            pose = values.atPose3(key)
            out.insert(key, gtsam.Pose3(pose.rotation(), anchor + ratio * (pose.translation() - anchor)))
        else:
            out.insert(key, anchor + ratio * (np.asarray(values.atPoint3(key)) - anchor))
    return out


_NEAR_VARIABLE = re.compile(r"\(Symbol: ([a-zA-Z])(\d+)\)")


def degenerate_variable(exc: BaseException) -> tuple[str, int] | None:
    """('x' | 'l', id) of the variable GTSAM's IndeterminantLinearSystemException names, None for other errors."""
    text = str(exc)
    if "ndeterminant linear system" not in text and "ndeterminate linear system" not in text:
        return None
    m = _NEAR_VARIABLE.search(text)
    return (m.group(1), int(m.group(2))) if m else None


def values_state(values: gtsam.Values) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(keyframe_ids (K,), cam_from_world (K, 4, 4), point_ids (P,), points_world (P, 3)) of a Values holding Pose3
    under 'x' and Point3 under 'l' keys, vectorised (gtsam.utilities.extract*)."""
    keys = np.asarray(values.keys(), dtype=np.uint64)
    chars = (keys >> np.uint64(56)).astype(np.int64)
    index = (keys & np.uint64((1 << 56) - 1)).astype(np.int64)
    kf_ids, pt_ids = index[chars == _X], index[chars == _L]
    poses = np.zeros((len(kf_ids), 4, 4))
    if len(kf_ids):
        flat = gtsam.utilities.extractPose3(values)  # rows: R (row-major, 9) then t (3), world_from_cam, key order
        R = flat[:, :9].reshape(-1, 3, 3)
        t = flat[:, 9:]
        poses[:, :3, :3] = np.swapaxes(R, 1, 2)
        poses[:, :3, 3] = -np.einsum("nji,nj->ni", R, t)
        poses[:, 3, 3] = 1.0
    points = gtsam.utilities.extractPoint3(values).reshape(-1, 3) if len(pt_ids) else np.zeros((0, 3))
    return kf_ids, poses, pt_ids, np.asarray(points, dtype=np.float64)


class _MapperBase:
    """Bookkeeping shared by both mappers: which variables are in the graph, which factors wait, the gate and the
    robust update."""

    def __init__(self, camera: PinholeCamera, config: MapperConfig) -> None:
        if not isinstance(camera, PinholeCamera):
            raise InvalidInputError(f"camera must be a PinholeCamera, got {type(camera).__name__}")
        if camera.has_distortion:
            logger.info("mapper uses undistorted pixels: the camera's distortion coefficients are ignored")
        self._cfg = config
        self._cal = gtsam.Cal3_S2(camera.fx_px, camera.fy_px, 0.0, camera.cx_px, camera.cy_px)
        base = gtsam.noiseModel.Isotropic.Sigma(2, config.pixel_sigma_px)
        self._pixel_noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(config.projection_huber_k), base)
        self._keyframe_order: list[int] = []
        self._keyframe_set: set[int] = set()
        self._point_init: dict[int, np.ndarray] = {}
        self._waiting_obs: dict[int, dict[int, tuple[float, float]]] = {}  # points not in the graph yet
        self._points_in_graph: set[int] = set()
        self._kf_points: dict[int, list[int]] = {}  # keyframe -> points it observes in the graph
        # every factor in the graph (the gauge factors apart), kept to rebuild the graph after a degenerate update
        self._factors: list[gtsam.NonlinearFactor | None] = []
        self._factor_vars: list[tuple[int | None, tuple[int, ...]]] = []  # each factor's (keyframe, points): its keys
        self._point_factors: dict[int, list[int]] = {}  # point -> indices into _factors
        self._pose_factors: dict[int, list[int]] = {}  # keyframe -> indices into _factors
        self._dff_specs: dict[int, tuple[int, tuple[int, ...], float, float]] = {}  # factor index -> (kf, points, depth_m, sigma_m)
        self._prior: gtsam.NonlinearFactor | None = None
        self._baseline: gtsam.NonlinearFactor | None = None
        # (reading number, keyframe_id, point_id, depth_m, sigma_m) waiting for their pose / point to be in the graph
        self._pending_dff: list[tuple[int, int, int, float, float]] = []
        self._n_dff_factors = 0
        self._estimate = gtsam.Values()
        self._update_time_s = 0.0
        self._solved_metric = False  # a solve has included DFF factors: the current estimate is metric
        self._gate = DffReadingGate(config.dff_consistency_k, config.dff_map_scale_rel_sigma,
                                    config.dff_max_consecutive_rejections)
        self._n_accepted_readings = 0
        self._flushed_dff: list[tuple[int, int, float]] = []  # (keyframe_id, point_id, depth_m) not yet solved
        self._removed_points: list[int] = []  # dropped by a recovery, not yet reported
        self._n_recoveries = 0
        self._recoveries_this_solve = 0
        self._scan_parallax_deg = 0.1
        self._constrained_this_solve: set[int] = set()
        self._held_tight_this_solve: set[int] = set()  # poses named twice: held by a tight prior
        self._point_kfs: dict[int, list[int]] = {}  # point -> keyframes with a factor on it
        self._frozen = gtsam.Values()  # frozen variables that left the optimiser (their last estimate)
        self._frozen_kfs: set[int] = set()
        self._frozen_points: set[int] = set()
        self._boundary: set[int] = set()  # frozen keyframes still in the graph, held by a tight prior
        self._frozen_arrays: tuple | None = None  # values_state(self._frozen), cached
        self._needs_rebuild = False
        self._anchored: set[int] = set()  # thawed points, held by a prior (one view determines them)

    # ---- properties -------------------------------------------------------------------------------------------
    @property
    def is_metric(self) -> bool:
        """True once at least one DFF factor is in the graph (the scale then comes from DFF only)."""
        return self._n_dff_factors > 0

    @property
    def estimate_is_metric(self) -> bool:
        """True once a solve has included DFF factors: the current estimate is in metres."""
        return self._solved_metric

    @property
    def n_dff_factors(self) -> int:
        return self._n_dff_factors

    @property
    def rejected_dff(self) -> tuple[DffRejection, ...]:
        """The DFF readings rejected by the reading-level consistency check, in arrival order."""
        return self._gate.rejected

    @property
    def n_keyframes(self) -> int:
        """Keyframes in the optimisation (frozen ones apart)."""
        return len(self._keyframe_order) - len(self._frozen_kfs)

    @property
    def n_points(self) -> int:
        """Points in the optimisation (frozen ones apart)."""
        return len(self._points_in_graph)

    @property
    def n_frozen(self) -> tuple[int, int]:
        """(keyframes, points) frozen so far."""
        return len(self._frozen_kfs), len(self._frozen_points)

    @property
    def n_recoveries(self) -> int:
        """Degenerate variables removed or constrained so far."""
        return self._n_recoveries

    def take_removed_points(self) -> list[int]:
        """Points removed from the graph by recoveries since the last call."""
        out, self._removed_points = self._removed_points, []
        return out

    def observation_counts(self, point_ids) -> np.ndarray:
        """(N,) how many keyframes of the graph see each point (0: not in the graph; frozen points count as seen
        enough)."""
        big = np.iinfo(np.int64).max // 2
        return np.array([big if int(p) in self._frozen_points else len(self._point_kfs.get(int(p), ()))
                         for p in np.asarray(point_ids).reshape(-1)], dtype=np.int64)

    def is_frozen(self, point_ids) -> np.ndarray:
        """(N,) bool: the points are frozen (out of the optimisation, their last estimate kept)."""
        return np.array([int(p) in self._frozen_points for p in np.asarray(point_ids).reshape(-1)], dtype=bool)

    def has_keyframe(self, keyframe_id: int) -> bool:
        return int(keyframe_id) in self._keyframe_set

    def has_point(self, point_id: int) -> bool:
        return int(point_id) in self._points_in_graph

    # ---- values -----------------------------------------------------------------------------------------------
    def _current_values(self) -> gtsam.Values:
        return self._estimate

    def reprojection_errors_px(self) -> np.ndarray:
        """(N,) pixel distances between each projection factor's observation and its point projected with the
        current estimate (the active window's factors; a diagnostic of the camera model, with no ground truth)."""
        vals = self._current_values()
        errors = []
        for factor in self._factors:
            if not isinstance(factor, gtsam.GenericProjectionFactorCal3_S2):
                continue
            pose_key, point_key_ = factor.keys()
            if vals.exists(pose_key) and vals.exists(point_key_):
                camera = gtsam.PinholeCameraCal3_S2(vals.atPose3(pose_key), self._cal)
                try:
                    errors.append(float(np.linalg.norm(camera.project(vals.atPoint3(point_key_)) - factor.measured())))
                except RuntimeError:  # behind the camera (CheiralityException)
                    errors.append(float("inf"))
        return np.asarray(errors, np.float64)

    def point_position(self, pid: int) -> np.ndarray | None:
        """The current estimate of a point (active or frozen), None when it is not in the map."""
        for vals in (self._current_values(), self._frozen):
            if vals.exists(point_key(pid)):
                return np.asarray(vals.atPoint3(point_key(pid)), dtype=np.float64)
        return None

    def _point_value(self, pid: int, new_values: gtsam.Values) -> np.ndarray | None:
        for vals in (new_values, self._current_values(), self._frozen):
            if vals.exists(point_key(pid)):
                return np.asarray(vals.atPoint3(point_key(pid)), dtype=np.float64)
        return self._point_init.get(pid)

    def state(self) -> MappingState:
        """Optimised poses (cam_from_world) and the points in the graph (points still waiting are not included)."""
        kf_ids, poses, pt_ids, points = values_state(self._current_values())
        if self._frozen.size():
            if self._frozen_arrays is None:
                self._frozen_arrays = values_state(self._frozen)
            fk, fp, fi, fx = self._frozen_arrays
            kf_ids, poses = np.concatenate([kf_ids, fk]), np.concatenate([poses, fp])
            pt_ids, points = np.concatenate([pt_ids, fi]), np.concatenate([points, fx])
        return MappingState(kf_ids, poses, pt_ids, points, self._update_time_s, self.is_metric, self._n_dff_factors,
                            self._n_accepted_readings, len(self._gate.rejected))

    # ---- ingest -----------------------------------------------------------------------------------------------
    def _check_reading(self, o: DffMetricObservation, new_values: gtsam.Values) -> list[DffMetricObservation]:
        """The reading-level gate once the current estimate is metric. Returns the readings to accept now."""
        if not (self._cfg.dff_consistency_check and self._solved_metric):
            return [o]
        key = pose_key(o.keyframe_id)
        vals = new_values if new_values.exists(key) else self._current_values()
        if not vals.exists(key):
            logger.info("DFF reading of keyframe %d not checked: its pose is not in the map yet", o.keyframe_id)
            return [o]
        world_from_cam = vals.atPose3(key)
        depths = np.array([float(world_from_cam.transformTo(p)[2]) for p in
                           (self._point_value(pid, new_values) for pid in o.point_ids) if p is not None])
        depths = depths[depths > 0]
        if depths.size < 2:
            logger.info("DFF reading of keyframe %d not checked: %d of its points have a depth in the map",
                        o.keyframe_id, depths.size)
            return [o]
        return self._gate.judge(o, depths)

    def _projection(self, kf_id: int, pid: int, px: tuple[float, float]) -> gtsam.NonlinearFactor:
        return gtsam.GenericProjectionFactorCal3_S2(np.asarray(px, dtype=np.float64), self._pixel_noise,
                                                    pose_key(kf_id), point_key(pid), self._cal, False, False)

    def _keep(self, factor: gtsam.NonlinearFactor, kf_id: int | None, pids: Sequence[int]) -> None:
        """Keep a factor whose keys are exactly keyframe ``kf_id``'s pose (None: no pose) and points ``pids``."""
        index = len(self._factors)
        self._factors.append(factor)
        self._factor_vars.append((None if kf_id is None else int(kf_id), tuple(int(p) for p in pids)))
        if kf_id is not None:
            self._pose_factors.setdefault(int(kf_id), []).append(index)
        for pid in pids:
            self._point_factors.setdefault(int(pid), []).append(index)
            if kf_id is not None and index not in self._dff_specs:
                self._point_kfs.setdefault(int(pid), []).append(int(kf_id))

    def ingest(self, keyframe: KeyframeData, new_points: Sequence[MapPointData] = (),
               metric_observations: Sequence[object] = ()) -> None:
        """Take one keyframe in (no optimisation: ``solve`` does that)."""
        if not isinstance(keyframe, KeyframeData):
            raise InvalidInputError(f"keyframe must be a KeyframeData, got {type(keyframe).__name__}")
        kf = int(keyframe.keyframe_id)
        if kf in self._keyframe_set:
            raise InvalidInputError(f"keyframe {kf} was already added")
        for o in metric_observations:
            if not isinstance(o, DffMetricObservation):
                raise InvalidInputError(
                    f"metric_observations must be DffMetricObservation items (slamscale.focused_plane), got "
                    f"{type(o).__name__}")
        n_before = len(self._factors)
        values = gtsam.Values()
        values.insert(pose_key(kf), pose3_from_cam_from_world(keyframe.cam_from_world))
        if not self._keyframe_order:
            noise = gtsam.noiseModel.Isotropic.Sigma(6, self._cfg.first_pose_prior_sigma)
            self._prior = gtsam.PriorFactorPose3(pose_key(kf), values.atPose3(pose_key(kf)), noise)
        self._keyframe_order.append(kf)
        self._keyframe_set.add(kf)
        for p in new_points:
            pid = int(p.point_id)
            pos = np.asarray(p.position_world, dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(pos)):
                raise InvalidInputError(f"map point {pid} position is not finite: {pos}")
            if pid in self._points_in_graph or pid in self._frozen_points:
                continue
            self._point_init.setdefault(pid, pos)
            for okf, px in (p.observations or {}).items():
                if int(okf) in self._keyframe_set and int(okf) not in self._frozen_kfs:
                    self._waiting_obs.setdefault(pid, {})[int(okf)] = (float(px[0]), float(px[1]))
        seen = self._observe(kf, keyframe.observations, values)
        touched = set(int(p) for p in keyframe.observations) | {int(p.point_id) for p in new_points}
        for pid in sorted(touched - self._points_in_graph):
            obs = self._waiting_obs.get(pid, {})
            if pid in self._point_init and len(obs) >= self._cfg.min_observations_per_point:
                self._points_in_graph.add(pid)
                values.insert(point_key(pid), self._point_init.pop(pid))
                for okf, xy in self._waiting_obs.pop(pid).items():
                    if okf in self._frozen_kfs:
                        continue
                    self._keep(self._projection(okf, pid, xy), okf, (pid,))
                    self._kf_points.setdefault(okf, []).append(pid)
        self._kf_points.setdefault(kf, []).extend(seen)
        for dup, kept in keyframe.merged_points.items():
            self._merge(int(dup), int(kept), values)
        accepted = [a for o in metric_observations for a in self._check_reading(o, values)]
        for o in accepted:
            self._n_accepted_readings += 1
            sigma_m = metres_from_mm(o.factor_sigma_mm)
            self._pending_dff.extend((self._n_accepted_readings, o.keyframe_id, pid, metres_from_mm(o.distance_mm),
                                      sigma_m) for pid in o.point_ids)
        self._flush_dff()
        self._new_values_from_ingest(values, n_before)

    def _observe(self, kf: int, observations, values: gtsam.Values) -> list[int]:
        """Projection factors of keyframe ``kf`` on the points of ``observations`` (id -> pixel) that are in the
        graph (a frozen one is thawed first); the others' observations wait. Returns the points observed now."""
        seen: list[int] = []
        for pid, px in observations.items():
            pid = int(pid)
            xy = (float(px[0]), float(px[1]))
            if pid in self._frozen_points:
                self._thaw(pid, values)  # seen again: back in the graph, held where the frozen map has it
            if pid in self._points_in_graph:
                self._keep(self._projection(kf, pid, xy), kf, (pid,))
                seen.append(pid)
            else:
                self._waiting_obs.setdefault(pid, {})[kf] = xy
        return seen

    def add_observations(self, keyframe_id: int, observations) -> None:
        """Observations of a keyframe already in the graph (and not frozen), found after it was added; a point it
        already observes is left as it is. Optimised with the next ``solve``."""
        kf = int(keyframe_id)
        if kf not in self._keyframe_set or kf in self._frozen_kfs:
            return
        already = set(self._kf_points.get(kf, ()))
        observations = {int(p): xy for p, xy in observations.items() if int(p) not in already}
        values = gtsam.Values()
        self._kf_points.setdefault(kf, []).extend(self._observe(kf, observations, values))
        self._add_values(values)

    def _add_values(self, values: gtsam.Values) -> None:
        """New variables (thawed points) for the next solve."""
        self._estimate.insert(values)

    def _thaw(self, pid: int, values: gtsam.Values) -> None:
        """A frozen point seen again re-enters the optimisation at its frozen estimate, held there by a tight prior
        (``fixed_pose_sigma``): the frozen map anchors the keyframes that see it again (it freezes again with
        them)."""
        key = point_key(pid)
        X = self._frozen.atPoint3(key)
        self._frozen.erase(key)
        self._frozen_arrays = None
        self._frozen_points.discard(pid)
        self._points_in_graph.add(pid)
        self._anchored.add(pid)
        values.insert(key, X)
        noise = gtsam.noiseModel.Isotropic.Sigma(3, self._cfg.fixed_pose_sigma)
        self._keep(gtsam.PriorFactorPoint3(key, X, noise), None, (pid,))

    def _merge(self, dup: int, kept: int, values: gtsam.Values) -> None:
        """Two points the tracker found to be one: tied by a zero-length BetweenFactorPoint3 (``merge_sigma``, in
        map units) when both are in the graph (a frozen one is thawed first); a duplicate whose observations still
        wait gives them to the point it duplicates; a frozen duplicate is left frozen."""
        if dup in self._frozen_points:
            return  # it keeps its frozen estimate and takes no new observation (the tracker follows ``kept``)
        if kept in self._frozen_points:
            self._thaw(kept, values)
        if kept not in self._points_in_graph:
            return
        if dup in self._points_in_graph:
            noise = gtsam.noiseModel.Isotropic.Sigma(3, self._cfg.merge_sigma)
            self._keep(gtsam.BetweenFactorPoint3(point_key(dup), point_key(kept), np.zeros(3), noise), None,
                       (dup, kept))
            return
        waiting = self._waiting_obs.pop(dup, {})
        self._point_init.pop(dup, None)
        seen_by = set(self._point_kfs.get(kept, ()))
        for okf, xy in waiting.items():
            if okf not in seen_by and okf not in self._frozen_kfs and okf in self._keyframe_set:
                self._keep(self._projection(okf, kept, xy), okf, (kept,))
                self._kf_points.setdefault(okf, []).append(kept)

    def _flush_dff(self) -> None:
        """DFF items whose pose and point are in the graph become one factor per reading."""
        ready: dict[int, list] = {}
        still = []
        for item in self._pending_dff:
            _, okf, pid, depth_m, _ = item
            if okf in self._keyframe_set and pid in self._points_in_graph:
                self._flushed_dff.append((okf, pid, depth_m))
                ready.setdefault(item[0], []).append(item)
            else:
                still.append(item)
        self._pending_dff = still
        for items in ready.values():
            self._add_dff_factor(items[0][1], tuple(it[2] for it in items), items[0][3], items[0][4])
            self._n_dff_factors += 1

    def _add_dff_factor(self, kf: int, pids: tuple[int, ...], depth_m: float, sigma_m: float) -> None:
        kernel = self._cfg.dff_kernel if self._cfg.dff_robust else None
        factor = reading_depth_factor(pose_key(kf), [point_key(p) for p in pids], depth_m, sigma_m, kernel,
                                      self._cfg.dff_robust_k)
        self._dff_specs[len(self._factors)] = (kf, pids, depth_m, sigma_m)
        self._keep(factor, kf, pids)

    def _new_values_from_ingest(self, values: gtsam.Values, first_new_factor: int) -> None:
        raise NotImplementedError

    def add_keyframe(self, keyframe: KeyframeData, new_points: Sequence[MapPointData] = (),
                     metric_observations: Sequence[object] = ()) -> MappingState:
        """``ingest`` then ``solve``; returns the state."""
        self.ingest(keyframe, new_points, metric_observations)
        self.solve()
        return self.state()

    def solve(self) -> None:
        raise NotImplementedError

    # ---- gauge ------------------------------------------------------------------------------------------------
    def _metric_start(self, values: gtsam.Values) -> gtsam.Values:
        """``values`` rescaled about the first camera centre by the closed-form scale of the DFF factors just
        flushed (median of u / current depth), so that the first metric solve starts near its solution instead of
        making the whole map travel (a large move can push points behind cameras: an indeterminate system)."""
        ratios = []
        for kf, pid, depth_m in self._flushed_dff:
            if values.exists(pose_key(kf)) and values.exists(point_key(pid)):
                z = float(values.atPose3(pose_key(kf)).transformTo(values.atPoint3(point_key(pid)))[2])
                if z > 0:
                    ratios.append(depth_m / z)
        self._flushed_dff = []
        if not ratios:
            return values
        ratio = float(np.median(ratios))
        logger.info("first DFF: rescaling the initial values by %.4f before the first metric solve", ratio)
        first = pose_key(self._keyframe_order[0])
        anchor = (values if values.exists(first) else self._frozen).atPose3(first).translation()
        if self._frozen.size():
            self._frozen = rescaled_values(self._frozen, ratio, anchor)
            self._frozen_arrays = None
        return rescaled_values(values, ratio, anchor)

    def _maybe_baseline(self, values: gtsam.Values) -> gtsam.NonlinearFactor | None:
        """The baseline gauge factor, made once two poses exist and while the map is not metric."""
        if self._baseline is not None or self.is_metric or len(self._keyframe_order) < 2:
            return None
        a, b = self._keyframe_order[0], self._keyframe_order[1]
        pa, pb = values.atPose3(pose_key(a)), values.atPose3(pose_key(b))
        baseline = float(np.linalg.norm(pb.translation() - pa.translation()))
        if baseline <= 1e-12:
            raise InvalidInputError(f"keyframes {a} and {b} have the same camera centre: no baseline to fix the gauge")
        self._baseline = baseline_gauge_factor(pose_key(a), pose_key(b), baseline,
                                               baseline * self._cfg.baseline_gauge_relative_sigma)
        return self._baseline

    def _gauge_factors(self, values: gtsam.Values | None = None) -> list:
        """The first-pose prior and (before the map is metric) the baseline gauge, while their keyframes are
        active; a tight prior on every boundary keyframe where ``values`` (default: the current estimate) has it."""
        out = []
        if self._prior is not None and not self._frozen_kfs.intersection(self._keyframe_order[:1]):
            out.append(self._prior)
        if self._baseline is not None and not self.is_metric and not self._frozen_kfs.intersection(
                self._keyframe_order[:2]):
            out.append(self._baseline)
        if self._boundary:
            noise = gtsam.noiseModel.Isotropic.Sigma(6, self._cfg.fixed_pose_sigma)
            values = self._current_values() if values is None else values
            out.extend(gtsam.PriorFactorPose3(pose_key(k), values.atPose3(pose_key(k)), noise)
                       for k in sorted(self._boundary))
        return out

    # ---- freezing ---------------------------------------------------------------------------------------------
    def _freeze_old(self) -> bool:
        """Freeze the oldest keyframes beyond ``active_keyframes`` (module docstring); True when something froze
        (the optimiser must then be rebuilt over the active graph)."""
        cfg = self._cfg
        if not cfg.active_keyframes:
            return False
        active = [k for k in self._keyframe_order if k not in self._frozen_kfs]
        if len(active) < int(cfg.active_keyframes) + int(cfg.freeze_every):
            return False
        values = self._current_values()
        newly = active[:len(active) - int(cfg.active_keyframes)]
        if any(not values.exists(pose_key(k)) for k in newly):
            return False  # not solved yet: freeze after the next solve
        self._frozen_kfs.update(newly)
        candidates = {p for k in newly for p in self._kf_points.pop(k, ())}
        points = [p for p in sorted(candidates) if p in self._points_in_graph
                  and all(k in self._frozen_kfs for k in self._point_kfs.get(p, ()))]
        for p in points:
            self._frozen.insert(point_key(p), values.atPoint3(point_key(p)))
            self._frozen_points.add(p)
            self._anchored.discard(p)
            self._points_in_graph.discard(p)
            self._point_kfs.pop(p, None)
        self._compact()
        # a frozen keyframe still seen by an active point stays, held, at the boundary; the others leave
        used = {kf for f, (kf, _) in zip(self._factors, self._factor_vars) if f is not None and kf is not None}
        self._boundary = {k for k in self._frozen_kfs if k in used}
        gone = [k for k in self._frozen_kfs if k not in self._boundary and values.exists(pose_key(k))]
        kept = gtsam.Values(values)  # without the keyframes that left and the points frozen now
        for k in gone:
            self._frozen.insert(pose_key(k), values.atPose3(pose_key(k)))
            kept.erase(pose_key(k))
        for p in points:
            kept.erase(point_key(p))
        self._set_active_values(kept)
        self._pending_dff = [d for d in self._pending_dff if d[1] not in self._frozen_kfs]
        self._frozen_arrays = None
        logger.info("froze %d keyframes and %d points (%d boundary keyframes; %d keyframes, %d points active)",
                    len(newly), len(points), len(self._boundary), self.n_keyframes, self.n_points)
        return True

    def _compact(self) -> None:
        """Drop the factors that touch no active point and re-index the rest."""
        keep: list[int] = []
        for i, (f, (kf, pts)) in enumerate(zip(self._factors, self._factor_vars)):
            if f is None:
                continue
            if pts and any(p in self._frozen_points for p in pts):
                spec = self._dff_specs.get(i)
                if spec is not None and any(p in self._points_in_graph for p in pts):
                    keep.append(i)  # a DFF factor with active points left: rebuilt over them below
                    continue
                continue  # (a reading on frozen points only still counts: its scale is in the frozen map)
            if not pts and (kf is None or kf in self._frozen_kfs):
                continue  # a recovery prior on a frozen keyframe
            keep.append(i)
        old_specs, old_factors, old_vars = self._dff_specs, self._factors, self._factor_vars
        self._factors, self._factor_vars, self._dff_specs = [], [], {}
        self._point_factors, self._pose_factors = {}, {}
        self._point_kfs = {}
        for i in keep:
            f, (kf, pts) = old_factors[i], old_vars[i]
            spec = old_specs.get(i)
            if spec is not None:
                rest = tuple(p for p in spec[1] if p in self._points_in_graph)
                if len(rest) != len(spec[1]):
                    self._add_dff_factor(spec[0], rest, spec[2], spec[3])
                    continue
                self._dff_specs[len(self._factors)] = spec
            self._keep(f, kf, pts)

    def _set_active_values(self, values: gtsam.Values) -> None:
        self._estimate = values

    # ---- recovery ---------------------------------------------------------------------------------------------
    def _recover(self, exc: BaseException, values: gtsam.Values) -> gtsam.Values:
        """Remove (point) or constrain (pose) the variable ``exc`` names; returns ``values`` without the removed
        points. A point removed also removes every other point the graph cannot determine (``_weak_points``, with a
        parallax limit that doubles each time within an update), so that one rebuild mends what would otherwise
        take one failed update each. A pose named
        again after its weak prior is held by a tight one. Raises MappingError when the error is not a degenerate
        system or recoveries are exhausted."""
        bad = degenerate_variable(exc)
        if bad is None:
            raise exc
        self._n_recoveries += 1
        self._recoveries_this_solve += 1
        if self._recoveries_this_solve > self._cfg.max_recoveries:
            raise MappingError(f"the graph stays degenerate after {self._recoveries_this_solve} recoveries in one "
                               f"update: {str(exc).splitlines()[0]} {bad[0]}{bad[1]}") from None
        kind, ident = bad
        if kind == "l" and ident in self._points_in_graph:
            # every point named also removes the points the graph cannot determine; a point named after a scan
            # means the scan was too lenient: the next one asks for twice the parallax (at most 2 degrees)
            doomed = {ident} | set(self._weak_points(values, self._scan_parallax_deg))
            self._scan_parallax_deg = min(2.0, 2.0 * self._scan_parallax_deg)
            logger.warning("indeterminate system near point %d: removing it%s from the graph", ident,
                           f" and {len(doomed) - 1} other undetermined points" if len(doomed) > 1 else "")
            for pid in doomed:
                self._remove_point(pid)
            keys = {point_key(p) for p in doomed}
            out = gtsam.Values()
            for key in values.keys():
                if key not in keys:
                    out.insert(key, values.atPose3(key) if gtsam.Symbol(key).chr() == _X else values.atPoint3(key))
            return out
        if kind == "x" and values.exists(pose_key(ident)):
            if ident in self._held_tight_this_solve:
                # named again with its pose held tight: the freedom is not its own but that of the keyframes it is
                # tied to by its points (an island of the graph, free in scale): those are held instead
                sharing = sorted(k for k in self._sharing_keyframes(ident)
                                 if k not in self._constrained_this_solve and values.exists(pose_key(k)))
                if not sharing:
                    raise MappingError(f"indeterminate system near keyframe {ident}, which is held, and nothing it "
                                       "shares points with is free") from None
                logger.warning("indeterminate system near keyframe %d again: holding the %d keyframe(s) it shares "
                               "points with (%s) with a weak prior", ident, len(sharing),
                               ", ".join(map(str, sharing[:5])))
                for k in sharing:
                    self._constrained_this_solve.add(k)
                    self._keep(gtsam.PriorFactorPose3(pose_key(k), values.atPose3(pose_key(k)), gtsam.noiseModel.
                                                      Isotropic.Sigma(6, self._cfg.recovery_pose_sigma)), k, ())
                return values
            again = ident in self._constrained_this_solve
            self._constrained_this_solve.add(ident)
            if again:
                self._held_tight_this_solve.add(ident)
            sigma = self._cfg.fixed_pose_sigma if again else self._cfg.recovery_pose_sigma
            logger.warning("indeterminate system near keyframe %d: holding its pose with a %s prior", ident,
                           "tight" if again else "weak")
            noise = gtsam.noiseModel.Isotropic.Sigma(6, sigma)
            self._keep(gtsam.PriorFactorPose3(pose_key(ident), values.atPose3(pose_key(ident)), noise), ident, ())
            return values
        raise MappingError(f"indeterminate system near a variable that is not in the graph: {exc}") from None

    def _new_solve(self) -> None:
        self._recoveries_this_solve = 0
        self._scan_parallax_deg = 0.1
        self._constrained_this_solve = set()
        self._held_tight_this_solve = set()

    def _sharing_keyframes(self, kf: int) -> set[int]:
        """The other keyframes with a factor on a point that keyframe ``kf`` observes."""
        out: set[int] = set()
        for i in self._pose_factors.get(int(kf), ()):
            factor = self._factors[i]
            if factor is None:
                continue
            for key in factor.keys():
                symbol = gtsam.Symbol(key)
                if symbol.chr() == _L:
                    out.update(self._point_kfs.get(int(symbol.index()), ()))
        out.discard(int(kf))
        return out

    def _weak_points(self, values: gtsam.Values, min_parallax_deg: float = 0.1) -> list[int]:
        """Points of the graph it cannot determine: seen by fewer than two keyframes, or whose viewing rays meet at
        less than ``min_parallax_deg`` (a point at the depth the rays leave free)."""
        out = []
        cos_limit = math.cos(math.radians(min_parallax_deg))
        for pid in self._points_in_graph:
            if pid in self._anchored:
                continue  # held by its prior
            kfs = sorted(set(self._point_kfs.get(pid, ())))
            if len(kfs) < 2:
                out.append(pid)
                continue
            if not values.exists(point_key(pid)):
                continue
            X = np.asarray(values.atPoint3(point_key(pid)))
            rays = np.array([X - values.atPose3(pose_key(k)).translation() for k in kfs if values.exists(pose_key(k))])
            if len(rays) < 2:
                out.append(pid)
                continue
            rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-300)
            if float(np.min(rays @ rays.T)) > cos_limit:
                out.append(pid)
        return out

    def _remove_point(self, pid: int) -> None:
        """Drop a point and its factors; a DFF factor over it is rebuilt over its other points."""
        self._points_in_graph.discard(pid)
        self._anchored.discard(pid)
        self._removed_points.append(pid)
        self._point_kfs.pop(pid, None)
        for index in self._point_factors.pop(pid, []):
            self._factors[index] = None
            spec = self._dff_specs.pop(index, None)
            if spec is not None:
                kf, pids, depth_m, sigma_m = spec
                rest = tuple(p for p in pids if p != pid and p in self._points_in_graph)
                if rest:
                    self._add_dff_factor(kf, rest, depth_m, sigma_m)
                else:
                    self._n_dff_factors -= 1

    def _live_factors(self) -> list:
        return [f for f in self._factors if f is not None]


class BatchMapper(_MapperBase):
    """Levenberg-Marquardt: a local window after each update, the whole graph periodically and on ``finish``."""

    def __init__(self, camera: PinholeCamera, config: BatchMapperConfig = BatchMapperConfig()) -> None:
        super().__init__(camera, config.mapper)
        self._batch_cfg = config
        self._since_global = 0
        self._need_global = False
        self.last_error: float = math.nan
        self.last_iterations = 0  # LM iterations of the last solve (local window or whole graph)

    def _new_values_from_ingest(self, values: gtsam.Values, first_new_factor: int) -> None:
        self._estimate.insert(values)
        if self.is_metric and not self._solved_metric and self._flushed_dff:
            self._estimate = self._metric_start(self._estimate)
            self._need_global = True
        self._flushed_dff = []
        self._maybe_baseline(self._estimate)
        self._since_global += 1

    def solve(self) -> None:
        start = time.perf_counter()
        self._new_solve()
        self._freeze_old()
        if len(self._keyframe_order) >= 2:
            cfg = self._batch_cfg
            every = int(cfg.global_every_n_keyframes)
            if self._need_global or int(cfg.local_window) == 0 or len(self._keyframe_order) <= int(cfg.local_window) + 2:
                self._solve_global()
            elif every and self._since_global >= every:
                self._solve_global(cfg.periodic_max_iterations, cfg.local_relative_error_tol)
            else:
                self._solve_local()
        self._update_time_s = time.perf_counter() - start

    def optimize(self) -> MappingState:
        """A whole-graph solve now (warm-started); ``update_time_s`` is its duration."""
        start = time.perf_counter()
        self._new_solve()
        if len(self._keyframe_order) >= 2:
            self._solve_global()
        self._update_time_s = time.perf_counter() - start
        return self.state()

    finish = optimize

    def _params(self, iterations: int, relative_error_tol: float) -> gtsam.LevenbergMarquardtParams:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(iterations))
        params.setRelativeErrorTol(relative_error_tol)
        params.setAbsoluteErrorTol(self._batch_cfg.absolute_error_tol)
        params.setlambdaUpperBound(self._batch_cfg.lambda_upper_bound)
        return params

    def _optimise(self, build, iterations: int, relative_error_tol: float | None = None) -> None:
        """Run LM on the graph ``build()`` gives over ``self._estimate`` (sub)values, recovering from degenerate
        variables; writes the result into ``self._estimate``."""
        while True:
            graph, values = build()
            try:
                tol = self._batch_cfg.relative_error_tol if relative_error_tol is None else relative_error_tol
                optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, self._params(iterations, tol))
                result = optimizer.optimize()
                self.last_iterations = optimizer.iterations()
            except RuntimeError as exc:
                self._estimate = self._recover(exc, self._estimate)
                continue
            self.last_error = graph.error(result)
            self._estimate.update(result)
            return

    def _solve_global(self, max_iterations: int | None = None, relative_error_tol: float | None = None) -> None:
        def build():
            graph = gtsam.NonlinearFactorGraph()
            for f in self._gauge_factors() + self._live_factors():
                graph.add(f)
            return graph, self._estimate
        self._optimise(build, self._batch_cfg.max_iterations if max_iterations is None else max_iterations,
                       relative_error_tol)
        self._solved_metric = self.is_metric
        self._need_global = False
        self._since_global = 0

    def _solve_local(self) -> None:
        window = self._keyframe_order[-int(self._batch_cfg.local_window):]
        fixed_sigma = gtsam.noiseModel.Isotropic.Sigma(6, self._cfg.fixed_pose_sigma)

        def build():
            local_points = {p for kf in window for p in self._kf_points.get(kf, ()) if p in self._points_in_graph}
            index = sorted({i for p in local_points for i in self._point_factors.get(p, ())}
                           | {i for kf in window for i in self._pose_factors.get(kf, ())})
            graph = gtsam.NonlinearFactorGraph()
            values = gtsam.Values()
            poses: set[int] = set(window)
            for i in index:
                f = self._factors[i]
                if f is None:
                    continue
                keys = list(f.keys())
                if any(gtsam.Symbol(k).chr() == _L and gtsam.Symbol(k).index() not in local_points for k in keys):
                    continue  # a DFF factor reaching outside the window's points
                graph.add(f)
                poses.update(gtsam.Symbol(k).index() for k in keys if gtsam.Symbol(k).chr() == _X)
            for kf in poses:
                values.insert(pose_key(kf), self._estimate.atPose3(pose_key(kf)))
                if kf not in window:  # held where it is
                    graph.add(gtsam.PriorFactorPose3(pose_key(kf), self._estimate.atPose3(pose_key(kf)), fixed_sigma))
            for g in self._gauge_factors():
                if all(values.exists(k) for k in g.keys()):
                    graph.add(g)
            for p in local_points:
                values.insert(point_key(p), self._estimate.atPoint3(point_key(p)))
            return graph, values
        self._optimise(build, self._batch_cfg.local_max_iterations, self._batch_cfg.local_relative_error_tol)


class IncrementalMapper(_MapperBase):
    """iSAM2, updated once per ``solve`` with every keyframe ingested since; rebuilt (one batch step) when the map
    first turns metric and after a degenerate update."""

    def __init__(self, camera: PinholeCamera, config: IncrementalMapperConfig = IncrementalMapperConfig()) -> None:
        super().__init__(camera, config.mapper)
        self._inc_cfg = config
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(positive_float("relinearize_threshold", config.relinearize_threshold))
        params.relinearizeSkip = int(config.relinearize_skip)
        self._isam_params = params
        self._isam = gtsam.ISAM2(params)
        self._in_isam = 0  # factors of self._factors already in ISAM2 (they are appended in order)
        self._baseline_in_isam = False
        self._pending_values = gtsam.Values()

    def _current_values(self) -> gtsam.Values:
        if self._estimate.size() == 0:
            return self._pending_values
        return self._estimate

    def _new_values_from_ingest(self, values: gtsam.Values, first_new_factor: int) -> None:
        self._pending_values.insert(values)

    def _add_values(self, values: gtsam.Values) -> None:
        self._pending_values.insert(values)

    def finish(self) -> MappingState:
        return self.state()

    def solve(self) -> None:
        start = time.perf_counter()
        self._new_solve()
        if len(self._keyframe_order) < 2 or (self._pending_values.size() == 0 and self._in_isam == len(self._factors)):
            self._update_time_s = time.perf_counter() - start
            return
        first_metric = self.is_metric and not self._solved_metric
        froze = self._freeze_old()
        merged = gtsam.Values(self._estimate)
        merged.insert(self._pending_values)
        self._maybe_baseline(merged)
        rebuild = first_metric or froze or self._isam.size() == 0
        values = self._metric_start(merged) if first_metric else merged
        # a rebuild after a freeze starts from the converged estimate: its own Gauss-Newton step is enough (the extra
        # iteration cost 26-160 ms more there on the 300 s session, inside the mapper's longest silence)
        extra = (self._inc_cfg.extra_updates_after_first_dff if first_metric
                 else 0 if froze else self._inc_cfg.extra_updates)
        while True:
            try:
                if rebuild:
                    self._rebuild(values)
                else:
                    self._incremental_update()
                for _ in range(int(extra)):
                    self._isam.update()
                self._estimate = self._isam.calculateEstimate()
                break
            except RuntimeError as exc:
                values = self._recover(exc, values if rebuild else self._merged_after_failure())
                self._pending_values = gtsam.Values()
                rebuild = True
        self._pending_values = gtsam.Values()
        self._solved_metric = self.is_metric
        self._flushed_dff = []
        self._update_time_s = time.perf_counter() - start

    def _merged_after_failure(self) -> gtsam.Values:
        merged = gtsam.Values(self._estimate)
        merged.insert(self._pending_values)
        return merged

    def _incremental_update(self) -> None:
        graph = gtsam.NonlinearFactorGraph()
        for f in self._factors[self._in_isam:]:
            if f is not None:
                graph.add(f)
        if self._baseline is not None and not self._baseline_in_isam and not self.is_metric:
            graph.add(self._baseline)
        self._isam.update(graph, self._pending_values)
        self._in_isam = len(self._factors)
        self._baseline_in_isam = self._baseline_in_isam or (self._baseline is not None and not self.is_metric)

    def _rebuild(self, values: gtsam.Values) -> None:
        """A new ISAM2 from every live factor (the baseline gauge only while not metric) and ``values``."""
        graph = gtsam.NonlinearFactorGraph()
        for f in self._gauge_factors(values) + self._live_factors():
            graph.add(f)
        isam = gtsam.ISAM2(self._isam_params)
        isam.update(graph, values)
        self._isam = isam
        self._in_isam = len(self._factors)
        self._baseline_in_isam = not self.is_metric and self._baseline is not None


class NoOptimisationMapper(_MapperBase):
    """Keeps the initial estimates as they are (no GTSAM solve): for the tracker alone, and after a mapper failure
    (``seed``: started from the map as the tracker holds it, in its unit)."""

    _metric = False

    def seed(self, keyframe_poses: dict[int, np.ndarray], point_ids: np.ndarray, points_world: np.ndarray,
             is_metric: bool) -> None:
        """Start from existing keyframes (cam_from_world) and points instead of an empty map; ``is_metric``: whether
        their unit is metres (it stays so: nothing here rescales the map)."""
        if self._keyframe_order:
            raise InvalidInputError("seed a mapper before its first keyframe")
        for kf, pose in keyframe_poses.items():
            self._estimate.insert(pose_key(int(kf)), pose3_from_cam_from_world(pose))
            self._keyframe_order.append(int(kf))
            self._keyframe_set.add(int(kf))
        points = np.asarray(points_world, np.float64).reshape(-1, 3)
        for pid, X in zip(np.asarray(point_ids, np.int64).tolist(), points):
            self._estimate.insert(point_key(pid), gtsam.Point3(*X))
            self._points_in_graph.add(pid)
        self._metric = bool(is_metric)

    def _new_values_from_ingest(self, values: gtsam.Values, first_new_factor: int) -> None:
        self._estimate.insert(values)
        self._flushed_dff = []
        self._factors = [None] * len(self._factors)  # nothing is ever solved: keep no factors

    def solve(self) -> None:
        self._update_time_s = 0.0

    def finish(self) -> MappingState:
        return self.state()

    @property
    def is_metric(self) -> bool:
        return self._metric
