"""Run a batch plan: one task per (sequence, configuration), each recorded as a row as soon as it finishes.

The task function is injected (``slamscale`` knows nothing of the pipeline that runs a sequence: the CLI passes
one): ``task_fn(spec: TaskSpec) -> TaskResult``. It runs on a Dask worker, writes its report into
``spec.report_dir`` and returns the row's metrics; raising (or its worker dying) makes the row "failed" with the
error, and the other tasks go on. A task whose key (sequence content hash, configuration hash) already has a row is
skipped, a failed one too unless ``retry_failed``; a row of the same sequence path and configuration name with an
older key (the recording or the configuration changed) is replaced when the new row lands.
"""

from __future__ import annotations

import enum
import logging
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Mapping

from slamscale.batch.engine import TaskOutcome, iter_outcomes
from slamscale.batch.folder import HASH_CACHE_NAME, claim_results_folder, report_path
from slamscale.batch.hashing import ContentHasher, config_hash
from slamscale.batch.plan import BatchPlan
from slamscale.batch.table import METRIC_COLUMNS, ResultsTable

log = logging.getLogger(__name__)

__all__ = ["BatchRunSummary", "TaskResult", "TaskSpec", "TaskStatus", "run_batch"]


class TaskStatus(enum.Enum):
    OK = "ok"                                 # the pipeline ran and wrote its report
    NEVER_INITIALISED = "never_initialised"   # it ran, but the tracker never initialised a map (e.g. a static camera)
    FAILED = "failed"                         # the task raised or its worker died: see the row's error


@dataclass(frozen=True)
class TaskSpec:
    """What a worker gets: the sequence, the effective configuration and where to write the report."""

    sequence: str
    sequence_path: str
    sequence_hash: str
    config_name: str
    config_hash: str
    config: Any
    report_dir: str

    @property
    def key(self) -> tuple[str, str]:
        return self.sequence_hash, self.config_hash


@dataclass(frozen=True)
class TaskResult:
    """What a task function returns: OK or NEVER_INITIALISED (a task fails by raising) and the metric columns."""

    status: TaskStatus
    metrics: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.status is TaskStatus.FAILED:
            raise ValueError("a task fails by raising, not by returning TaskStatus.FAILED")
        unknown = sorted(set(self.metrics) - METRIC_COLUMNS)
        if unknown:
            raise ValueError(f"unknown metric column(s) {unknown}; known: {sorted(METRIC_COLUMNS)}")


@dataclass(frozen=True)
class BatchRunSummary:
    results_dir: Path
    planned: int
    skipped: int           # already done (including failed ones not retried)
    skipped_failed: int    # of those, failed earlier (use retry_failed)
    duplicates: int        # tasks identical to another of the plan (same content and configuration): run once
    ran: int
    ok: int
    never_initialised: int
    failed: int
    elapsed_s: float


def _row(spec: TaskSpec, outcome: TaskOutcome, folder: Path) -> dict[str, Any]:
    row: dict[str, Any] = {
        "sequence": spec.sequence, "sequence_path": spec.sequence_path, "sequence_hash": spec.sequence_hash,
        "config": spec.config_name, "config_hash": spec.config_hash, "worker": outcome.worker,
        "run_time_s": outcome.elapsed_s, "finished_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    result, error = outcome.value, outcome.error
    if error is None and not isinstance(result, TaskResult):
        error = f"the task function returned {type(result).__name__}, not a TaskResult"
    if error is not None:
        return {**row, "status": TaskStatus.FAILED.value, "error": error}
    report = Path(spec.report_dir)
    return {**row, **result.metrics, "status": result.status.value,
            "report": str(report.relative_to(folder.resolve())) if report.exists() else None}


def run_batch(plan: BatchPlan, out_dir: str | Path, task_fn: Callable[[TaskSpec], TaskResult], *, client: Any = None,
              retry_failed: bool = False, on_start: Callable[[int, int], None] | None = None,
              on_row: Callable[[dict], None] | None = None) -> BatchRunSummary:
    """Run ``plan`` into the results folder ``out_dir`` on the Dask ``client`` (None: in this process).

    on_start(tasks to run, tasks skipped) is called once the plan's tasks are known; on_row(row) after each row is
    saved.
    """
    start = time.perf_counter()
    with claim_results_folder(out_dir, [s.path for s in plan.sequences]) as folder:
        table = ResultsTable(folder)
        hasher = ContentHasher(folder / HASH_CACHE_NAME)
        sequence_hash = {seq.path: hasher.hash(seq.path) for seq in plan.sequences}
        hasher.save()
        specs: dict[tuple[str, str], TaskSpec] = {}
        duplicates = 0
        for seq, cfg, effective in plan.tasks():
            sh, ch = sequence_hash[seq.path], config_hash(effective)
            if (sh, ch) in specs:
                first = specs[(sh, ch)]
                log.warning("sequence %r under %r is the same task as %r under %r (same content and configuration): "
                            "run once", seq.label, cfg.name, first.sequence, first.config_name)
                duplicates += 1
                continue
            rel = report_path(seq.label, sh, cfg.name, ch)
            specs[(sh, ch)] = TaskSpec(seq.label, str(seq.path), sh, cfg.name, ch, effective,
                                       str(folder.resolve() / rel))
        older: dict[tuple[str, str], list] = {}
        for row in table.rows():
            older.setdefault((row["sequence_path"], row["config"]), []).append(table.key(row))
        todo, skipped, skipped_failed = [], 0, 0
        for key, spec in specs.items():
            row = table.get(key)
            if row is None or (retry_failed and row["status"] == TaskStatus.FAILED.value):
                todo.append(spec)
            else:
                skipped += 1
                skipped_failed += row["status"] == TaskStatus.FAILED.value
        log.info("%d tasks planned: %d to run, %d done earlier", len(specs), len(todo), skipped)
        if on_start is not None:
            on_start(len(todo), skipped)
        counts = dict.fromkeys(TaskStatus, 0)
        for outcome in iter_outcomes(task_fn, todo, client):
            spec = todo[outcome.index]
            row = _row(spec, outcome, folder)
            stale = [k for k in older.get((spec.sequence_path, spec.config_name), []) if k != spec.key]
            table.put(row, replaces=stale)
            table.save()
            counts[TaskStatus(row["status"])] += 1
            if row["status"] == TaskStatus.FAILED.value:
                log.warning("%s under %s failed: %s", spec.sequence, spec.config_name, row["error"])
            if on_row is not None:
                on_row(row)
    return BatchRunSummary(folder, len(specs), skipped, skipped_failed, duplicates, len(todo),
                           counts[TaskStatus.OK], counts[TaskStatus.NEVER_INITIALISED], counts[TaskStatus.FAILED],
                           time.perf_counter() - start)
