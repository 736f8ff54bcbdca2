"""The reference paper's N900 depth-from-focus study in simulation: the paper's modes 1, 2 and 2 + one-step (AF-lock
readings) against our focus sweep with a sub-step peak fit, on the same 4 simulated phones, 70-500 mm, 20
repetitions per distance (``slamscale.dff_experiment``).

Run from the repository root: ``python -m benchmarks.dff_accuracy [--quick]``. Writes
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

from slamscale.dff_experiment import DffExperimentConfig, run_dff_experiment
from slamscale.io_utils import atomic_path, write_json_atomic
from slamscale.plots import plot_lens_position_curves, plot_max_error_by_method, plot_relative_depth_error

logger = logging.getLogger("benchmarks.dff_accuracy")
RESULTS = Path(__file__).resolve().parent / "results"


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def write_plots(result, stem: str) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    plot_lens_position_curves(axes[0], result, reading="af_lock")
    plot_lens_position_curves(axes[1], result, reading="sweep")
    fig.tight_layout()
    paths.append(RESULTS / f"{stem}_fig2.png")
    _save(fig, paths[-1])
    plt.close(fig)

    keys = [m.key for m in result.methods]
    cols = 3
    rows = (len(keys) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(13, 3.8 * rows), squeeze=False)
    for ax, key in zip(axes.flat, keys):
        plot_relative_depth_error(ax, result, key)
    for ax in list(axes.flat)[len(keys):]:
        ax.set_visible(False)
    fig.tight_layout()
    paths.append(RESULTS / f"{stem}_fig3.png")
    _save(fig, paths[-1])
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4.5))
    plot_max_error_by_method(ax, result)
    fig.tight_layout()
    paths.append(RESULTS / f"{stem}_max_error.png")
    _save(fig, paths[-1])
    plt.close(fig)
    return paths


def main(quick: bool = False) -> dict:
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
        bars[stage].update(1)
        if done == total:
            bars[stage].close()

    result = run_dff_experiment(config, progress=progress)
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
    main(parser.parse_args().quick)
