"""slamscale.batch.engine: the same results serially and on Dask, failures as outcomes or errors."""

from __future__ import annotations

import pytest

from _batch_tasks import fail_on_three, square
from slamscale.batch import ClusterConfig, TaskFailedError, run_tasks, task_map
from slamscale.batch.engine import iter_outcomes
from slamscale.errors import InvalidInputError


def test_serial_run_is_a_plain_loop():
    seen = []
    assert run_tasks(square, [3, 1, 2], progress=lambda d, t: seen.append((d, t))) == [9, 1, 4]
    assert seen == [(1, 3), (2, 3), (3, 3)]
    with pytest.raises(KeyError):  # the task's own exception, as in a loop
        run_tasks(fail_on_three, [1, 3])


def test_dask_results_come_back_in_input_order(dask_client):
    items = list(range(12))[::-1]
    with task_map("dask", scheduler=dask_client.scheduler.address) as map_tasks:
        assert map_tasks(square, items) == run_tasks(square, items)
        with pytest.raises(TaskFailedError, match=r"task 3 of 5 \(fail_on_three\) failed: KeyError: 3"):
            map_tasks(fail_on_three, range(5))


def test_outcomes_carry_failures_and_workers(dask_client):
    outcomes = sorted(iter_outcomes(fail_on_three, [1, 3, 5], dask_client), key=lambda o: o.index)
    assert [o.value for o in outcomes] == [1, None, 5]
    assert outcomes[1].error.startswith("KeyError: 3 (_batch_tasks.py:") and not outcomes[1].ok
    assert all(o.worker.startswith("tcp://") and o.elapsed_s >= 0 for o in outcomes)
    serial = list(iter_outcomes(fail_on_three, [1, 3]))
    assert serial[1].error.startswith("KeyError: 3") and serial[1].worker is None


def test_cluster_config_is_checked():
    with pytest.raises(InvalidInputError, match="workers"):
        ClusterConfig(workers=0)
    with pytest.raises(InvalidInputError, match=r"unknown engine 'threads'; choose one of \['serial', 'dask'\]"):
        run_tasks(square, [1], engine="threads")
