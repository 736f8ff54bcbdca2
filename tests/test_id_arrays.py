"""Arrays indexed by map-point ids (tracker.id_arrays)."""

from __future__ import annotations

import numpy as np

from tracker.id_arrays import IdArray, IdRows


def test_id_array_reads_unknown_ids_as_its_fill_and_grows():
    a = IdArray((2,), fill=-1.0, capacity=4)
    a.set([1, 9], [[1, 2], [3, 4]])
    np.testing.assert_array_equal(a.get([1, 9, 5, -3, 10 ** 6]), [[1, 2], [3, 4], [-1, -1], [-1, -1], [-1, -1]])


def test_id_rows_store_only_the_ids_set_and_read_the_others_as_zeros():
    r = IdRows((3, 3), block=4)
    assert len(r) == 0 and r.get([0, 7]).shape == (2, 3, 3) and not r.get([0, 7]).any()
    ids = np.array([10 ** 6, 5, 42, 7, 8, 9])  # across two blocks of 4, a large id costs one row
    values = np.arange(6 * 9, dtype=np.uint8).reshape(6, 3, 3)
    r.set(ids, values)
    assert len(r) == 6
    np.testing.assert_array_equal(r.get(ids[::-1]), values[::-1])
    r.set([5, 5], np.stack([np.full((3, 3), 1), np.full((3, 3), 2)]))  # set again: the last value, no new row
    assert len(r) == 6 and (r.get([5]) == 2).all()
    np.testing.assert_array_equal(r.get([42, -1, 3]), [values[2], np.zeros((3, 3)), np.zeros((3, 3))])
    assert r.nbytes < 10 ** 7  # not one row per id up to 10 ** 6
