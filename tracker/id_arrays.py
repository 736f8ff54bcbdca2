"""Arrays indexed directly by an id (map point ids and keyframe ids are small integers handed out in order and never
reused), growing by doubling: vectorised lookups and updates instead of dicts of small arrays."""

from __future__ import annotations

import numpy as np


class IdArray:
    """values[id] for ids >= 0; unknown (and negative) ids read as ``fill``. ``tail``: the shape of one value, e.g. (3,)."""

    def __init__(self, tail: tuple[int, ...] = (), fill=np.nan, dtype=np.float64, capacity: int = 1024) -> None:
        self._tail, self._fill, self._dtype = tuple(tail), fill, dtype
        self._data = np.full((capacity, *self._tail), fill, dtype=dtype)

    def _ensure(self, max_id: int) -> None:
        if max_id < len(self._data):
            return
        size = len(self._data)
        while size <= max_id:
            size *= 2
        grown = np.full((size, *self._tail), self._fill, dtype=self._dtype)
        grown[:len(self._data)] = self._data
        self._data = grown

    def get(self, ids) -> np.ndarray:
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        out = np.full((len(ids), *self._tail), self._fill, dtype=self._dtype)
        known = (ids >= 0) & (ids < len(self._data))
        out[known] = self._data[ids[known]]
        return out

    def set(self, ids, values) -> None:
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if len(ids) == 0:
            return
        self._ensure(int(ids.max()))
        self._data[ids] = values

    def prefix(self, n: int) -> np.ndarray:
        """values[0:n] (a copy), unknown ids as ``fill``."""
        return self.get(np.arange(0)) if n <= 0 else np.concatenate(
            [self._data[:n], np.full((max(0, n - len(self._data)), *self._tail), self._fill, self._dtype)])

    def __getitem__(self, i: int):
        return self._data[i] if 0 <= i < len(self._data) else np.full(self._tail, self._fill, self._dtype)

    @property
    def nbytes(self) -> int:
        return int(self._data.nbytes)
