"""Task functions for the batch tests (a module of its own: Dask workers import it by name)."""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass
from pathlib import Path

from slamscale.batch import TaskResult, TaskSpec, TaskStatus


@dataclass(frozen=True)
class ToyConfig:
    """fail_while: a file; while it exists the tasks of sequences named raise-* and kill-* fail."""

    fail_while: str = ""
    level: int = 1


def toy_task(spec: TaskSpec) -> TaskResult:
    """By the sequence's label: ok-* -> OK, static-* -> NEVER_INITIALISED, raise-* raises, kill-* kills its worker
    (only on a Dask worker: in the test process it raises instead)."""
    failing = bool(spec.config.fail_while) and Path(spec.config.fail_while).exists()
    if spec.sequence.startswith("raise-") and failing:
        raise ValueError(f"boom in {spec.sequence}")
    if spec.sequence.startswith("kill-") and failing:
        from distributed import get_worker

        get_worker()  # ValueError outside a worker: never kill the test process
        os.kill(os.getpid(), signal.SIGKILL)
    Path(spec.report_dir).mkdir(parents=True, exist_ok=True)
    (Path(spec.report_dir) / "summary.json").write_text("{}\n")
    if spec.sequence.startswith("static-"):
        return TaskResult(TaskStatus.NEVER_INITIALISED, {"metric": False, "frames": 10})
    return TaskResult(TaskStatus.OK, {"metric": True, "frames": 10, "scale_error": 0.01 * spec.config.level})


def square(x: int) -> int:
    return x * x


def fail_on_three(x: int) -> int:
    if x == 3:
        raise KeyError(x)
    return x
