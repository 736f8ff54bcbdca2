"""Summary, targets and plots of ``benchmarks.scale_drift`` (split off to keep the session logic readable).

Plot functions take an ``ax``; matplotlib is imported lazily in ``write_plots``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def _stats(values) -> dict:
    a = np.abs(np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float))
    if a.size == 0:
        return dict(n=0, median=math.nan, p90=math.nan, max=math.nan)
    return dict(n=int(a.size), median=float(np.median(a)), p90=float(np.percentile(a, 90)), max=float(a.max()))


def summarise(results: list[dict]) -> dict:
    """Medians over sessions (absolute values) per variant, iSAM2 vs batch, timing, and the targets."""
    variants = sorted({v for r in results for v in r["variants"]})
    per = {}
    for v in variants:
        runs = [r["variants"][v] for r in results if v in r["variants"]]
        ok = [x for x in runs if x["status"] == "ok"]
        per[v] = dict(
            n_sessions=len(runs), n_ok=len(ok), failures=[x["status"] for x in runs if x["status"] != "ok"],
            init_scale_error=_stats(x["init_scale_error"] for x in ok),
            scale_error_2s=_stats(x["scale_error_2s"] for x in ok),
            final_scale_error=_stats(x["final_scale_error"] for x in ok),
            online_drift_percent_per_m=_stats(x["online_drift_percent_per_m"] for x in ok),
            final_map_drift_percent_per_m=_stats(x["final_map_drift_percent_per_m"] for x in ok),
            update_time_s_at_150=_stats(x["update_time_s_at_timing_keyframe"] for x in ok),
            readings_per_session=float(np.mean([x["n_readings_ok"] for x in ok]))
            if ok and ok[0]["n_readings_ok"] is not None else None,
            rejected_readings=int(sum(x["n_readings_rejected"] for x in ok)),
        )
    compare = {}
    for mode in ("init", "refocus"):
        diffs, ratios = [], []
        for r in results:
            a, b = r["variants"].get(f"isam2/{mode}"), r["variants"].get(f"batch/{mode}")
            if a and b and a["status"] == b["status"] == "ok":
                diffs.append((1 + a["final_scale_error"]) / (1 + b["final_scale_error"]) - 1)
                if a["timing_keyframe"] and b["timing_keyframe"]:
                    ratios.append(a["update_time_s_at_timing_keyframe"] / b["update_time_s_at_timing_keyframe"])
        compare[mode] = dict(final_scale_isam2_vs_batch=_stats(diffs), isam2_over_batch_time_at_150=_stats(ratios))
    g = lambda v, k: per.get(v, {}).get(k, {}).get("median", math.nan)  # noqa: E731
    targets = dict(
        init_scale_error_median_le_2pct=dict(measured=g("isam2/init", "init_scale_error"), target=0.02),
        refocus_drift_percent_per_m_le_1=dict(measured=g("isam2/refocus", "online_drift_percent_per_m"), target=1.0),
        isam2_final_scale_within_0p5pct_of_batch=dict(
            measured=max(compare[m]["final_scale_isam2_vs_batch"]["median"] for m in compare), target=0.005),
        isam2_update_le_tenth_of_batch_at_150=dict(
            measured=max(compare[m]["isam2_over_batch_time_at_150"]["median"] for m in compare), target=0.1),
    )
    for t in targets.values():
        t["met"] = bool(t["measured"] <= t["target"])
    return dict(variants=per, isam2_vs_batch=compare, targets=targets)


def plot_scale_error(ax, results: list[dict], mode: str, axis: str = "time_s") -> None:
    """Scale error (%) against time (s) or distance (m) for every session: iSAM2 lines, batch dots."""
    for r in results:
        for mapper, style in (("isam2", dict(lw=0.8, alpha=0.6)), ("batch", dict(ls="none", marker=".", ms=3))):
            v = r["variants"].get(f"{mapper}/{mode}")
            if v and v["curve"]:
                ax.plot([c[axis] for c in v["curve"]], [100 * c["scale_error"] for c in v["curve"]], **style)
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("time (s)" if axis == "time_s" else "distance travelled (m)")
    ax.set_ylabel("scale error (%)")
    ax.set_title(f"DFF {'at initialisation only' if mode == 'init' else 'at every refocus'} "
                 "(lines iSAM2, dots batch)")


def plot_update_times(ax, results: list[dict]) -> None:
    """Update time per keyframe (s, log) against the number of keyframes in the map."""
    for r in results:
        for v, style in (("isam2/refocus", dict(color="C0", lw=0.5, alpha=0.5)),
                         ("batch/refocus", dict(color="C3", ls="none", marker=".", ms=3))):
            x = r["variants"].get(v)
            if x and x["update_times"]:
                ax.plot([u["n_keyframes"] for u in x["update_times"]], [u["seconds"] for u in x["update_times"]],
                        **style)
    ax.set_yscale("log")
    ax.set_xlabel("keyframes in the map")
    ax.set_ylabel("update time (s)")
    ax.set_title("iSAM2 update (blue) vs batch LM solve (red), DFF at every refocus")


def write_plots(results: list[dict], out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for axis, name in (("time_s", "time"), ("distance_m", "distance")):
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
        for ax, mode in zip(axes, ("init", "refocus")):
            plot_scale_error(ax, results, mode, axis)
        fig.tight_layout()
        fig.savefig(out_dir / f"scale_drift_{name}.png", dpi=110)
        plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    plot_update_times(ax, results)
    fig.tight_layout()
    fig.savefig(out_dir / "scale_drift_timing.png", dpi=110)
    plt.close(fig)
