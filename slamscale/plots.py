"""Plot functions for the depth-from-focus study, each drawing on a given matplotlib ``ax`` (imported lazily: the
library does not need matplotlib). Styled after the reference paper's Figure 2 (lens position vs distance per phone
with the fitted mode-1 and mode-2 curves) and Figure 3 (relative depth error vs distance, one line per phone)."""

from __future__ import annotations

from typing import Any

import numpy as np

from slamscale.errors import InvalidInputError

__all__ = ["plot_lens_position_curves", "plot_relative_depth_error", "plot_max_error_by_method"]


def _colours(n: int) -> list:
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    return [cmap(i % 10) for i in range(n)]


def _nan(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=float)


def plot_lens_position_curves(ax: Any, result, *, reading: str = "af_lock") -> Any:
    """Figure 2: mean lens position per phone vs distance (markers), each phone's mode-1 two-point curve (thin
    lines) and the pooled mode-2 hyperbola (dashed). ``reading``: "af_lock" (the paper's) or "sweep" (our peaks,
    with our per-phone calibration curves)."""
    if reading not in ("af_lock", "sweep"):
        raise InvalidInputError(f"reading must be 'af_lock' or 'sweep', got {reading!r}")
    c = result.lens_curves
    dists = np.asarray(c["distances_mm"], float)
    grid = np.asarray(c["grid_mm"], float)
    means = c["af_lock_mean_position_per_phone" if reading == "af_lock" else "sweep_peak_mean_position_per_phone"]
    curves = c["mode1_position_per_phone"] if reading == "af_lock" else c["ours_position_per_phone"]
    colours = _colours(len(means))
    for ph, (row, curve, col) in enumerate(zip(means, curves, colours)):
        ax.plot(dists, _nan(row), "o", ms=4, color=col, label=f"phone {ph + 1} mean")
        ax.plot(grid, _nan(curve), "-", lw=0.9, color=col,
                label="mode 1 (2-point)" if ph == 0 and reading == "af_lock" else
                ("ours (per-phone fit)" if ph == 0 else None))
    if reading == "af_lock":
        ax.plot(grid, _nan(c["mode2_position"]), "k--", lw=1.2, label="mode 2 (pooled a/u + b)")
    ax.set_xlabel("object distance u [mm]")
    ax.set_ylabel("lens position [ticks]")
    ax.set_title("AF-lock lens position" if reading == "af_lock" else "sweep-peak lens position")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return ax


def plot_relative_depth_error(ax: Any, result, method: str) -> Any:
    """Figure 3: per phone, the mean |relative depth error| (%) over the repetitions at each distance (solid) and
    the maximum (dotted), for ``method`` (a key of the result's methods)."""
    m = result.method(method)
    rows = m.summary["per_distance"]
    dists = np.array([r["distance_mm"] for r in rows], float)
    n_phones = len(rows[0]["per_phone"]) if rows else 0
    for ph, col in zip(range(n_phones), _colours(n_phones)):
        mean = _nan([r["per_phone"][ph]["mean_abs_rel_error_pct"] for r in rows])
        mx = _nan([r["per_phone"][ph]["max_abs_rel_error_pct"] for r in rows])
        ax.plot(dists, mean, "-o", ms=3, color=col, label=f"phone {ph + 1}")
        ax.plot(dists, mx, ":", lw=0.9, color=col)
    ax.set_xlabel("object distance u [mm]")
    ax.set_ylabel("|relative depth error| [%]")
    ax.set_title(m.label, fontsize=8)
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, title="solid: mean, dotted: max", title_fontsize=6)
    return ax


def plot_max_error_by_method(ax: Any, result) -> Any:
    """Maximum |relative depth error| (%) over all phones and repetitions vs distance, one line per method."""
    for m, col in zip(result.methods, _colours(len(result.methods))):
        rows = m.summary["per_distance"]
        ax.plot([r["distance_mm"] for r in rows], _nan([r["max_abs_rel_error_pct"] for r in rows]), "-o", ms=3,
                color=col, label=m.label)
    ax.set_xlabel("object distance u [mm]")
    ax.set_ylabel("max |relative depth error| [%]")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=6)
    return ax


def _save(fig, path) -> None:
    from slamscale.io_utils import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def save_experiment_figures(result, out_dir, stem: str = "dff_accuracy") -> list:
    """Write the study's three figures (paper Figure 2 and 3 style, max error per method) as PNG into ``out_dir``;
    each file whole or not at all. Returns their paths."""
    from pathlib import Path

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    from matplotlib.figure import Figure  # no pyplot: no backend, no global figure state

    paths = []
    fig = Figure(figsize=(11, 4.2))
    axes = fig.subplots(1, 2)
    plot_lens_position_curves(axes[0], result, reading="af_lock")
    plot_lens_position_curves(axes[1], result, reading="sweep")
    fig.tight_layout()
    paths.append(out_dir / f"{stem}_fig2.png")
    _save(fig, paths[-1])

    keys = [m.key for m in result.methods]
    cols = 3
    rows = (len(keys) + cols - 1) // cols
    fig = Figure(figsize=(13, 3.8 * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, key in zip(axes.flat, keys):
        plot_relative_depth_error(ax, result, key)
    for ax in list(axes.flat)[len(keys):]:
        ax.set_visible(False)
    fig.tight_layout()
    paths.append(out_dir / f"{stem}_fig3.png")
    _save(fig, paths[-1])

    fig = Figure(figsize=(7, 4.5))
    ax = fig.subplots()
    plot_max_error_by_method(ax, result)
    fig.tight_layout()
    paths.append(out_dir / f"{stem}_max_error.png")
    _save(fig, paths[-1])
    return paths
