"""The reference paper's N900 depth-from-focus study in simulation: the paper's modes 1, 2 and 2 + one-step (AF-lock
readings) against our focus sweep with a sub-step peak fit, on the same 4 simulated phones, 70-500 mm, 20
repetitions per distance (``slamscale.dff_experiment``).

Run from the repository root: ``python -m benchmarks.dff_accuracy [--quick] [--engine dask --workers 2]`` (the
phones' sessions as tasks on Dask: identical results). Writes
benchmarks/results/dff_accuracy.json (``--quick``: dff_accuracy_quick.json) and the plots
dff_accuracy_fig2.png (lens position vs distance, paper Figure 2), dff_accuracy_fig3.png (relative depth error per
phone, a panel per method, paper Figure 3) and dff_accuracy_max_error.png (max error per method vs distance).
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
from pathlib import Path

from slamscale.batch import task_map
from slamscale.dff_experiment import DffExperimentConfig, run_dff_experiment
from slamscale.io_utils import write_json_atomic
from slamscale.plots import save_experiment_figures

logger = logging.getLogger("benchmarks.dff_accuracy")
RESULTS = Path(__file__).resolve().parent / "results"


def write_plots(result, stem: str) -> list[Path]:
    return save_experiment_figures(result, RESULTS, stem)


def main(quick: bool = False, engine: str = "serial", workers: int | None = None) -> dict:
    config = DffExperimentConfig.quick() if quick else DffExperimentConfig.full()
    load_before = os.getloadavg()[0]
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    bars: dict = {}

    def progress(stage: str, done: int, total: int) -> None:
        if tqdm is None:
            return
        if stage not in bars:
            bars[stage] = tqdm(total=total, desc=stage, leave=True)
        bars[stage].update(done - bars[stage].n)
        if done == total:
            bars[stage].close()

    with task_map(engine, workers) as map_tasks:
        result = run_dff_experiment(config, progress=progress, map_tasks=map_tasks)
    out = result.to_dict()
    out["machine"] = {"platform": platform.platform(), "python": platform.python_version(),
                      "cpu_count": os.cpu_count(), "load_1min_before": load_before,
                      "load_1min_after": os.getloadavg()[0]}
    out["table"] = result.table()
    stem = "dff_accuracy_quick" if quick else "dff_accuracy"
    write_json_atomic(RESULTS / f"{stem}.json", out)
    for p in write_plots(result, stem):
        logger.info("wrote %s", p)
    print(result.table())
    print(f"timing: {result.timing_s}")
    return out


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the quick preset (2 phones, 5 distances, 3 reps)")
    parser.add_argument("--engine", choices=("serial", "dask"), default="serial")
    parser.add_argument("--workers", type=int, default=None, help="Dask local workers (default: the CPUs)")
    args = parser.parse_args()
    main(args.quick, args.engine, args.workers)
