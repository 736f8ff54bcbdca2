"""Long AR sessions through ``slamscale run``, as a user runs them: wall time, tracking latency, memory, metric scale.

    python -m benchmarks.long_session [--durations 30 60 120 300] [--mappers incremental batch]
                                      [--modes parallel deterministic] [--dff every until-metric] [--config FILE|PRESET]
                                      [--real-time]

Sessions are rendered once with ``slamscale simulate --trajectory long --duration-s D`` into ``--sessions-dir``
(default ``~/.cache/slamscale-benchmarks/long``: outside the repository, 300 s is about 1.2 GB). Each run is the
command ``slamscale run SESSION --mapping M --mapping-mode X --dff-readings P`` in a subprocess; the harness samples
the resident memory of the whole process tree (tracking process + mapping worker) every 0.2 s from /proc, and reads
the report the command wrote (``summary.json``, ``trajectory.txt``).

Per run: exit code; wall time against the video's duration; tracking latency per frame (median / p95 / max, wall
clock and the tracking thread's CPU time); frame reading time; peak RSS (sum over the tree) and RSS at the end;
the metric scale error (Sim(3) of the whole trajectory); the scale over time (``scale_over_time`` of the report:
``local_scale_error``, the Sim(3) scale of the keyframes of the last 10 s, i.e. the map where the camera is), its
median |.|; scale drift of the final trajectory (``slamscale.evaluation.scale_drift`` over 1 m windows of
ground-truth path: the slope in %/m); the DFF readings used / rejected / skipped; the mapper's statistics.
Writes benchmarks/results/long_session.json (``--out``) and the plots beside it, named after it
(long_session_{memory,latency,scale}.png).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import numpy as np

from slamscale.evaluation import matched, scale_drift
from slamscale.io_utils import write_json_atomic
from slamscale.trajectory import Trajectory

RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_SESSIONS = Path.home() / ".cache" / "slamscale-benchmarks" / "long"
_SLAMSCALE = [sys.executable, "-c", "import sys; from slamscale.cli import main; sys.exit(main())"]


def ensure_session(sessions_dir: Path, duration_s: int) -> Path:
    """The rendered long session of ``duration_s`` seconds (rendered now when missing)."""
    path = sessions_dir / f"long{duration_s}"
    if not (path / "session.json").exists():
        sessions_dir.mkdir(parents=True, exist_ok=True)
        print(f"rendering a {duration_s} s long session into {path} ...", flush=True)
        subprocess.run(_SLAMSCALE + ["simulate", "--trajectory", "long", "--duration-s", str(duration_s), "--out",
                                     str(path), "--no-progress"], check=True)
    return path


def _tree_rss_bytes(pid: int) -> int:
    """Resident memory of ``pid`` and all its descendants (sum of VmRSS), 0 when gone."""
    total, stack = 0, [pid]
    while stack:
        p = stack.pop()
        try:
            with open(f"/proc/{p}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1]) * 1024
                        break
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    stack.extend(int(c) for c in f.read().split())
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
    return total


def run_once(session: Path, mapper: str, mode: str, dff: str, duration_s: float, config: str | None = None,
             real_time: bool = False) -> dict:
    """One ``slamscale run`` (with ``--config config`` if given, ``--real-time`` if asked) under the memory sampler;
    the report's numbers."""
    with tempfile.TemporaryDirectory(prefix="slamscale-long-") as tmp:
        out = Path(tmp) / "report"
        cmd = _SLAMSCALE + ["run", str(session), "--out", str(out), "--mapping", mapper, "--mapping-mode", mode,
                            "--dff-readings", dff, "--no-progress"] + (["--config", config] if config else []) + (
                               ["--real-time"] if real_time else [])
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        rss = []
        while proc.poll() is None:
            rss.append((time.perf_counter() - t0, _tree_rss_bytes(proc.pid)))
            time.sleep(0.2)
        wall = time.perf_counter() - t0
        stdout, stderr = proc.communicate()
        row = {"duration_s": duration_s, "mapper": mapper, "mode": mode, "dff_readings": dff, "real_time": real_time,
               "exit_code": proc.returncode, "wall_s": wall, "realtime_factor": wall / duration_s,
               "peak_rss_mb": max((r for _, r in rss), default=0) / 2 ** 20,
               "rss_timeline_mb": [(round(t, 1), round(r / 2 ** 20, 1)) for t, r in rss[::5]],
               "stderr_tail": stderr.strip().splitlines()[-3:]}
        summary_path = out / "summary.json"
        if proc.returncode != 0 or not summary_path.exists():
            row["error"] = stderr.strip()[-2000:]
            return row
        summary = json.loads(summary_path.read_text())
        row.update(_from_summary(summary))
        row.update(_drift(session, out))
        return row


def _from_summary(summary: dict) -> dict:
    ev = summary.get("evaluation") or {}
    history = summary.get("scale_over_time") or []
    local = np.array([h["local_scale_error"] for h in history if h.get("local_scale_error") is not None])
    total = np.array([h["scale_error"] for h in history])
    counts = summary.get("dff_readings") or {}
    return {
        "frames": summary["frames"], "tracked_frames": summary["tracked_frames"], "keyframes": summary["keyframes"],
        "map_points": summary["map_points"], "metric": summary["metric"], "timing": summary["timing"],
        "mapper_stats": summary.get("mapper"), "dff_counts": counts,
        "scale_error": ev.get("scale_error"), "ate_se3_mm": ev.get("ate_se3_mm"), "ate_sim3_mm": ev.get("ate_sim3_mm"),
        "matched_poses": ev.get("matched_poses"),
        "median_abs_local_scale_error": float(np.median(np.abs(local))) if local.size else None,
        "p90_abs_local_scale_error": float(np.percentile(np.abs(local), 90)) if local.size else None,
        "median_abs_scale_error_over_time": float(np.median(np.abs(total))) if total.size else None,
        "scale_history": [(round(h["timestamp_s"], 2), h["scale_error"], h.get("local_scale_error"))
                          for h in history],
        "earlier_maps": len(summary.get("earlier_maps", [])), "notes": summary.get("notes", []),
    }


def _drift(session: Path, report: Path) -> dict:
    est_path, gt_path = report / "trajectory.txt", session / "groundtruth.txt"
    if not est_path.exists() or not gt_path.exists():
        return {}
    gt_m, est_m = matched(Trajectory.read_tum(gt_path), Trajectory.read_tum(est_path), 0.02)
    if len(gt_m) < 10:
        return {}
    drift = scale_drift(gt_m, est_m, window=1.0)
    path_m = float(gt_m.cumulative_distance_m()[-1])
    return {"path_length_m": path_m, "drift_status": drift.status.value,
            "drift_percent_per_m": None if math.isnan(drift.drift_percent_per_m) else drift.drift_percent_per_m}


def _plots(rows: list[dict], out: Path) -> None:
    """The memory, latency and scale plots beside the results file ``out`` (``{out.stem}_memory.png`` ...)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r in rows:
        if r["rss_timeline_mb"]:
            t, m = zip(*r["rss_timeline_mb"])
            ax.plot(t, m, label=f"{r['duration_s']:g} s {r['mapper']} {r['mode']}")
    ax.axhline(1024, color="k", ls="--", lw=0.8, label="1 GB target")
    ax.set_xlabel("wall time [s]")
    ax.set_ylabel("resident memory, tracking + mapping [MB]")
    ax.legend(fontsize=6)
    ax.set_title("memory over a run")
    fig.tight_layout()
    fig.savefig(out.with_name(f"{out.stem}_memory.png"), dpi=110)
    plt.close(fig)

    ok = [r for r in rows if "timing" in r]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    labels = [f"{r['duration_s']:g}s\n{r['mapper'][:3]}\n{r['mode'][:3]}" for r in ok]
    x = np.arange(len(ok))
    for k, (key, name) in enumerate((("tracking_median_ms", "median"), ("tracking_p95_ms", "p95"),
                                     ("tracking_max_ms", "max"))):
        ax.bar(x + 0.27 * (k - 1), [r["timing"][key] for r in ok], 0.27, label=name)
    ax.axhline(25, color="k", ls="--", lw=0.8, label="p95 target 25 ms")
    ax.axhline(50, color="r", ls="--", lw=0.8, label="max target 50 ms")
    ax.set_xticks(x, labels, fontsize=6)
    ax.set_ylabel("tracking latency per frame [ms]")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out.with_name(f"{out.stem}_latency.png"), dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4.5))
    longest = max((r["duration_s"] for r in ok), default=0)
    for r in ok:
        if r["duration_s"] == longest and r["scale_history"]:
            t = [h[0] for h in r["scale_history"] if h[2] is not None]
            e = [100 * h[2] for h in r["scale_history"] if h[2] is not None]
            ax.plot(t, e, label=f"{r['mapper']} {r['mode']} dff {r['dff_readings']}", lw=1)
    ax.axhline(0, color="k", lw=0.8)
    for y in (-2, 2):
        ax.axhline(y, color="k", ls=":", lw=0.8)
    ax.set_xlabel("session time [s]")
    ax.set_ylabel("scale error of the last 10 s of keyframes [%]")
    ax.set_title(f"metric scale over the {longest:g} s session")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out.with_name(f"{out.stem}_scale.png"), dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--durations", type=int, nargs="+", default=[30, 60, 120, 300])
    parser.add_argument("--mappers", nargs="+", default=["incremental", "batch"])
    parser.add_argument("--modes", nargs="+", default=["parallel", "deterministic"])
    parser.add_argument("--dff", nargs="+", default=["every"], help="DFF reading policies to run")
    parser.add_argument("--sessions-dir", type=Path, default=DEFAULT_SESSIONS)
    parser.add_argument("--out", type=Path, default=RESULTS / "long_session.json")
    parser.add_argument("--config", default=None, metavar="FILE|PRESET",
                        help="pipeline configuration of every run (e.g. benchmarks/configs/map_search.toml)")
    parser.add_argument("--real-time", action="store_true",
                        help="play each session at its camera's rate (slamscale run --real-time: a live session's "
                             "time for the parallel mapper; the wall time is then the session's at least)")
    args = parser.parse_args(argv)
    rows = []
    for duration in args.durations:
        session = ensure_session(args.sessions_dir, duration)
        for mapper in args.mappers:
            for mode in args.modes:
                for dff in args.dff:
                    row = run_once(session, mapper, mode, dff, float(duration), args.config, args.real_time)
                    rows.append(row)
                    t = row.get("timing", {})
                    print(f"{duration:4d} s {mapper:11s} {mode:13s} dff {dff:12s} exit {row['exit_code']} "
                          f"wall {row['wall_s']:6.1f} s (x{row['realtime_factor']:.2f})  latency p50/p95/max "
                          f"{t.get('tracking_median_ms', math.nan):.1f}/{t.get('tracking_p95_ms', math.nan):.1f}/"
                          f"{t.get('tracking_max_ms', math.nan):.1f} ms  RSS {row['peak_rss_mb']:.0f} MB  scale "
                          f"{_pct(row.get('scale_error'))} local |.| median {_pct(row.get('median_abs_local_scale_error'))}",
                          flush=True)
                    write_json_atomic(args.out, {"machine": machine(), "config": args.config, "runs": rows})
    result = {"machine": machine(), "config": args.config, "runs": rows}
    write_json_atomic(args.out, result)
    _plots(rows, args.out)
    return result


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:+.2f} %"


PACKAGES = ("numpy", "scipy", "opencv-contrib-python-headless", "gtsam", "pycolmap")


def machine() -> dict:
    """Where a result was measured: cores, Python, the numerical packages' versions (a "deterministic" run need
    not repeat exactly with other versions or on another CPU: OpenCV and numpy pick SIMD paths by CPU and release),
    the CPU, the commit of this tree (with "+dirty" when it has changed or new files outside benchmarks/results;
    None outside a git checkout) and the load average when the result was written."""
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {"cpus": os.cpu_count(), "python": sys.version.split()[0],
            "cpu": _cpu_model() or platform.processor() or None, "packages": versions, "commit": _commit(),
            "load_average_at_end": os.getloadavg()}


def _cpu_model() -> str | None:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return None
    return next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), None)


def _commit() -> str | None:
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        status = subprocess.run(["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True,
                                check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    changed = [line[3:] for line in status.stdout.splitlines() if line.strip()]
    dirty = any(not path.strip('"').startswith("benchmarks/results/") for path in changed)  # results being written
    return head.stdout.strip() + ("+dirty" if dirty else "")


if __name__ == "__main__":
    main()
