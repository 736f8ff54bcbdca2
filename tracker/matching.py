"""Matching two sets of image features: the pairs within a radius, each point's nearest descriptor, one to one."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def one_to_one(rows: list[int], cols: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The (row, col) match pairs whose col no other pair claims (a frame corner matched twice goes to neither)."""
    rows, cols = np.array(rows, dtype=np.int64), np.array(cols, dtype=np.int64)
    if len(cols):
        unique, counts = np.unique(cols, return_counts=True)
        single = np.isin(cols, unique[counts == 1])
        rows, cols = rows[single], cols[single]
    return rows, cols


def pairs_within(a_px: np.ndarray, b_px: np.ndarray, radius_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows into a, rows into b) of every pair of the (N, 2) and (M, 2) pixels at most ``radius_px`` apart (in
    no particular order)."""
    a_px = np.asarray(a_px, np.float64).reshape(-1, 2)
    b_px = np.asarray(b_px, np.float64).reshape(-1, 2)
    if len(a_px) == 0 or len(b_px) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pairs = cKDTree(a_px).sparse_distance_matrix(cKDTree(b_px), float(radius_px), output_type="ndarray")
    return pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)


def nearest_descriptor(point: np.ndarray, feature: np.ndarray, hamming: np.ndarray,
                       max_hamming: int) -> tuple[np.ndarray, np.ndarray]:
    """(points, features): of the candidate (point, feature) pairs with their Hamming distances, each point's nearest
    feature, if within ``max_hamming`` (ties: the first pair)."""
    order = np.lexsort((hamming, point))  # per point, nearest descriptor first
    point, feature, hamming = point[order], feature[order], hamming[order]
    first = np.r_[True, point[1:] != point[:-1]] if len(point) else np.zeros(0, bool)
    best = first & (hamming <= max_hamming)
    return point[best], feature[best]
