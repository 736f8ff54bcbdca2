"""Keyframe policy: when the current frame should become a keyframe (PTAM / ORB-SLAM style criteria)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from slamscale.errors import InvalidInputError


class KeyframeReason(Enum):
    NONE = "none"
    TOO_SOON = "too_soon"
    TRACKED_RATIO = "tracked_ratio"  # the map points tracked have dropped well below the last keyframe's
    FEW_POINTS = "few_points"  # too few map points tracked in absolute terms
    PARALLAX = "parallax"  # enough baseline to triangulate new points
    INTERVAL = "interval"  # too long since the last keyframe


@dataclass(frozen=True)
class KeyframeConfig:
    """Thresholds of the keyframe policy."""

    min_frames_between: int = 2
    min_tracked_ratio: float = 0.8  # of the map points tracked at the last keyframe (see README: KITTI b)
    min_tracked_points: int = 120
    min_parallax_deg: float = 3.0  # median ray angle of the tracked map points, last keyframe vs now
    max_interval_s: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < float(self.min_tracked_ratio) <= 1.0:
            raise InvalidInputError(f"min_tracked_ratio must be in (0, 1], got {self.min_tracked_ratio!r}")


@dataclass(frozen=True)
class KeyframeDecision:
    create: bool
    reason: KeyframeReason


def decide_keyframe(n_tracked: int, n_tracked_at_keyframe: int, median_parallax_deg: float, seconds_since: float,
                    frames_since: int, config: KeyframeConfig = KeyframeConfig()) -> KeyframeDecision:
    """Decide from the tracked map-point count now and at the last keyframe, the parallax since it, and time."""
    if frames_since < config.min_frames_between:
        return KeyframeDecision(False, KeyframeReason.TOO_SOON)
    if n_tracked < config.min_tracked_points:
        return KeyframeDecision(True, KeyframeReason.FEW_POINTS)
    if n_tracked < config.min_tracked_ratio * max(n_tracked_at_keyframe, 1):
        return KeyframeDecision(True, KeyframeReason.TRACKED_RATIO)
    if median_parallax_deg >= config.min_parallax_deg:
        return KeyframeDecision(True, KeyframeReason.PARALLAX)
    if seconds_since >= config.max_interval_s:
        return KeyframeDecision(True, KeyframeReason.INTERVAL)
    return KeyframeDecision(False, KeyframeReason.NONE)
