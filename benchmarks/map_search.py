"""Tracking against the map: the search of the map's points after every keyframe (``tracker.map_search``) on and off,
on rendered long sessions, through the real tracker and mapper.

    python -m benchmarks.map_search [--sessions-dir DIR] [--duration 60] [--seeds 0 1 2 3 4]
                                    [--mappers incremental batch] [--jobs 1] [--out benchmarks/results/map_search.json]
                                    [--config FILE]

Each run is ``tracker.pipeline.run_pipeline`` in deterministic mode with one DFF reading (``dff_readings
until-metric``: after it the scale rests on the map alone, so it drifts as the map does). Per run: the map points the
tracker made, the mean number of keyframes that observed each, the points found again and merged by the search, the
final metric scale error, the scale drift of the final trajectory (``slamscale.evaluation.scale_drift``: the Sim(3)
scale over 1 m windows of ground-truth path against the distance travelled, % per m) and the Sim(3) ATE. The session
of seed 0 is ``long{D}`` (``benchmarks.long_session``'s), the others ``long{D}_s{seed}``; missing ones are rendered.
Five sessions by default: a single session's drift changes by several times under small changes of the search (two
commits differing only in the KLT trace back to the keyframe gave 0.15 and 1.54 %/m on session 1).
``--config FILE``: the "on" runs take the file's ``[tracker.map_search]`` and ``[mapping.refind]`` (e.g.
``benchmarks/configs/map_search_patch.toml``, the warped-patch matcher; ``benchmarks/configs/refind.toml``, the
mapper's re-find alone, ``tracker.refind``); without it they are the ORB search; the "off" runs are the defaults.
Writes benchmarks/results/map_search.json (or ``--out``).
"""

from __future__ import annotations

import argparse
import math
import subprocess
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.long_session import _SLAMSCALE, DEFAULT_SESSIONS, machine
from slamscale.config import resolve_config
from slamscale.evaluation import matched, scale_drift
from slamscale.io_utils import write_json_atomic
from slamscale.sequences import read_session
from tracker.local_mapping import BackendKind
from tracker.mapping_worker import MappingMode
from tracker.pipeline import DffReadingPolicy, PipelineConfig, run_pipeline
from tracker.report import evaluate_result

OUT = Path(__file__).resolve().parent / "results" / "map_search.json"


def _session(sessions_dir: Path, duration_s: int, seed: int) -> Path:
    path = sessions_dir / (f"long{duration_s}" if seed == 0 else f"long{duration_s}_s{seed}")
    if not (path / "session.json").exists():
        sessions_dir.mkdir(parents=True, exist_ok=True)
        print(f"rendering {path} ...", flush=True)
        subprocess.run(_SLAMSCALE + ["simulate", "--trajectory", "long", "--duration-s", str(duration_s), "--seed",
                                     str(seed), "--out", str(path), "--no-progress"], check=True)
    return path


def run_once(session: Path, mapper: str, search: bool, config_file: str | None = None) -> dict:
    config = replace(PipelineConfig(mode=MappingMode.DETERMINISTIC).with_backend(BackendKind(mapper)),
                     dff_readings=DffReadingPolicy.UNTIL_METRIC)
    if search and config_file is not None:  # the file's search and re-find, as it sets them
        on = resolve_config(PipelineConfig, "pipeline", config_file)
        config = replace(config, tracker=replace(config.tracker, map_search=on.tracker.map_search),
                         mapping=replace(config.mapping, refind=on.mapping.refind))
    elif search:
        config = replace(config, tracker=replace(config.tracker, map_search=replace(config.tracker.map_search,
                                                                                    enabled=True)))
    seq = read_session(session)
    t0 = time.perf_counter()
    result = run_pipeline(seq, config)
    wall = time.perf_counter() - t0
    ev = evaluate_result(result, seq.groundtruth)
    stats = result.mapping_stats
    row = {"session": session.name, "mapper": mapper, "search": search, "wall_s": wall, "frames": result.n_frames,
           "tracked_frames": result.n_tracked, "points_made": stats.points_made,
           "observations_per_point": stats.observations_per_point, "points_found_again": stats.points_found_again,
           "points_merged": stats.points_merged, "live_points": int(len(result.points_world)),
           "metric": result.is_metric, "re_initialisations": len(result.earlier_maps),
           "scale_error": None if ev is None else ev["scale_error"],
           "ate_sim3_mm": None if ev is None else ev["ate_sim3_mm"]}
    if result.trajectory is not None:
        gt_m, est_m = matched(seq.groundtruth, result.trajectory, 0.02)
        drift = scale_drift(gt_m, est_m, window=1.0)
        row["drift_percent_per_m"] = None if math.isnan(drift.drift_percent_per_m) else drift.drift_percent_per_m
        row["path_length_m"] = float(gt_m.cumulative_distance_m()[-1])
    return row


def _summary(rows: list[dict]) -> dict:
    out = {}
    for mapper in sorted({r["mapper"] for r in rows}):
        pairs = []
        for s in sorted({r["session"] for r in rows}):
            on = [r for r in rows if (r["session"], r["mapper"], r["search"]) == (s, mapper, True)]
            off = [r for r in rows if (r["session"], r["mapper"], r["search"]) == (s, mapper, False)]
            if on and off:
                pairs.append((on[0], off[0]))
        if not pairs:
            continue
        ratio = lambda key: [a[key] / b[key] for a, b in pairs if a.get(key) and b.get(key)]  # noqa: E731
        absol = lambda key, i: [abs(p[i][key]) for p in pairs if p[i].get(key) is not None]  # noqa: E731
        out[mapper] = {
            "sessions": len(pairs),
            "observations_per_point_ratio": ratio("observations_per_point"),
            "points_made_ratio": ratio("points_made"),
            "abs_drift_percent_per_m_on": absol("drift_percent_per_m", 0),
            "abs_drift_percent_per_m_off": absol("drift_percent_per_m", 1),
            "abs_scale_error_on": absol("scale_error", 0), "abs_scale_error_off": absol("scale_error", 1)}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions-dir", type=Path, default=DEFAULT_SESSIONS)
    ap.add_argument("--duration", type=int, default=60)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--mappers", nargs="+", default=["incremental", "batch"], choices=["incremental", "batch"])
    ap.add_argument("--jobs", type=int, default=1, help="runs in parallel processes (deterministic runs: the numbers "
                                                        "do not depend on it, only the wall times)")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--config", default=None, metavar="FILE",
                    help="pipeline configuration whose [tracker.map_search] and [mapping.refind] the 'on' runs use")
    args = ap.parse_args(argv)
    sessions = [_session(args.sessions_dir, args.duration, s) for s in args.seeds]
    plan = [(session, mapper, search, args.config) for session in sessions for mapper in args.mappers
            for search in (False, True)]
    rows = []
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for row in pool.map(run_once, *zip(*plan)):  # in the plan's order
            rows.append(row)
            print(f"{row['session']:12s} {row['mapper']:11s} search {'on ' if row['search'] else 'off'}  points "
                  f"{row['points_made']:6d}  views/point {row['observations_per_point']:5.2f}  found "
                  f"{row['points_found_again']:6d}  merged {row['points_merged']:4d}  scale {_pct(row['scale_error'])}"
                  f"  drift {_fmt(row.get('drift_percent_per_m'))} %/m  ATE Sim(3) {_fmt(row['ate_sim3_mm'])} mm"
                  f"  ({row['wall_s']:.0f} s)", flush=True)
            result = {"benchmark": "map_search", "machine": machine(), "duration_s": args.duration, "jobs": args.jobs,
                      "config": args.config, "runs": rows,
                      "summary": _summary(rows)}
            write_json_atomic(args.out, result)
    for mapper, s in result["summary"].items():
        print(f"{mapper}: views/point x{np.median(s['observations_per_point_ratio']):.2f}, points made "
              f"x{np.median(s['points_made_ratio']):.2f}, median |drift| {np.median(s['abs_drift_percent_per_m_off']):.3f}"
              f" -> {np.median(s['abs_drift_percent_per_m_on']):.3f} %/m, median |scale error| "
              f"{100 * np.median(s['abs_scale_error_off']):.2f} -> {100 * np.median(s['abs_scale_error_on']):.2f} %")
    return result


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:+.3f}"


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:+.2f} %"


if __name__ == "__main__":
    main()
