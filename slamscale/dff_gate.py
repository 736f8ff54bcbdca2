"""The reading-level consistency gate of online DFF: a whole DFF reading is accepted or rejected against the current
metric map before its factors enter any graph (host-agnostic: a host gives the reading and its points' current depths).

Once the map is metric, a new DFF reading's implied scale ratio r = u / median(depth of its points in the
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

import numpy as np

from slamscale.focused_plane import DffMetricObservation
from slamscale.scale import metres_from_mm
from slamscale.stats import MEDIAN_EFFICIENCY

logger = logging.getLogger(__name__)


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
                      + (MEDIAN_EFFICIENCY * obs.dof_spread_mm / (obs.distance_mm * math.sqrt(depths.size))) ** 2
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
