"""``slamscale batch`` and ``slamscale batch-report``: many recordings under many configurations, on Dask.

The composition root of the batch: ``slamscale.batch`` runs tasks and records rows; the task that runs one sequence
through the reference pipeline (``pipeline_task``) lives here, because only the CLI may import ``tracker``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from slamscale.batch.runner import TaskResult, TaskSpec, TaskStatus
from slamscale.cli._common import CliError

EXIT_TASKS_FAILED = 3
MATCH_TOLERANCE_S = 0.02  # as the report's evaluation


def add_batch_parsers(sub, add_common) -> None:
    fmt = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser("batch", formatter_class=fmt, help="run many sequences under many configurations on Dask",
                       epilog="example:\n  slamscale batch docs/examples/batch_plan.toml --out batch-results/\n"
                              "  slamscale batch plan.toml --out results/ --scheduler tcp://scheduler-host:8786\n"
                              "The plan file format is in the README (section 'Batch evaluation'). Exit code 3: the "
                              "batch ran but some tasks failed (see the results table).")
    p.add_argument("plan", type=Path, help="plan file (TOML): sequences and configurations")
    p.add_argument("--out", type=Path, required=True, help="results folder (created, or reused by a re-run)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="address of a running Dask scheduler (default: a local cluster on this machine); its workers "
                        "must see the plan's paths and the results folder at the same paths")
    p.add_argument("--workers", type=int, default=None, help="local workers (default: the CPUs this process may use)")
    p.add_argument("--memory-limit", default="auto", metavar="BYTES",
                   help="memory limit per local worker, e.g. 4GiB (default: auto, the machine's memory shared out; "
                        "none: no limit); a worker over it is restarted and its task recorded as failed")
    p.add_argument("--retry-failed", action="store_true", help="run again the tasks recorded as failed")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_common(p)

    p = sub.add_parser("batch-report", formatter_class=fmt, help="summarise a batch results folder",
                       epilog="example:\n  slamscale batch-report batch-results/\n"
                              "Prints per configuration the median / p90 of |scale error|, ATE, |drift| and run time, "
                              "and writes RESULTS_DIR/summary/ (summary.json and two plots).")
    p.add_argument("results", type=Path, help="results folder written by slamscale batch")
    add_common(p)


# --- the task: one sequence through the reference pipeline (runs on a Dask worker) -------------------------------
def pipeline_task(spec: TaskSpec) -> TaskResult:
    """Run ``spec``'s sequence through ``tracker.pipeline.run_pipeline`` and write its report."""
    from dataclasses import replace

    from slamscale.cli.pipeline_commands import for_pipeline
    from slamscale.sequences import open_sequence
    from tracker.mapping_worker import MappingMode
    from tracker.pipeline import run_pipeline
    from tracker.report import write_report

    sequence = open_sequence(spec.sequence_path)
    # each task has a core of its own already: its mapping runs in the task's process, keyframe by keyframe (a
    # mapping worker beside it would only compete with the other tasks and make the result depend on timing)
    result = run_pipeline(for_pipeline(sequence, spec.config), replace(spec.config, mode=MappingMode.DETERMINISTIC))
    summary = write_report(spec.report_dir, result, sequence.groundtruth, spec.sequence)
    status = TaskStatus.NEVER_INITIALISED if result.init_frame is None else TaskStatus.OK
    return TaskResult(status, pipeline_metrics(summary, result.trajectory, sequence.groundtruth))


def pipeline_metrics(summary: dict, trajectory, groundtruth) -> dict[str, Any]:
    """The result row's metric columns from the report summary (tracker.report.summary_dict) and the trajectory."""
    from slamscale.evaluation import ScaleDriftStatus, evaluate, matched

    metric = bool(summary["metric"])
    out: dict[str, Any] = {
        "metric": metric, "frames": summary["frames"], "tracked_frames": summary["tracked_frames"],
        "initialised_at_frame": summary["initialised_at_frame"], "keyframes": summary["keyframes"],
        "map_points": summary["map_points"], "dff_used": summary["dff_observations_used"],
    }
    ev = summary.get("evaluation")
    if ev is not None:  # ground truth and >= 3 tracked poses
        out["ate_sim3_mm"] = ev["ate_sim3_mm"]
        if metric:
            out["scale_error"], out["ate_se3_mm"] = ev["scale_error"], ev["ate_se3_mm"]
        out["distance_m"] = matched(groundtruth, trajectory, MATCH_TOLERANCE_S)[0].path_length_m()
        drift = evaluate(groundtruth, trajectory, max_difference_s=MATCH_TOLERANCE_S).scale_drift
        if drift.status is ScaleDriftStatus.OK:
            out["drift_percent_per_m"] = drift.drift_percent_per_m
    return out


# --- commands -----------------------------------------------------------------------------------------------------
def _memory_limit(text: str) -> str | None:
    if text.lower() == "none":
        return None
    if text != "auto":
        from dask.utils import parse_bytes

        try:
            parse_bytes(text)
        except (ValueError, TypeError):
            raise CliError(f"--memory-limit must be a size such as 4GiB, auto or none, got {text!r}") from None
    return text


def cmd_batch(args) -> int:
    import distributed  # noqa: F401 - sets up its logger on import, which the next line then quietens

    from slamscale.batch import ClusterConfig, dask_client, load_plan, run_batch
    from slamscale.batch.engine import dashboard_address
    from slamscale.cli.config_commands import config_class

    # Dask logs every cluster event at INFO (and a harmless traceback when the client closes): only errors, unless -vv
    logging.getLogger("distributed").setLevel(logging.INFO if args.verbose >= 2 else logging.ERROR)
    cluster = ClusterConfig(workers=args.workers, memory_limit=_memory_limit(args.memory_limit),
                            scheduler=args.scheduler)
    plan = load_plan(args.plan, config_class("pipeline"), "pipeline")
    print(f"plan {args.plan}: {len(plan.sequences)} sequence(s) x {len(plan.configs)} configuration(s)",
          file=sys.stderr)
    bar: dict = {}
    with dask_client(cluster) as client:
        workers = len(client.scheduler_info()["workers"])
        where = "local cluster" if args.scheduler is None else f"scheduler {args.scheduler}"
        link = dashboard_address(client)
        print(f"Dask {where}: {workers} worker(s); dashboard: "
              f"{link or 'not running (install bokeh for the Dask dashboard)'}", file=sys.stderr)

        def on_start(todo: int, skipped: int) -> None:
            if skipped:
                print(f"{skipped} task(s) done earlier are skipped", file=sys.stderr)
            if not args.no_progress and todo:
                from tqdm import tqdm

                bar["bar"] = tqdm(total=todo, desc="batch", unit="task", file=sys.stderr)
            bar["failed"] = 0

        def on_row(row: dict) -> None:
            bar["failed"] += row["status"] == TaskStatus.FAILED.value
            if "bar" in bar:
                bar["bar"].set_postfix(failed=bar["failed"], refresh=False)
                bar["bar"].update(1)

        try:
            summary = run_batch(plan, args.out, pipeline_task, client=client, retry_failed=args.retry_failed,
                                on_start=on_start, on_row=on_row)
        finally:
            if "bar" in bar:
                bar["bar"].close()
    print(f"{summary.planned} task(s): {summary.ran} ran ({summary.ok} ok, {summary.never_initialised} never "
          f"initialised, {summary.failed} failed), {summary.skipped} done earlier"
          + (f" ({summary.skipped_failed} of them failed: --retry-failed runs them again)"
             if summary.skipped_failed else "")
          + (f", {summary.duplicates} duplicate(s) of another task" if summary.duplicates else "")
          + f"; {summary.elapsed_s:.1f} s")
    print(f"results in {summary.results_dir}/results.parquet (and results.csv); summary: slamscale batch-report "
          f"{summary.results_dir}")
    return EXIT_TASKS_FAILED if summary.failed else 0


def cmd_batch_report(args) -> int:
    from slamscale.batch.folder import existing_results_folder
    from slamscale.batch.summary import format_summaries, summarise, write_summary
    from slamscale.batch.table import read_rows

    folder = existing_results_folder(args.results)
    rows = read_rows(folder)
    if not rows:
        raise CliError(f"{folder} holds no results yet")
    print(format_summaries(summarise(rows)))
    failed = [r for r in rows if r["status"] == TaskStatus.FAILED.value]
    for r in failed[:10]:
        print(f"failed: {r['sequence']} under {r['config']}: {r['error']}")
    if len(failed) > 10:
        print(f"... and {len(failed) - 10} more failed task(s) (see results.csv)")
    paths = write_summary(folder / "summary", rows)
    print(f"wrote {', '.join(str(p) for p in paths)}")
    return 0
