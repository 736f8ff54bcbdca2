"""Offline evaluation at scale: many recordings under many configurations, as tasks on Dask distributed.

- ``engine``: run independent tasks on Dask (or serially) with identical results (``run_tasks``, ``task_map``).
- ``plan``: the plan file (sequences x configurations); ``hashing``: what identifies a task.
- ``runner``: ``run_batch(plan, out_dir, task_fn, client=...)``: one row per task, skipping what is done.
- ``table``: the results table (Parquet + CSV); ``folder``: the results folder; ``summary``: what batch-report shows.

The task function that runs a sequence is injected by the caller (the ``slamscale batch`` command passes the
reference pipeline): this package knows nothing of ``tracker``.
"""

from slamscale.batch.engine import ClusterConfig, Engine, TaskFailedError, dask_client, run_tasks, task_map
from slamscale.batch.plan import BatchPlan, load_plan
from slamscale.batch.runner import BatchRunSummary, TaskResult, TaskSpec, TaskStatus, run_batch

__all__ = ["BatchPlan", "BatchRunSummary", "ClusterConfig", "Engine", "TaskFailedError", "TaskResult", "TaskSpec",
           "TaskStatus", "dask_client", "load_plan", "run_batch", "run_tasks", "task_map"]
