"""Metric scale of an up-to-scale map from DFF observations: a closed form for hosts without GTSAM.

Convention: ``metric = scale * map_units``, so ``scale`` is in metres per map unit. One observation is a set of map
points on the focused plane of one keyframe (their depths in that camera, in map units) and the metric distance u
to the focused plane from the autofocus (paper eq. 1). Its scale is u / median(depths). Several observations are
combined on log-scale by a weighted Huber IRLS, and observations that disagree beyond ``reject_sigma`` are
rejected (reported by id and reason).

Uncertainty: the relative sigma of one observation is the DFF relative sigma combined with the uncertainty of the
median depth (1.2533 * robust std / sqrt(n), relative to the median). The combined relative sigma is inflated by
sqrt(chi2 / dof) when the observations scatter more than their sigmas say.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field
from typing import Hashable, Mapping, Sequence

import numpy as np

from slamscale.validate import finite_array, positive_float
from slamscale.errors import InvalidInputError
from slamscale.stats import HUBER_K, MAD_TO_STD, MEDIAN_EFFICIENCY

logger = logging.getLogger(__name__)



def metres_from_mm(distance_mm: float) -> float:
    """The one place where a DFF distance in millimetres becomes SLAM metres."""
    return float(distance_mm) * 1e-3


class ScaleStatus(enum.Enum):
    OK = "ok"
    NO_OBSERVATIONS = "no_observations"
    TOO_FEW_POINTS = "too_few_points"
    INCONSISTENT = "inconsistent"


@dataclass(frozen=True)
class ScaleObservation:
    """One DFF observation as the closed form sees it.

    depths_map: (N,) depths (camera z, map units) of the focused-plane points in the focused keyframe.
    distance_m, sigma_m: metric distance to the focused plane and its 1-sigma (use ``metres_from_mm``).
    """

    observation_id: Hashable
    point_ids: tuple[int, ...]
    depths_map: tuple[float, ...]
    distance_m: float
    sigma_m: float

    def __post_init__(self) -> None:
        depths = finite_array("depths_map", self.depths_map, (None,))
        if np.any(depths <= 0):
            raise InvalidInputError(
                f"observation {self.observation_id!r}: depths_map must all be > 0 (points in front of the camera), "
                f"got min {depths.min() if depths.size else 'n/a'}"
            )
        object.__setattr__(self, "depths_map", tuple(float(d) for d in depths))
        object.__setattr__(self, "point_ids", tuple(int(p) for p in self.point_ids))
        if len(self.point_ids) != len(self.depths_map):
            raise InvalidInputError(
                f"observation {self.observation_id!r}: {len(self.point_ids)} point_ids but {len(self.depths_map)} depths"
            )
        positive_float("distance_m", self.distance_m)
        positive_float("sigma_m", self.sigma_m)

    @property
    def median_depth_map(self) -> float:
        return float(np.median(self.depths_map))

    @property
    def scale(self) -> float:
        """Metres per map unit implied by this observation alone."""
        return self.distance_m / self.median_depth_map

    @property
    def relative_sigma(self) -> float:
        """Relative 1-sigma of ``scale``: DFF sigma and the uncertainty of the median depth."""
        d = np.asarray(self.depths_map)
        med = float(np.median(d))
        n = d.size
        spread = MAD_TO_STD * float(np.median(np.abs(d - med))) if n > 1 else 0.0
        median_rel = MEDIAN_EFFICIENCY * spread / (med * math.sqrt(n))
        return math.hypot(self.sigma_m / self.distance_m, median_rel)


@dataclass(frozen=True)
class ScaleConfig:
    """min_points: per observation; huber_k and reject_sigma in units of each observation's sigma."""

    min_points: int = 2
    huber_k: float = HUBER_K
    reject_sigma: float = 3.0
    max_iterations: int = 50

    def __post_init__(self) -> None:
        if int(self.min_points) < 1:
            raise InvalidInputError(f"min_points must be >= 1, got {self.min_points}")
        positive_float("huber_k", self.huber_k)
        positive_float("reject_sigma", self.reject_sigma)


@dataclass(frozen=True)
class ScaleEstimate:
    """Metric scale (metres per map unit: metric = scale * map units) and its uncertainty, or a failure status."""

    status: ScaleStatus
    reason: str
    scale: float = math.nan
    sigma: float = math.nan
    relative_sigma: float = math.nan
    n_points: int = 0
    point_ids_used: tuple[int, ...] = ()
    observations_used: tuple[Hashable, ...] = ()
    observations_rejected: tuple[Hashable, ...] = ()
    rejection_reasons: Mapping[Hashable, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status is ScaleStatus.OK

    def metric_from_map(self, values_map: np.ndarray | float) -> np.ndarray | float:
        """Map units -> metres (positions, depths, lengths)."""
        return self.scale * np.asarray(values_map, dtype=np.float64) if np.ndim(values_map) else self.scale * float(values_map)


def _huber_log_mean(log_s: np.ndarray, rel: np.ndarray, k: float, iterations: int) -> float:
    """Weighted Huber location of log-scales, started at the weighted median."""
    w0 = 1.0 / rel**2
    order = np.argsort(log_s)
    cum = np.cumsum(w0[order])
    mu = float(log_s[order][np.searchsorted(cum, 0.5 * cum[-1])])
    for _ in range(iterations):
        r = (log_s - mu) / rel
        w = w0 * np.minimum(1.0, k / np.maximum(np.abs(r), 1e-12))
        new_mu = float(np.sum(w * log_s) / np.sum(w))
        if abs(new_mu - mu) < 1e-12:
            break
        mu = new_mu
    return mu


def estimate_scale(observations: Sequence[ScaleObservation], config: ScaleConfig = ScaleConfig()) -> ScaleEstimate:
    """Robust metric scale from one or more DFF observations (see module docstring)."""
    obs = list(observations)
    for o in obs:
        if not isinstance(o, ScaleObservation):
            raise InvalidInputError(f"observations must be ScaleObservation items, got {type(o).__name__}")
    if not obs:
        return ScaleEstimate(ScaleStatus.NO_OBSERVATIONS, "no DFF observation given")
    rejected: dict[Hashable, str] = {}
    usable = []
    for o in obs:
        if len(o.depths_map) < config.min_points:
            rejected[o.observation_id] = f"{len(o.depths_map)} point(s) < min_points={config.min_points}"
        else:
            usable.append(o)
    if not usable:
        return ScaleEstimate(
            ScaleStatus.TOO_FEW_POINTS, f"no observation has at least {config.min_points} focused-plane points",
            observations_rejected=tuple(rejected), rejection_reasons=rejected,
        )
    log_s = np.array([math.log(o.scale) for o in usable])
    rel = np.array([o.relative_sigma for o in usable])
    inlier = np.ones(len(usable), dtype=bool)
    if len(usable) == 2:
        gap = abs(log_s[0] - log_s[1]) / math.hypot(rel[0], rel[1])
        if gap > config.reject_sigma:
            return ScaleEstimate(
                ScaleStatus.INCONSISTENT,
                f"two observations disagree by {gap:.1f} sigma (scales {usable[0].scale:.6g} and "
                f"{usable[1].scale:.6g}); a third is needed to tell which is wrong",
                observations_rejected=tuple(rejected), rejection_reasons=rejected,
            )
    elif len(usable) > 2:
        mu = _huber_log_mean(log_s, rel, config.huber_k, config.max_iterations)
        r = np.abs(log_s - mu) / rel
        inlier = r <= config.reject_sigma
        if inlier.sum() * 2 <= len(usable):
            return ScaleEstimate(
                ScaleStatus.INCONSISTENT,
                f"only {int(inlier.sum())} of {len(usable)} observations agree within {config.reject_sigma} sigma",
                observations_rejected=tuple(rejected), rejection_reasons=rejected,
            )
        for o, ri, ok in zip(usable, r, inlier):
            if not ok:
                rejected[o.observation_id] = f"scale {o.scale:.6g} is {ri:.1f} sigma from the robust estimate"
    w = 1.0 / rel[inlier] ** 2
    mu = float(np.sum(w * log_s[inlier]) / np.sum(w))
    rel_sigma = 1.0 / math.sqrt(float(np.sum(w)))
    n_in = int(inlier.sum())
    if n_in > 1:
        chi2 = float(np.sum(w * (log_s[inlier] - mu) ** 2))
        rel_sigma *= max(1.0, math.sqrt(chi2 / (n_in - 1)))
    used = [o for o, ok in zip(usable, inlier) if ok]
    scale = math.exp(mu)
    if rejected:
        logger.info("scale: rejected observations %s", rejected)
    return ScaleEstimate(
        status=ScaleStatus.OK,
        reason=f"{n_in} observation(s), {sum(len(o.point_ids) for o in used)} points",
        scale=scale,
        sigma=scale * rel_sigma,
        relative_sigma=rel_sigma,
        n_points=sum(len(o.point_ids) for o in used),
        point_ids_used=tuple(p for o in used for p in o.point_ids),
        observations_used=tuple(o.observation_id for o in used),
        observations_rejected=tuple(rejected),
        rejection_reasons=dict(rejected),
    )
