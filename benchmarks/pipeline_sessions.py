"""The whole pipeline on rendered AR sessions: simulated N900 phone (per-unit calibration with hysteresis and gravity
compensation), orbit over a table top, 6 s at 30 fps; tracker + iSAM2 (and batch) + DFF at every AF lock.

    python -m benchmarks.pipeline_sessions [--seeds 10]     # writes benchmarks/results/pipeline_sessions.json
    python -m benchmarks.pipeline_sessions --engine dask --workers 2   # the sessions as tasks on Dask (same results;
                                                                       # per-session times then share the cores)

Reports per session the metric scale error (Sim(3) scale - 1), the SE(3) ATE, the DFF readings used and whether the
scale error lies within 2 reported sigmas (the smallest relative sigma of the used readings, a conservative proxy for
the map's scale sigma).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

from slamscale.batch import run_tasks
from slamscale.io_utils import write_json_atomic
from slamscale.sequences import read_session
from slamscale.session_sim import simulate_session
from tracker.pipeline import PipelineConfig, run_pipeline
from slamscale.online_dff import DffReadingStatus
from tracker.local_mapping import BackendKind
from tracker.mapping_worker import MappingMode
from tracker.report import evaluate_result

OUT = Path(__file__).resolve().parent / "results" / "pipeline_sessions.json"


CASES = [(m, mode) for m in ("incremental", "batch") for mode in ("deterministic", "parallel")]


def _session_rows(seed: int, duration_s: float, modes: tuple[str, ...]) -> list[dict]:
    """Simulate session ``seed`` and run both mappings in each mapping mode on it (one task)."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / f"s{seed}"
        t0 = time.perf_counter()
        simulate_session(d, trajectory="orbit", duration_s=duration_s, seed=seed)
        t_sim = time.perf_counter() - t0
        seq = read_session(d)
        for mapping, mode in [c for c in CASES if c[1] in modes]:
            t0 = time.perf_counter()
            r = run_pipeline(seq, PipelineConfig(mode=MappingMode(mode)).with_backend(BackendKind(mapping)))
            ev = evaluate_result(r, seq.groundtruth)
            used = [u for u in r.dff if u.status is DffReadingStatus.USED]
            rel_sigma = min(u.observation.relative_sigma for u in used) if used else None
            rows.append({
                "seed": seed, "mapping": mapping, "mode": mode, "metric": r.is_metric,
                "scale_error": None if ev is None else ev["scale_error"],
                "ate_se3_mm": None if ev is None else ev["ate_se3_mm"],
                "dff_used": len(used), "dff_total": len(r.dff),
                "relative_sigma": rel_sigma,
                "within_2_sigma": None if rel_sigma is None or ev is None
                else abs(ev["scale_error"]) <= 2 * rel_sigma,
                "simulate_s": t_sim, "pipeline_s": time.perf_counter() - t0,
                "tracking_median_ms": float(np.median(r.frame_times_ms)),
                "tracking_p95_ms": float(np.percentile(r.frame_times_ms, 95)),
            })
    return rows


def run(seeds: int, duration_s: float = 6.0, engine: str = "serial", workers: int | None = None,
        modes: tuple[str, ...] = ("deterministic", "parallel")) -> dict:
    rows = [row for rows in run_tasks(partial(_session_rows, duration_s=duration_s, modes=modes), range(seeds), engine,
                                      workers) for row in rows]
    for row in rows:
        print(f"seed {row['seed']} {row['mapping']:11s} {row['mode']:13s} scale error {100 * row['scale_error']:+.2f} %  ATE "
              f"{row['ate_se3_mm']:.1f} mm  DFF used {row['dff_used']}/{row['dff_total']}", flush=True)
    summary = {}
    for mapping, mode in [c for c in CASES if c[1] in modes]:
        sel = [r for r in rows if r["mapping"] == mapping and r["mode"] == mode and r["metric"]]
        e = np.array([abs(r["scale_error"]) for r in sel])
        summary[f"{mapping}/{mode}"] = {
            "sessions": sum(r["mapping"] == mapping and r["mode"] == mode for r in rows), "metric": len(sel),
            "median_abs_scale_error": float(np.median(e)), "max_abs_scale_error": float(np.max(e)),
            "mean_abs_scale_error": float(np.mean(e)),
            "fraction_within_2_percent": float(np.mean(e <= 0.02)),
            "fraction_within_2_sigma": float(np.mean([r["within_2_sigma"] for r in sel])),
            "median_ate_se3_mm": float(np.median([r["ate_se3_mm"] for r in sel])),
            "median_pipeline_s": float(np.median([r["pipeline_s"] for r in sel])),
            "median_tracking_p95_ms": float(np.median([r["tracking_p95_ms"] for r in sel])),
        }
    return {"benchmark": "pipeline_sessions", "duration_s": duration_s, "trajectory": "orbit", "module": "n900",
            "summary": summary, "runs": rows}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--engine", choices=("serial", "dask"), default="serial")
    ap.add_argument("--workers", type=int, default=None, help="Dask local workers (default: the CPUs)")
    ap.add_argument("--modes", nargs="+", default=["deterministic", "parallel"], choices=("deterministic", "parallel"),
                    help="mapping modes (parallel runs are timing-dependent: run them on a quiet machine, serially)")
    args = ap.parse_args(argv)
    out = run(args.seeds, engine=args.engine, workers=args.workers, modes=tuple(args.modes))
    write_json_atomic(OUT, out)
    for mapping, s in out["summary"].items():
        print(f"{mapping:25s} median |scale err| {100 * s['median_abs_scale_error']:.2f} %  max "
              f"{100 * s['max_abs_scale_error']:.2f} %  within 2 %: {100 * s['fraction_within_2_percent']:.0f} %  "
              f"within 2 sigma: {100 * s['fraction_within_2_sigma']:.0f} %  ATE {s['median_ate_se3_mm']:.1f} mm")
    return out


if __name__ == "__main__":
    main()
