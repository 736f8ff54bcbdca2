"""The headline comparison through the real tracker: how the metric scale drifts under incremental (iSAM2) and batch
mapping, with one DFF reading at initialisation or a reading at every refocus, on a long rendered AR session.

    python -m benchmarks.scale_drift_tracker [--duration 300] [--mode deterministic] [--reuse RESULTS.json]

Each run is ``slamscale run SESSION --mapping M --dff-readings P --mapping-mode X`` (benchmarks.long_session's
harness). Drift is measured two ways: on the final trajectory (``slamscale.evaluation.scale_drift``: the Sim(3) scale
over 1 m windows of ground-truth path, fitted linearly against the distance travelled, in % per metre) and online
(the scale of the last 10 s of keyframes at each moment of the run against ground truth, ``local_scale_error``, whose
slope against the distance travelled is the online drift). The geometric benchmark (``benchmarks.scale_drift``) makes
the same comparison on simulated tracks without images. Writes benchmarks/results/scale_drift_tracker.json and
scale_drift_tracker.png. A run that ``benchmarks.long_session`` already made (same session, mapper, mode and DFF
policy, in its results file ``--reuse``, by default benchmarks/results/long_session.json) is taken from there and
marked so, not run again.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from benchmarks.long_session import DEFAULT_SESSIONS, RESULTS, ensure_session, run_once
from slamscale.io_utils import write_json_atomic
from slamscale.trajectory import Trajectory


def _online_drift(row: dict, session: Path) -> dict:
    """Slope of the online local scale error against the ground-truth distance travelled (% per m)."""
    history = [(t, e) for t, _, e in row.get("scale_history", []) if e is not None]
    if len(history) < 3:
        return {"online_drift_percent_per_m": None}
    gt = Trajectory.read_tum(session / "groundtruth.txt")
    dist = gt.cumulative_distance_m()
    t = np.array([h[0] for h in history])
    d = np.interp(t, gt.timestamps_s, dist)
    e = 100.0 * np.array([h[1] for h in history])
    slope = float(np.polyfit(d, e, 1)[0]) if np.ptp(d) > 0 else math.nan
    return {"online_drift_percent_per_m": slope, "online_distance_m": [round(float(x), 3) for x in d],
            "online_local_scale_error_percent": [round(float(x), 3) for x in e]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=int, default=300)
    ap.add_argument("--mode", choices=("deterministic", "parallel"), default="deterministic")
    ap.add_argument("--sessions-dir", type=Path, default=DEFAULT_SESSIONS)
    ap.add_argument("--reuse", type=Path, default=RESULTS / "long_session.json")
    args = ap.parse_args(argv)
    session = ensure_session(args.sessions_dir, args.duration)
    done = json.loads(args.reuse.read_text())["runs"] if args.reuse and args.reuse.exists() else []
    rows = []
    for mapper in ("incremental", "batch"):
        for policy in ("until-metric", "every"):
            same = [dict(r, reused_from=args.reuse.name) for r in done
                    if (r["duration_s"], r["mapper"], r["mode"], r["dff_readings"])
                    == (float(args.duration), mapper, args.mode, policy) and r["exit_code"] == 0]
            row = same[0] if same else run_once(session, mapper, args.mode, policy, float(args.duration))
            row.update(_online_drift(row, session))
            row.pop("rss_timeline_mb", None)
            rows.append(row)
            print(f"{mapper:11s} dff {policy:12s} exit {row['exit_code']}  final-trajectory drift "
                  f"{_fmt(row.get('drift_percent_per_m'))} %/m  online drift {_fmt(row.get('online_drift_percent_per_m'))}"
                  f" %/m  median |local scale error| {_fmt(100 * (row.get('median_abs_local_scale_error') or math.nan))} %"
                  f"  final scale error {_fmt(100 * (row.get('scale_error') or math.nan))} %", flush=True)
    result = {"session": f"long{args.duration}", "mode": args.mode, "runs": rows}
    write_json_atomic(RESULTS / "scale_drift_tracker.json", result)
    _plot(rows)
    return result


def _fmt(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:+.3f}"


def _plot(rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r in rows:
        if r.get("online_distance_m"):
            ax.plot(r["online_distance_m"], r["online_local_scale_error_percent"], lw=1,
                    label=f"{r['mapper']}, DFF {r['dff_readings']}")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("distance travelled (ground truth) [m]")
    ax.set_ylabel("scale error of the last 10 s of keyframes [%]")
    ax.set_title("metric scale along the session, through the real tracker")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / "scale_drift_tracker.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
