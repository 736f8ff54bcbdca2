"""The summary of a results folder: per configuration, the median and p90 of |scale error|, ATE, |drift| and run
time, and two plots (scale error per sequence, drift against distance travelled).

Statistics are over the rows where the quantity was measured: |scale error| and the SE(3) ATE over the rows whose
map became metric, |drift| over the rows with enough ground-truth path for two drift windows, run time over the
rows that ran to the end (ok and never initialised).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from slamscale.batch.runner import TaskStatus
from slamscale.io_utils import atomic_path, write_json_atomic

__all__ = ["ConfigSummary", "Stat", "format_summaries", "plot_drift_against_distance",
           "plot_scale_error_per_sequence", "summarise", "write_summary"]


@dataclass(frozen=True)
class Stat:
    n: int
    median: float | None
    p90: float | None

    @classmethod
    def of(cls, values: Sequence[float | None]) -> "Stat":
        x = np.array([v for v in values if v is not None], dtype=float)
        if x.size == 0:
            return cls(0, None, None)
        return cls(int(x.size), float(np.median(x)), float(np.percentile(x, 90)))


@dataclass(frozen=True)
class ConfigSummary:
    config: str
    tasks: int
    ok: int
    never_initialised: int
    failed: int
    metric: int
    abs_scale_error_percent: Stat
    ate_se3_mm: Stat
    abs_drift_percent_per_m: Stat
    run_time_s: Stat


def _abs(v: float | None) -> float | None:
    return None if v is None else abs(v)


def summarise(rows: Sequence[dict[str, Any]]) -> tuple[ConfigSummary, ...]:
    """One summary per configuration name, in the order the configurations first appear."""
    out = []
    for name in dict.fromkeys(r["config"] for r in rows):
        sel = [r for r in rows if r["config"] == name]
        metric = [r for r in sel if r["metric"]]
        status = [TaskStatus(r["status"]) for r in sel]
        ran = [r for r, st in zip(sel, status) if st is not TaskStatus.FAILED]
        out.append(ConfigSummary(
            name, len(sel), status.count(TaskStatus.OK), status.count(TaskStatus.NEVER_INITIALISED),
            status.count(TaskStatus.FAILED),
            len(metric),
            Stat.of([None if r["scale_error"] is None else 100.0 * abs(r["scale_error"]) for r in metric]),
            Stat.of([r["ate_se3_mm"] for r in metric]),
            Stat.of([_abs(r["drift_percent_per_m"]) for r in ran]),
            Stat.of([r["run_time_s"] for r in ran]),
        ))
    return tuple(out)


def _cell(stat: Stat, fmt: str) -> str:
    if stat.n == 0:
        return "-"
    return f"{stat.median:{fmt}} / {stat.p90:{fmt}}"


def format_summaries(summaries: Sequence[ConfigSummary]) -> str:
    """A table: one line per configuration; statistics as median / p90."""
    head = ("configuration", "tasks", "ok", "never init", "failed", "metric", "|scale err| %", "ATE SE(3) mm",
            "|drift| %/m", "run time s")
    lines = [(s.config, str(s.tasks), str(s.ok), str(s.never_initialised), str(s.failed), str(s.metric),
              _cell(s.abs_scale_error_percent, ".2f"), _cell(s.ate_se3_mm, ".1f"),
              _cell(s.abs_drift_percent_per_m, ".2f"), _cell(s.run_time_s, ".1f")) for s in summaries]
    widths = [max(len(r[i]) for r in [head, *lines]) for i in range(len(head))]
    fmt = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    return "\n".join([fmt(head), *(fmt(r) for r in lines), "(statistics: median / p90)"])


def plot_scale_error_per_sequence(ax, rows: Sequence[dict[str, Any]]) -> None:
    """Scale error (%) of every metric row, sequences along x, a marker series per configuration."""
    sequences = list(dict.fromkeys(r["sequence"] for r in rows))
    configs = list(dict.fromkeys(r["config"] for r in rows))
    plotted = False
    for k, name in enumerate(configs):
        sel = [r for r in rows if r["config"] == name and r["metric"] and r["scale_error"] is not None]
        if sel:
            offset = (k - (len(configs) - 1) / 2) * 0.8 / max(len(configs), 1)
            ax.plot([sequences.index(r["sequence"]) + offset for r in sel], [100 * r["scale_error"] for r in sel],
                    "o", ms=5, label=name)
            plotted = True
    if not plotted:
        ax.text(0.5, 0.5, "no metric map", ha="center", va="center", transform=ax.transAxes)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xticks(range(len(sequences)))
    ax.set_xticklabels(sequences, rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("scale error [%] (Sim(3) scale - 1)")
    ax.set_title("metric scale error per sequence")
    if plotted:
        ax.legend(loc="best", fontsize=8)


def plot_drift_against_distance(ax, rows: Sequence[dict[str, Any]]) -> None:
    """Scale drift (%/m) against the ground-truth distance travelled, one marker series per configuration."""
    plotted = False
    for name in dict.fromkeys(r["config"] for r in rows):
        sel = [r for r in rows if r["config"] == name and r["drift_percent_per_m"] is not None
               and r["distance_m"] is not None]
        if sel:
            ax.plot([r["distance_m"] for r in sel], [r["drift_percent_per_m"] for r in sel], "o", ms=5, label=name)
            plotted = True
    if not plotted:
        ax.text(0.5, 0.5, "no sequence long enough for a drift estimate", ha="center", va="center",
                transform=ax.transAxes)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("distance travelled [m] (ground truth)")
    ax.set_ylabel("scale drift [% per m]")
    ax.set_title("scale drift against distance")
    if plotted:
        ax.legend(loc="best", fontsize=8)


def write_summary(folder: str | Path, rows: Sequence[dict[str, Any]]) -> list[Path]:
    """``folder/summary.json`` and the two plots (PNG, written whole or not at all); returns their paths."""
    from matplotlib.figure import Figure

    folder = Path(folder)
    summaries = summarise(rows)
    paths = [folder / "summary.json"]
    write_json_atomic(paths[0], {"configurations": [asdict(s) for s in summaries],
                                 "statistics": "median and p90 over the rows where the quantity was measured"})
    for name, draw in (("scale_error_per_sequence.png", plot_scale_error_per_sequence),
                       ("drift_against_distance.png", plot_drift_against_distance)):
        fig = Figure(figsize=(7, 4.5))
        draw(fig.subplots(), rows)
        fig.tight_layout()
        with atomic_path(folder / name) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
        paths.append(folder / name)
    return paths
