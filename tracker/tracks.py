"""The tracker's live 2D tracks: each has an id (map points and candidates share one id space: a candidate keeps its
id when the mapper triangulates it) and, during initialisation, its pixel in the reference frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Tracks:
    """px (M, 2) current pixels; track_id (M,) int64; origin_px (M, 2) the pixel where the track started."""

    px: np.ndarray
    track_id: np.ndarray
    origin_px: np.ndarray

    @staticmethod
    def empty() -> "Tracks":
        return Tracks(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 2)))

    @staticmethod
    def new(px: np.ndarray, track_id: np.ndarray) -> "Tracks":
        px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        ids = np.asarray(track_id, dtype=np.int64).reshape(-1)
        if len(ids) != len(px):
            raise ValueError(f"{len(ids)} track ids for {len(px)} pixels")
        return Tracks(px.copy(), ids.copy(), px.copy())

    def __len__(self) -> int:
        return len(self.px)

    def select(self, mask: np.ndarray) -> "Tracks":
        return Tracks(self.px[mask], self.track_id[mask], self.origin_px[mask])

    def moved(self, px: np.ndarray) -> "Tracks":
        return Tracks(np.asarray(px, dtype=np.float64).reshape(-1, 2), self.track_id, self.origin_px)

    def concat(self, other: "Tracks") -> "Tracks":
        return Tracks(np.vstack([self.px, other.px]), np.concatenate([self.track_id, other.track_id]),
                      np.vstack([self.origin_px, other.origin_px]))
