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


class IdRows:
    """values[id] stored densely for the ids that were set, in fixed-size blocks: an id costs 4 bytes (its row)
    until it is set, and a set id one row of ``tail``. For large values (a patch per map point) where most ids (a
    tracker's candidate tracks) are never set, and where growing one array by doubling would copy all of it inside
    a frame. Unknown ids read as zeros."""

    def __init__(self, tail: tuple[int, ...], dtype=np.uint8, block: int = 4096) -> None:
        self._tail, self._dtype, self._block = tuple(tail), dtype, int(block)
        self._row = IdArray((), fill=-1, dtype=np.int32)
        self._blocks: list[np.ndarray] = []
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def set(self, ids, values) -> None:
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if len(ids) == 0:
            return
        ids, last = np.unique(ids[::-1], return_index=True)  # an id given twice takes its last value
        values = np.asarray(values, self._dtype).reshape(-1, *self._tail)[::-1][last]
        rows = self._row.get(ids).astype(np.int64)
        new = rows < 0
        rows[new] = self._n + np.arange(int(new.sum()))
        self._n += int(new.sum())
        self._row.set(ids[new], rows[new])
        while len(self._blocks) * self._block < self._n:
            self._blocks.append(np.zeros((self._block, *self._tail), self._dtype))
        for b in np.unique(rows // self._block).tolist():
            mine = rows // self._block == b
            self._blocks[b][rows[mine] % self._block] = values[mine]

    def get(self, ids) -> np.ndarray:
        rows = self._row.get(ids).astype(np.int64)
        out = np.zeros((len(rows), *self._tail), self._dtype)
        known = rows >= 0
        for b in np.unique(rows[known] // self._block).tolist():
            mine = known & (rows // self._block == b)
            out[mine] = self._blocks[b][rows[mine] % self._block]
        return out

    @property
    def nbytes(self) -> int:
        return self._row.nbytes + sum(int(b.nbytes) for b in self._blocks)
