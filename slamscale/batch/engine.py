"""Many independent tasks on Dask distributed, or one after another in this process: the same results either way.

A task is a picklable function applied to one item (a module-level function: workers import it by name). On Dask
every worker is a separate process with one thread, so a worker runs one task at a time with the same code and the
same seeds as a serial run: the results are identical, only their completion order differs.

- ``task_map(engine, workers)``: a context manager yielding ``map_tasks(fn, items, progress=None) -> list`` (results
  in input order; a task's exception is raised, as in a plain loop), for code that runs many sessions.
- ``run_tasks(fn, items, engine=..., workers=...)``: the same for one call.
- ``dask_client(ClusterConfig(...))`` and ``iter_outcomes(fn, items, client)``: the batch runner's pieces; an outcome
  carries a task's failure (its exception, or its worker's death) instead of raising, so one bad task never stops
  the others.

A local cluster (the default) is a ``distributed.LocalCluster`` of ``workers`` processes (default: the CPUs this
process may use), one thread each, with a memory limit per worker (the nanny restarts a worker that exceeds it; its
task becomes a failed outcome), the scheduler and dashboard on free local ports, no retry of a task whose worker
died, and single-threaded numeric libraries in the workers (the tasks are the
parallelism). ``ClusterConfig(scheduler=ADDRESS)`` uses a running cluster as it is configured instead.
"""

from __future__ import annotations

import enum
import logging
import math
import os
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator, Protocol, Sequence

from slamscale.errors import InvalidInputError, SlamScaleError

log = logging.getLogger(__name__)

__all__ = ["ClusterConfig", "Engine", "TaskFailedError", "TaskMap", "TaskOutcome", "dask_client", "dashboard_address",
           "default_workers", "iter_outcomes", "run_tasks", "task_map"]

Progress = Callable[[int, int], None]

# one task per worker process and one thread per task: keep the libraries from starting thread pools of their own
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                     "OPENCV_FOR_THREADS_NUM": "1"}


class Engine(enum.Enum):
    SERIAL = "serial"  # in this process, one task after another
    DASK = "dask"      # on Dask distributed (a local cluster unless a scheduler address is given)


class TaskFailedError(SlamScaleError):
    """A task run on Dask raised or its worker died (the message carries the task's error)."""


@dataclass(frozen=True)
class ClusterConfig:
    """workers: local worker processes (None: the CPUs this process may use); memory_limit: per local worker, in
    Dask's syntax ("4GiB", "auto": the machine's memory shared out, None: no limit); scheduler: the address of a
    running Dask scheduler to use instead of a local cluster."""

    workers: int | None = None
    memory_limit: str | None = "auto"
    scheduler: str | None = None

    def __post_init__(self) -> None:
        if self.workers is not None and (isinstance(self.workers, bool) or int(self.workers) != self.workers
                                         or self.workers < 1):
            raise InvalidInputError(f"workers must be a positive integer, got {self.workers!r}")


@dataclass(frozen=True)
class TaskOutcome:
    """What became of task ``index``: its value, or ``error`` (one line: the exception and where it was raised, or
    that the worker died). ``elapsed_s``: the task's own run time (None when its worker died)."""

    index: int
    value: Any = None
    error: str | None = None
    worker: str | None = None
    elapsed_s: float | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


class TaskMap(Protocol):
    def __call__(self, fn: Callable[[Any], Any], items: Sequence[Any], progress: Progress | None = None) -> list:
        ...


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


@contextmanager
def dask_client(cluster: ClusterConfig = ClusterConfig()) -> Iterator[Any]:
    """A ``distributed.Client`` on a new local cluster (closed on exit) or on ``cluster.scheduler``."""
    import dask
    from distributed import Client, LocalCluster

    if cluster.scheduler is not None:
        try:
            client = Client(cluster.scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise InvalidInputError(f"cannot reach the Dask scheduler at {cluster.scheduler}: {exc}") from None
        with client:
            yield client
        return
    # a task whose worker died is failed, not retried on the next worker (which it would likely kill too)
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with LocalCluster(n_workers=cluster.workers or default_workers(), threads_per_worker=1, processes=True,
                          memory_limit=cluster.memory_limit or 0, dashboard_address=":0", scheduler_port=0,
                          silence_logs=logging.ERROR, env=dict(SINGLE_THREAD_ENV)) as local, Client(local) as client:
            yield client


def dashboard_address(client: Any) -> str | None:
    """The Dask dashboard's address, or None when it is not running (it needs the ``bokeh`` package)."""
    import importlib.util

    if importlib.util.find_spec("bokeh") is None:
        return None
    return client.dashboard_link


def _timed_call(fn: Callable[[Any], Any], item: Any) -> tuple[Any, str | None, str | None, float]:
    """Runs in the worker: (value, error, worker address, elapsed). The error is caught here so that it comes back
    as text, whatever the exception type (some cannot be pickled)."""
    try:
        from distributed import get_worker

        worker = get_worker().address
    except (ImportError, ValueError):
        worker = None
    start = time.perf_counter()
    try:
        value, error = fn(item), None
    except Exception as exc:  # noqa: BLE001 - a task's failure is its outcome
        value, error = None, _describe_exception(exc)
    return value, error, worker, time.perf_counter() - start


def _describe_exception(exc: BaseException) -> str:
    """``Type: message (file:line in function)`` of the innermost frame."""
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" ({os.path.basename(frames[-1].filename)}:{frames[-1].lineno} in {frames[-1].name})" if frames else ""
    message = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {message}{where}" if message else f"{type(exc).__name__}{where}"


def _lost_worker_error(exc: BaseException) -> str:
    from distributed import KilledWorker

    if isinstance(exc, KilledWorker):
        return ("the worker running this task died (killed, over its memory limit, or crashed); "
                f"{_describe_exception(exc)}")
    return _describe_exception(exc)


def iter_outcomes(fn: Callable[[Any], Any], items: Iterable[Any], client: Any = None) -> Iterator[TaskOutcome]:
    """Run ``fn`` on every item and yield an outcome per task as it finishes: on the Dask ``client``, or one after
    another in this process when it is None. Exceptions become failed outcomes (KeyboardInterrupt stops).

    On Dask, only as many tasks as the cluster has threads are submitted at a time (the next one when one finishes),
    so a worker holds only the task it runs: a worker that dies takes no other task down with it, and the scheduler
    never holds thousands of waiting tasks.
    """
    items = list(items)
    if client is None:
        for i, item in enumerate(items):
            value, error, _, elapsed = _timed_call(fn, item)
            yield TaskOutcome(i, value, error, None, elapsed)
        return
    from distributed import as_completed

    waiting = iter(enumerate(items))
    running: dict[str, tuple[int, Any]] = {}  # future key -> (item index, future)
    capacity = {"threads": 1, "asked_s": -math.inf}

    def threads() -> int:  # the cluster's threads, asked at most once a second (workers come, go and restart)
        now = time.monotonic()
        if now - capacity["asked_s"] >= 1.0:
            capacity["threads"], capacity["asked_s"] = max(1, sum(client.nthreads().values())), now
        return capacity["threads"]

    def submit_up_to_capacity() -> list:
        new = []
        while len(running) < threads():
            nxt = next(waiting, None)
            if nxt is None:
                break
            future = client.submit(_timed_call, fn, nxt[1], pure=False)
            running[future.key] = (nxt[0], future)
            new.append(future)
        return new

    completed = as_completed(submit_up_to_capacity())
    try:
        for future in completed:
            i, _ = running.pop(future.key)
            if future.status == "finished":
                value, error, worker, elapsed = future.result()
                outcome = TaskOutcome(i, value, error, worker, elapsed)
            else:  # the worker died (KilledWorker) or the task was cancelled
                try:
                    exc = future.exception()
                except Exception as cancelled:  # noqa: BLE001 - CancelledError and friends
                    exc = cancelled
                outcome = TaskOutcome(i, None, _lost_worker_error(exc))
            future.release()
            completed.update(submit_up_to_capacity())
            yield outcome
    finally:
        client.cancel([f for _, f in running.values()])


@contextmanager
def task_map(engine: Engine | str = Engine.SERIAL, workers: int | None = None, *,
             scheduler: str | None = None) -> Iterator[TaskMap]:
    """Yield ``map_tasks(fn, items, progress=None) -> list`` running on ``engine`` (one cluster for every call inside
    the block). A failed task raises: its own exception when serial, TaskFailedError with its error on Dask."""
    try:
        engine = Engine(engine)
    except ValueError:
        raise InvalidInputError(f"unknown engine {engine!r}; choose one of {[e.value for e in Engine]}") from None
    if engine is Engine.SERIAL:
        def serial(fn, items, progress=None):
            items, out = list(items), []
            for item in items:
                out.append(fn(item))
                if progress is not None:
                    progress(len(out), len(items))
            return out

        yield serial
        return
    with dask_client(ClusterConfig(workers=workers, scheduler=scheduler)) as client:
        def on_dask(fn, items, progress=None):
            items = list(items)
            results: list = [None] * len(items)
            for done, outcome in enumerate(iter_outcomes(fn, items, client), start=1):
                if not outcome.ok:
                    raise TaskFailedError(f"task {outcome.index} of {len(items)} ({getattr(fn, '__name__', fn)}) "
                                          f"failed: {outcome.error}")
                results[outcome.index] = outcome.value
                if progress is not None:
                    progress(done, len(items))
            return results

        yield on_dask


def run_tasks(fn: Callable[[Any], Any], items: Sequence[Any], engine: Engine | str = Engine.SERIAL,
              workers: int | None = None, *, scheduler: str | None = None, progress: Progress | None = None) -> list:
    """``[fn(item) for item in items]`` on ``engine`` (Dask: a local cluster of ``workers`` for this call)."""
    with task_map(engine, workers, scheduler=scheduler) as map_tasks:
        return map_tasks(fn, items, progress)
