"""Pyramidal Lucas-Kanade tracking (cv2.calcOpticalFlowPyrLK) with a forward-backward consistency check."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from slamscale.errors import InvalidInputError


@dataclass(frozen=True)
class KltConfig:
    """Lucas-Kanade parameters."""

    window_px: int = 11  # LK cost grows with the window's area: 15 px cost 1.7x (measured on the long sessions); the
    # motion model's prediction keeps frame-to-frame residual motion within the 3-level pyramid's reach
    max_level: int = 3
    max_iterations: int = 30
    epsilon: float = 0.01
    forward_backward_px: float = 1.0  # max distance between a point and its forward-then-backward track
    min_eigen_threshold: float = 1e-4
    # which tracks get the forward-backward check: "all", or "candidates" (tracks that are not map points yet:
    # map points are checked by PnP RANSAC and the tracker's inlier statistics, and skipping the backward pass for
    # them halves the tracking cost)
    backward_check: str = "candidates"
    # the initialisation follows its tracks over tens of frames from the reference frame: a larger window there
    # keeps them alive through compression artefacts and blur (15 px lost the init of an MPEG-4 export for 50 frames)
    init_window_px: int = 21

    def __post_init__(self) -> None:
        if int(self.window_px) < 3 or int(self.max_level) < 0:
            raise InvalidInputError(f"KltConfig: window_px >= 3 and max_level >= 0 needed, got {self}")
        if self.backward_check not in ("all", "candidates"):
            raise InvalidInputError(f"KltConfig.backward_check must be 'all' or 'candidates', got {self.backward_check!r}")


@dataclass(frozen=True)
class KltResult:
    """points_px: (N, 2) tracked positions; ok: (N,) bool; forward_backward_px: (N,) (inf where lost)."""

    points_px: np.ndarray
    ok: np.ndarray
    forward_backward_px: np.ndarray


def track(prev_image: np.ndarray, next_image: np.ndarray, points_px: np.ndarray, config: KltConfig = KltConfig(),
          predicted_px: np.ndarray | None = None, backward: np.ndarray | None = None) -> KltResult:
    """Track (N, 2) ``points_px`` from the previous to the next (H, W) uint8 image; ``predicted_px`` (N, 2) seeds
    the search; ``backward`` (N,) bool: the points that get the forward-backward check (None: all of them). The
    others' forward_backward_px is 0. (OpenCV 5's Python binding no longer accepts prebuilt pyramids, so LK builds
    its own.)"""
    pts = np.asarray(points_px, dtype=np.float32).reshape(-1, 1, 2)
    n = pts.shape[0]
    if n == 0:
        return KltResult(np.zeros((0, 2)), np.zeros(0, dtype=bool), np.zeros(0))
    win = (config.window_px, config.window_px)
    level = config.max_level
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, config.max_iterations, config.epsilon)
    flags = 0
    guess = None
    if predicted_px is not None:
        guess = np.asarray(predicted_px, dtype=np.float32).reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev_image, next_image, pts, guess, winSize=win, maxLevel=level,
                                          criteria=crit, flags=flags, minEigThreshold=config.min_eigen_threshold)
    check = np.ones(n, dtype=bool) if backward is None else np.asarray(backward, dtype=bool).reshape(n)
    fb = np.zeros(n)
    back_ok = np.ones(n, dtype=bool)
    if check.any():
        back, st_b, _ = cv2.calcOpticalFlowPyrLK(next_image, prev_image, nxt[check], pts[check].copy(), winSize=win,
                                                 maxLevel=level, criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                                 minEigThreshold=config.min_eigen_threshold)
        fb[check] = np.linalg.norm((back - pts[check]).reshape(-1, 2), axis=1)
        back_ok[check] = st_b.ravel() == 1
    out = nxt.reshape(-1, 2).astype(np.float64)
    h, w = next_image.shape[:2]
    inside = (out[:, 0] >= 0) & (out[:, 0] <= w - 1) & (out[:, 1] >= 0) & (out[:, 1] <= h - 1)
    ok = (st.ravel() == 1) & back_ok & np.isfinite(fb) & (fb <= config.forward_backward_px) & inside
    fb = np.where(ok, fb, np.inf)
    return KltResult(out, ok, fb)
