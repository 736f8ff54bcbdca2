"""The tracker's live 2D tracks: each has an id (map points and candidates share one id space: a candidate keeps its
id when the mapper triangulates it) and, during initialisation, its pixel in the reference frame."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Tracks:
    """px (M, 2) current pixels; track_id (M,) int64; origin_px (M, 2) the pixel where the track started;
    velocity_px_s (M, 2) the image velocity of the last KLT step (px/s; the median of the others' for a new track,
    zero while unknown) and origin_velocity_px_s (M, 2) that of the track's first step (the velocity at origin_px):
    what a rolling-shutter correction needs (``Tracker``)."""

    px: np.ndarray
    track_id: np.ndarray
    origin_px: np.ndarray
    velocity_px_s: np.ndarray = field(default=None)  # type: ignore[assignment]
    origin_velocity_px_s: np.ndarray = field(default=None)  # type: ignore[assignment]
    steps: np.ndarray = field(default=None)  # type: ignore[assignment]  # (M,) KLT steps since the track began

    def __post_init__(self) -> None:
        n = len(self.px)
        for name in ("velocity_px_s", "origin_velocity_px_s"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros((n, 2)))
        if self.steps is None:
            object.__setattr__(self, "steps", np.zeros(n, np.int64))

    @staticmethod
    def empty() -> "Tracks":
        return Tracks(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 2)))

    @staticmethod
    def new(px: np.ndarray, track_id: np.ndarray, velocity_px_s: np.ndarray | None = None) -> "Tracks":
        px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        ids = np.asarray(track_id, dtype=np.int64).reshape(-1)
        if len(ids) != len(px):
            raise ValueError(f"{len(ids)} track ids for {len(px)} pixels")
        v = np.zeros((len(px), 2)) if velocity_px_s is None else np.broadcast_to(
            np.asarray(velocity_px_s, np.float64), (len(px), 2)).copy()
        return Tracks(px.copy(), ids.copy(), px.copy(), v, v.copy())

    def __len__(self) -> int:
        return len(self.px)

    def select(self, mask: np.ndarray) -> "Tracks":
        return Tracks(self.px[mask], self.track_id[mask], self.origin_px[mask], self.velocity_px_s[mask],
                      self.origin_velocity_px_s[mask], self.steps[mask])

    def moved(self, px: np.ndarray, dt_s: float | None = None) -> "Tracks":
        """The tracks at new pixels; with ``dt_s`` (the time since the last pixels) their image velocity too."""
        px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        if dt_s is None or not dt_s > 0:
            return Tracks(px, self.track_id, self.origin_px, self.velocity_px_s, self.origin_velocity_px_s,
                          self.steps)
        v = (px - self.px) / float(dt_s)
        first = (self.steps == 0)[:, None]
        return Tracks(px, self.track_id, self.origin_px, v, np.where(first, v, self.origin_velocity_px_s),
                      self.steps + 1)

    def concat(self, other: "Tracks") -> "Tracks":
        return Tracks(np.vstack([self.px, other.px]), np.concatenate([self.track_id, other.track_id]),
                      np.vstack([self.origin_px, other.origin_px]),
                      np.vstack([self.velocity_px_s, other.velocity_px_s]),
                      np.vstack([self.origin_velocity_px_s, other.origin_velocity_px_s]),
                      np.concatenate([self.steps, other.steps]))
