"""DFF bookkeeping for the GTSAM mappers (``tracker.mapping``): the reading-level consistency gate and the rescale of
the initial values when the map first turns metric.

Gate. Once the map is metric, a new DFF reading's implied scale ratio r = u / median(depth of its points in the
current estimate) should be 1. With sigma_r = hypot(sigma_u / u, 1.2533 * DoF spread / (u sqrt(n)),
map_scale_rel_sigma) (the DFF error, the median of n points spread over the depth of field, and the scale the map
may have drifted since the last reading), a reading with |ln r| > k sigma_r is rejected as a whole (a wrong
autofocus lock) and logged with its reason. After ``max_consecutive`` rejections in a row the next disagreeing
reading is accepted and the rejected streak is re-admitted: then the map, not the autofocus, is the likely culprit.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import gtsam
import numpy as np

from slamscale.focused_plane import DffMetricObservation
from slamscale.scale import metres_from_mm

logger = logging.getLogger(__name__)

_MEDIAN_EFFICIENCY = 1.2533  # std of the median / (std / sqrt(n)) for a normal sample


@dataclass(frozen=True)
class DffRejection:
    """A DFF reading rejected by the gate. implied_ratio = u / median map depth; threshold_log: the |ln r| limit."""

    keyframe_id: int
    distance_mm: float
    implied_ratio: float
    threshold_log: float
    reason: str
    observation: DffMetricObservation | None = field(default=None, repr=False, compare=False)


def implied_ratio_and_sigma(obs: DffMetricObservation, depths_map: np.ndarray, map_scale_rel_sigma: float
                            ) -> tuple[float, float]:
    """(u / median(depths_map), relative sigma of that ratio) for a reading and its points' current depths (m)."""
    depths = np.asarray(depths_map, dtype=np.float64)
    ratio = metres_from_mm(obs.distance_mm) / float(np.median(depths))
    sigma = math.sqrt((obs.sigma_mm / obs.distance_mm) ** 2
                      + (_MEDIAN_EFFICIENCY * obs.dof_spread_mm / (obs.distance_mm * math.sqrt(depths.size))) ** 2
                      + map_scale_rel_sigma ** 2)
    return ratio, sigma


class DffReadingGate:
    """Accepts or rejects whole DFF readings against the current metric map (module docstring)."""

    def __init__(self, k_sigma: float, map_scale_rel_sigma: float, max_consecutive: int) -> None:
        self._k, self._map_sigma, self._max = float(k_sigma), float(map_scale_rel_sigma), int(max_consecutive)
        self._streak: list[DffMetricObservation] = []
        self._rejected: list[DffRejection] = []

    @property
    def rejected(self) -> tuple[DffRejection, ...]:
        return tuple(self._rejected)

    def judge(self, obs: DffMetricObservation, depths_map: np.ndarray) -> list[DffMetricObservation]:
        """The readings to accept now: [] (rejected), [obs], or the re-admitted streak followed by obs."""
        ratio, sigma = implied_ratio_and_sigma(obs, depths_map, self._map_sigma)
        threshold = self._k * sigma
        if abs(math.log(ratio)) <= threshold:
            self._streak = []
            return [obs]
        if len(self._streak) >= self._max:
            logger.warning("DFF reading of keyframe %d disagrees with the map (ratio %.4f) after %d rejections in a "
                           "row: accepting it and re-admitting them (the map is the likely culprit)", obs.keyframe_id,
                           ratio, len(self._streak))
            readmit, self._streak = self._streak, []
            ids = {id(r) for r in readmit}
            self._rejected = [r for r in self._rejected if id(r.observation) not in ids]
            return readmit + [obs]
        self._streak.append(obs)
        reason = (f"implied scale ratio {ratio:.4f} (u {obs.distance_mm:.1f} mm vs the map's median depth) is "
                  f"{abs(math.log(ratio)) / sigma:.1f} sigma from 1 (limit {self._k:g}, relative sigma {sigma:.4f})")
        logger.warning("DFF reading of keyframe %d rejected: %s", obs.keyframe_id, reason)
        self._rejected.append(DffRejection(obs.keyframe_id, float(obs.distance_mm), ratio, threshold, reason, obs))
        return []


def rescaled_values(values: gtsam.Values, ratio: float, anchor_world: np.ndarray) -> gtsam.Values:
    """``values`` (Pose3 world_from_cam under 'x' keys, Point3 otherwise) scaled by ``ratio`` about
    ``anchor_world`` (3,): positions and camera centres move, rotations stay."""
    anchor = np.asarray(anchor_world, dtype=np.float64)
    out = gtsam.Values()
    for key in values.keys():
        if gtsam.Symbol(key).chr() == ord("x"):
            pose = values.atPose3(key)
            out.insert(key, gtsam.Pose3(pose.rotation(), anchor + ratio * (pose.translation() - anchor)))
        else:
            out.insert(key, anchor + ratio * (np.asarray(values.atPoint3(key)) - anchor))
    return out


def _sqrt_loss(e: np.ndarray, kernel: str | None, k: float) -> tuple[np.ndarray, np.ndarray]:
    """(sign(e) sqrt(2 rho(e)), its derivative) per component of the whitened error e: least squares on this
    vector minimises sum rho(e_i), the m-estimator cost (kernel None: rho = e^2 / 2, plain least squares)."""
    if kernel is None:
        return e, np.ones_like(e)
    a = np.abs(e)
    if kernel == "huber":
        rho = np.where(a <= k, 0.5 * e * e, k * a - 0.5 * k * k)
        drho_abs = np.where(a <= k, a, k)  # sign(e) rho'(e)
    else:  # cauchy
        rho = 0.5 * k * k * np.log1p((e / k) ** 2)
        drho_abs = a / (1.0 + (e / k) ** 2)
    s = np.sqrt(2.0 * rho)
    with np.errstate(divide="ignore", invalid="ignore"):
        deriv = np.where(s > 1e-12, drho_abs / s, 1.0)
    return np.sign(e) * s, deriv


def reading_depth_factor(pose_key: int, point_keys: list[int], depth_m: float, sigma_m: float,
                         kernel: str | None = "huber", robust_k: float = 1.345) -> gtsam.CustomFactor:
    """One factor for all points of a DFF reading: the depth of each Point3 in the Pose3 (world_from_cam) equals
    ``depth_m`` with 1-sigma ``sigma_m``, each point with its own m-estimator (``kernel`` "huber"/"cauchy"/None) in
    square-root-loss form, so the cost is the same as one ``slamscale.factors.focused_depth_factor`` per point.

    Why: GTSAM's optimisers hand every Python CustomFactor a copy of the whole Values, so N per-point factors cost
    O(N * variables) per iteration; one factor per reading divides that by the number of points."""
    from slamscale.factors import focused_depth_error

    if not (math.isfinite(depth_m) and depth_m > 0 and math.isfinite(sigma_m) and sigma_m > 0):
        raise ValueError(f"depth_m and sigma_m must be finite and > 0, got {depth_m}, {sigma_m}")
    keys = [pose_key] + list(point_keys)
    n = len(point_keys)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(keys[0])
        raw = np.empty(n)
        jac_pose = np.empty((n, 6)) if jacobians is not None else None
        jac_points = []
        for i, key in enumerate(keys[1:]):
            jac = [None, None] if jacobians is not None else None
            raw[i] = focused_depth_error(pose, values.atPoint3(key), depth_m, jac)[0]
            if jac is not None:
                jac_pose[i] = jac[0][0]
                jac_points.append(jac[1][0])
        out, deriv = _sqrt_loss(raw / sigma_m, kernel, robust_k)
        if jacobians is not None:
            scale = deriv / sigma_m
            jacobians[0] = jac_pose * scale[:, None]
            for i in range(n):
                block = np.zeros((n, 3))
                block[i] = jac_points[i] * scale[i]
                jacobians[i + 1] = block
        return out

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(n), keys, error)
