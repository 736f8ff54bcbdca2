"""GTSAM mapping back ends: ``BatchMapper`` (Levenberg-Marquardt over everything) and ``IncrementalMapper`` (iSAM2).

Both implement ``tracker.interfaces.Mapper``. The graph holds robust (Huber) projection factors
(GenericProjectionFactorCal3_S2 on undistorted pixels) and DFF depth factors: the per-point depth error of
``slamscale.factors.focused_depth_error``, one factor per reading with a per-point m-estimator
(``tracker.dff_gate.reading_depth_factor``: same cost as one ``focused_depth_factor`` per point, far cheaper in GTSAM's
optimisers, which copy the Values for every Python factor).

Gauge and scale. A prior on the first pose fixes the 6 rigid degrees of freedom; there is no other pose prior and
no scale prior. The 7th gauge freedom (scale) is fixed by DFF depth factors only. Before the first DFF observation
reaches the graph the problem is scale-free and therefore singular, so the graph holds a *baseline gauge factor*:
the distance between the first two camera centres equals its initial value in map units. It is a pure gauge choice
(it constrains only the null direction, so it biases nothing) and it is removed (iSAM2: ``removeFactorIndices``;
batch: left out of the rebuilt graph) in the same update that adds the first DFF factor. From then on the scale of
the map comes from DFF and nowhere else. ``is_metric`` tells which regime the map is in.

Points enter the graph once ``min_observations_per_point`` keyframes observe them (a single view leaves the depth
free). The Mapper protocol passes only the new keyframe's observations; a ``MapPointData`` that carries an
``observations`` mapping (keyframe_id -> (x_px, y_px)) is also accepted, to pass the older keyframe's view of a newly
triangulated point. DFF factors whose pose or point is not in the graph yet wait until they are.

Local windowing (PTAM's local BA) is not needed with iSAM2: it only re-linearises variables whose update exceeds
``relinearize_threshold`` and only re-eliminates the affected part of the Bayes tree, so the cost per keyframe stays
local except when the scale changes (the first DFF observation moves every variable).

Reading-level consistency check: once the map is metric, each new DFF reading is compared with the current map
before its factors enter the graph and rejected as a whole when its implied scale disagrees by more than
``dff_consistency_k`` sigma (``tracker.dff_gate``; logged, listed in ``rejected_dff``, counted in ``MappingState``); the
per-point Huber kernel only bounds each point's pull. The first DFF reading rescales the initial values before the
first metric solve (``_metric_start``), so the solver does not have to move the whole map.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import gtsam
import numpy as np

from slamscale._validate import positive_float
from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from slamscale.factors import (
    DffMetricObservation,
    cam_from_world_from_pose3,
    metres_from_mm,
    pose3_from_cam_from_world,
)
from tracker.dff_gate import DffRejection, DffReadingGate, reading_depth_factor, rescaled_values
from tracker.interfaces import KeyframeData, MapperState, MapPointData

logger = logging.getLogger(__name__)


def pose_key(keyframe_id: int) -> int:
    return gtsam.symbol("x", int(keyframe_id))


def point_key(point_id: int) -> int:
    return gtsam.symbol("l", int(point_id))


@dataclass(frozen=True)
class MapperConfig:
    """Shared settings. Sigmas of the first-pose prior are in rad and map units; huber k in sigmas."""

    pixel_sigma_px: float = 1.0
    projection_huber_k: float = 1.345
    dff_robust: bool = True
    dff_kernel: str = "huber"
    dff_robust_k: float = 1.345
    first_pose_prior_sigma: float = 1e-6
    baseline_gauge_relative_sigma: float = 1e-3
    min_observations_per_point: int = 2
    dff_consistency_check: bool = True
    dff_consistency_k: float = 4.0
    dff_map_scale_rel_sigma: float = 0.02
    dff_max_consecutive_rejections: int = 3

    def __post_init__(self) -> None:
        for name in ("pixel_sigma_px", "projection_huber_k", "dff_robust_k", "first_pose_prior_sigma",
                     "baseline_gauge_relative_sigma", "dff_consistency_k", "dff_map_scale_rel_sigma"):
            positive_float(name, getattr(self, name))
        if self.dff_kernel not in ("huber", "cauchy"):
            raise InvalidInputError(f"dff_kernel must be 'huber' or 'cauchy', got {self.dff_kernel!r}")
        if int(self.min_observations_per_point) < 2:
            raise InvalidInputError(f"min_observations_per_point must be >= 2, got {self.min_observations_per_point}")
        if int(self.dff_max_consecutive_rejections) < 1:
            raise InvalidInputError(
                f"dff_max_consecutive_rejections must be >= 1, got {self.dff_max_consecutive_rejections}")


@dataclass(frozen=True)
class MappingState(MapperState):
    """MapperState plus the DFF bookkeeping of the GTSAM mappers."""

    is_metric: bool = False
    n_dff_factors: int = 0
    n_dff_readings_accepted: int = 0
    n_dff_readings_rejected: int = 0


@dataclass(frozen=True)
class BatchMapperConfig:
    mapper: MapperConfig = field(default_factory=MapperConfig)
    max_iterations: int = 100
    relative_error_tol: float = 1e-9
    absolute_error_tol: float = 1e-12
    lambda_upper_bound: float = 1e12  # gtsam's default 1e5 can give up on the large move when DFF rescales the map
    solve_every_n_keyframes: int = 1  # > 1: add_keyframe solves only every n-th keyframe (call optimize() at will)

    def __post_init__(self) -> None:
        if int(self.solve_every_n_keyframes) < 1:
            raise InvalidInputError(f"solve_every_n_keyframes must be >= 1, got {self.solve_every_n_keyframes}")


@dataclass(frozen=True)
class IncrementalMapperConfig:
    """relinearize_threshold: tangent-space magnitude above which iSAM2 re-linearises a variable;
    extra_updates: additional iSAM2 iterations after each keyframe (more after the map turns metric)."""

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


class _MapperBase:
    """Bookkeeping shared by both mappers: which variables are in the graph and which factors wait."""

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
        self._point_init: dict[int, np.ndarray] = {}
        self._point_obs: dict[int, dict[int, tuple[float, float]]] = {}
        self._points_in_graph: set[int] = set()
        # (reading number, keyframe_id, point_id, depth_m, sigma_m) waiting for their pose / point to be in the graph
        self._pending_dff: list[tuple[int, int, int, float, float]] = []
        self._n_dff_factors = 0
        self._baseline_added = False
        self._estimate = gtsam.Values()
        self._update_time_s = 0.0
        self._solved_metric = False  # a solve has included DFF factors: the current estimate is metric
        self._gate = DffReadingGate(config.dff_consistency_k, config.dff_map_scale_rel_sigma,
                                    config.dff_max_consecutive_rejections)
        self._n_accepted_readings = 0
        self._flushed_dff: list[tuple[int, int, float]] = []  # (keyframe_id, point_id, depth_m) of the last ingest

    @property
    def is_metric(self) -> bool:
        """True once at least one DFF factor is in the graph (the scale then comes from DFF only)."""
        return self._n_dff_factors > 0

    @property
    def n_dff_factors(self) -> int:
        return self._n_dff_factors

    @property
    def rejected_dff(self) -> tuple[DffRejection, ...]:
        """The DFF readings rejected by the reading-level consistency check, in arrival order."""
        return self._gate.rejected

    def _point_value(self, pid: int, new_values: gtsam.Values) -> np.ndarray | None:
        for vals in (new_values, self._current_values()):
            if vals.exists(point_key(pid)):
                return np.asarray(vals.atPoint3(point_key(pid)), dtype=np.float64)
        return self._point_init.get(pid)

    def _check_reading(self, o: DffMetricObservation, new_values: gtsam.Values) -> list[DffMetricObservation]:
        """The reading-level gate (``tracker.dff_gate``), once the current estimate is metric. Returns the readings
        to accept now."""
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

    def _ingest(self, keyframe: KeyframeData, new_points: Sequence[MapPointData], metric_observations: Sequence[object]
                ) -> tuple[list, gtsam.Values, list]:
        """Returns (new non-gauge factors, new values, new DFF factors) for this keyframe."""
        if not isinstance(keyframe, KeyframeData):
            raise InvalidInputError(f"keyframe must be a KeyframeData, got {type(keyframe).__name__}")
        kf = int(keyframe.keyframe_id)
        if kf in self._keyframe_order:
            raise InvalidInputError(f"keyframe {kf} was already added")
        for o in metric_observations:
            if not isinstance(o, DffMetricObservation):
                raise InvalidInputError(
                    f"metric_observations must be DffMetricObservation items (slamscale.focused_plane), got "
                    f"{type(o).__name__}")
        factors: list = []
        values = gtsam.Values()
        values.insert(pose_key(kf), pose3_from_cam_from_world(keyframe.cam_from_world))
        if not self._keyframe_order:
            noise = gtsam.noiseModel.Isotropic.Sigma(6, self._cfg.first_pose_prior_sigma)
            factors.append(gtsam.PriorFactorPose3(pose_key(kf), values.atPose3(pose_key(kf)), noise))
        self._keyframe_order.append(kf)
        for p in new_points:
            pos = np.asarray(p.position_world, dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(pos)):
                raise InvalidInputError(f"map point {p.point_id} position is not finite: {pos}")
            self._point_init.setdefault(int(p.point_id), pos)
            for okf, px in (getattr(p, "observations", None) or {}).items():
                if int(okf) in self._keyframe_order:
                    self._point_obs.setdefault(int(p.point_id), {})[int(okf)] = tuple(px)
        for pid, px in keyframe.observations.items():
            self._point_obs.setdefault(int(pid), {})[kf] = (float(px[0]), float(px[1]))
        touched = set(int(p) for p in keyframe.observations) | {int(p.point_id) for p in new_points}
        for pid in sorted(touched):
            obs = self._point_obs.get(pid, {})
            if pid in self._points_in_graph:
                if kf in obs:
                    factors.append(self._projection(kf, pid, obs[kf]))
            elif pid in self._point_init and len(obs) >= self._cfg.min_observations_per_point:
                self._points_in_graph.add(pid)
                values.insert(point_key(pid), self._point_init[pid])
                factors.extend(self._projection(okf, pid, px) for okf, px in obs.items())
        accepted = [a for o in metric_observations for a in self._check_reading(o, values)]
        for o in accepted:
            self._n_accepted_readings += 1
            sigma_m = metres_from_mm(o.factor_sigma_mm)
            self._pending_dff.extend((self._n_accepted_readings, o.keyframe_id, pid, metres_from_mm(o.distance_mm),
                                      sigma_m) for pid in o.point_ids)
        ready: dict[int, list] = {}
        still = []
        self._flushed_dff = []
        for item in self._pending_dff:
            reading, okf, pid, depth_m, sigma_m = item
            if okf in self._keyframe_order and pid in self._points_in_graph:
                self._flushed_dff.append((okf, pid, depth_m))
                ready.setdefault(reading, []).append(item)
            else:
                still.append(item)
        self._pending_dff = still
        kernel = self._cfg.dff_kernel if self._cfg.dff_robust else None
        dff = [reading_depth_factor(pose_key(items[0][1]), [point_key(it[2]) for it in items], items[0][3],
                                    items[0][4], kernel, self._cfg.dff_robust_k) for items in ready.values()]
        return factors, values, dff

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
        if not ratios:
            return values
        ratio = float(np.median(ratios))
        logger.info("first DFF: rescaling the initial values by %.4f before the first metric solve", ratio)
        return rescaled_values(values, ratio, values.atPose3(pose_key(self._keyframe_order[0])).translation())

    def _maybe_baseline(self, merged: gtsam.Values) -> gtsam.NonlinearFactor | None:
        """The baseline gauge factor, once two poses exist and while the map is not metric."""
        if self._baseline_added or self.is_metric or len(self._keyframe_order) < 2:
            return None
        a, b = self._keyframe_order[0], self._keyframe_order[1]
        pa, pb = merged.atPose3(pose_key(a)), merged.atPose3(pose_key(b))
        baseline = float(np.linalg.norm(pb.translation() - pa.translation()))
        if baseline <= 1e-12:
            raise InvalidInputError(f"keyframes {a} and {b} have the same camera centre: no baseline to fix the gauge")
        self._baseline_added = True
        return baseline_gauge_factor(pose_key(a), pose_key(b), baseline, baseline * self._cfg.baseline_gauge_relative_sigma)

    def _current_values(self) -> gtsam.Values:
        return self._estimate

    def state(self) -> MapperState:
        """Optimised poses (cam_from_world) and the points in the graph (points still waiting are not included)."""
        est = self._current_values()
        poses = {kf: cam_from_world_from_pose3(est.atPose3(pose_key(kf))) for kf in self._keyframe_order
                 if est.exists(pose_key(kf))}
        points = {pid: np.asarray(est.atPoint3(point_key(pid)), dtype=np.float64)
                  for pid in sorted(self._points_in_graph) if est.exists(point_key(pid))}
        return MappingState(poses, points, self._update_time_s, self.is_metric, self._n_dff_factors,
                            self._n_accepted_readings, len(self._gate.rejected))


class BatchMapper(_MapperBase):
    """Levenberg-Marquardt over all keyframes and points, re-run (warm-started) after each keyframe."""

    def __init__(self, camera: PinholeCamera, config: BatchMapperConfig = BatchMapperConfig()) -> None:
        super().__init__(camera, config.mapper)
        self._batch_cfg = config
        self._factors: list = []
        self._dff_factors: list = []
        self._baseline: gtsam.NonlinearFactor | None = None
        self.last_error: float = math.nan

    def add_keyframe(self, keyframe: KeyframeData, new_points: Sequence[MapPointData] = (),
                     metric_observations: Sequence[object] = ()) -> MapperState:
        start = time.perf_counter()
        factors, values, dff = self._ingest(keyframe, new_points, metric_observations)
        first_metric = bool(dff) and not self.is_metric
        self._factors.extend(factors)
        self._dff_factors.extend(dff)
        self._n_dff_factors += len(dff)
        self._estimate.insert(values)
        if first_metric:
            self._estimate = self._metric_start(self._estimate)
        baseline = self._maybe_baseline(self._estimate)
        if baseline is not None:
            self._baseline = baseline
        n = int(self._batch_cfg.solve_every_n_keyframes)
        if len(self._keyframe_order) >= 2 and len(self._keyframe_order) % n == 0:
            self._solve()
        self._update_time_s = time.perf_counter() - start
        return self.state()

    def optimize(self) -> MapperState:
        """A full Levenberg-Marquardt solve now (warm-started); ``update_time_s`` is its duration."""
        start = time.perf_counter()
        if len(self._keyframe_order) >= 2:
            self._solve()
        self._update_time_s = time.perf_counter() - start
        return self.state()

    def _solve(self) -> None:
        graph = gtsam.NonlinearFactorGraph()
        for f in self._factors + self._dff_factors:
            graph.add(f)
        if not self.is_metric and self._baseline is not None:
            graph.add(self._baseline)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self._batch_cfg.max_iterations)
        params.setRelativeErrorTol(self._batch_cfg.relative_error_tol)
        params.setAbsoluteErrorTol(self._batch_cfg.absolute_error_tol)
        params.setlambdaUpperBound(self._batch_cfg.lambda_upper_bound)
        self._estimate = gtsam.LevenbergMarquardtOptimizer(graph, self._estimate, params).optimize()
        self.last_error = graph.error(self._estimate)
        self._solved_metric = self.is_metric


class IncrementalMapper(_MapperBase):
    """iSAM2, updated with each new keyframe; the baseline gauge factor is removed when DFF arrives."""

    def __init__(self, camera: PinholeCamera, config: IncrementalMapperConfig = IncrementalMapperConfig()) -> None:
        super().__init__(camera, config.mapper)
        self._inc_cfg = config
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(positive_float("relinearize_threshold", config.relinearize_threshold))
        params.relinearizeSkip = int(config.relinearize_skip)
        self._isam_params = params
        self._isam = gtsam.ISAM2(params)
        self._baseline_index: int | None = None
        self._pending_values = gtsam.Values()
        self._pending_factors: list = []

    def _current_values(self) -> gtsam.Values:
        if self._estimate.size() == 0:
            return self._pending_values
        return self._estimate

    def add_keyframe(self, keyframe: KeyframeData, new_points: Sequence[MapPointData] = (),
                     metric_observations: Sequence[object] = ()) -> MapperState:
        start = time.perf_counter()
        factors, values, dff = self._ingest(keyframe, new_points, metric_observations)
        self._pending_factors.extend(factors)
        self._pending_values.insert(values)
        if len(self._keyframe_order) < 2:  # one pose alone: nothing to solve yet, keep it for the first update
            self._pending_factors.extend(dff)
            self._n_dff_factors += len(dff)
            self._update_time_s = time.perf_counter() - start
            return self.state()
        was_metric = self.is_metric and self._isam.size() > 0
        self._n_dff_factors += len(dff)
        merged = gtsam.Values(self._estimate)
        merged.insert(self._pending_values)
        graph = gtsam.NonlinearFactorGraph()
        for f in self._pending_factors + dff:
            graph.add(f)
        baseline = self._maybe_baseline(merged)
        baseline_slot = None
        if baseline is not None:
            baseline_slot = graph.size()
            graph.add(baseline)
        if self.is_metric and not was_metric:
            # restart iSAM2 from the rescaled values with every factor but the baseline gauge (one batch step)
            old = self._isam.getFactorsUnsafe()
            for i in range(old.size()):
                f = old.at(i)
                if f is not None and i != self._baseline_index:
                    graph.add(f)
            self._baseline_index = None
            self._isam = gtsam.ISAM2(self._isam_params)
            result = self._isam.update(graph, self._metric_start(merged))
        else:
            result = self._isam.update(graph, self._pending_values)
        if baseline_slot is not None:
            self._baseline_index = int(result.getNewFactorsIndices()[baseline_slot])
        self._pending_values = gtsam.Values()
        self._pending_factors = []
        extra = self._inc_cfg.extra_updates_after_first_dff if (self.is_metric and not was_metric) else \
            self._inc_cfg.extra_updates
        for _ in range(int(extra)):
            self._isam.update()
        self._estimate = self._isam.calculateEstimate()
        self._solved_metric = self.is_metric
        self._update_time_s = time.perf_counter() - start
        return self.state()
