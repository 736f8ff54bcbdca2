"""The tracker and its mapping on the two real KITTI odometry excerpts (``../shared/data/kitti_odometry_2x51``):
Sim(3) ATE as a fraction of the ground-truth path length (issue 14's target: <= 0.5 %).

    python -m benchmarks.kitti_odometry [--modes deterministic parallel] [--config FILE|PRESET] [--out FILE]

Per excerpt and mapping mode (iSAM2, ``run_pipeline`` with the default configuration or ``--config``; no DFF: outdoor distances are
far beyond its range, so the map stays up to scale): frames tracked, the initialisation frame, keyframes, map points,
Sim(3) ATE (``tracker.report.evaluate_result``) in metres and as % of the path. Writes
benchmarks/results/kitti_odometry.json.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from slamscale.config import resolve_config
from slamscale.io_utils import write_json_atomic
from slamscale.sequences import open_sequence
from tracker.mapping_worker import MappingMode
from tracker.pipeline import PipelineConfig, run_pipeline
from tracker.report import evaluate_result

REPO = Path(__file__).resolve().parent.parent
DATA = REPO.parent / "shared" / "data" / "kitti_odometry_2x51"
OUT = REPO / "benchmarks" / "results" / "kitti_odometry.json"


def run_excerpt(folder: Path, mode: MappingMode, base: PipelineConfig = PipelineConfig()) -> dict:
    seq = open_sequence(folder)
    t0 = time.perf_counter()
    res = run_pipeline(seq, replace(base, mode=mode))
    wall = time.perf_counter() - t0
    ev = evaluate_result(res, seq.groundtruth) or {}
    gt = seq.groundtruth.positions_m
    path_m = float(np.sum(np.linalg.norm(np.diff(gt, axis=0), axis=1)))
    ate_m = None if ev.get("ate_sim3_mm") is None else ev["ate_sim3_mm"] / 1000.0
    return {"excerpt": folder.name, "mode": mode.value, "frames": int(res.n_frames), "tracked": int(res.n_tracked),
            "init_frame": res.init_frame, "keyframes": None if res.keyframes is None else len(res.keyframes.timestamps_s),
            "map_points": int(len(res.points_world)), "path_m": path_m, "ate_sim3_m": ate_m,
            "ate_percent_of_path": None if ate_m is None else 100.0 * ate_m / path_m,
            "matched_poses": ev.get("matched_poses"), "earlier_maps": len(res.earlier_maps), "wall_s": wall,
            "notes": list(res.notes)}


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--modes", nargs="+", default=["deterministic", "parallel"])
    parser.add_argument("--config", default=None, metavar="FILE|PRESET",
                        help="pipeline configuration of every run (e.g. benchmarks/configs/map_search.toml)")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    base = resolve_config(PipelineConfig, "pipeline", args.config)
    rows = []
    for name in ("a", "b"):
        for mode in args.modes:
            row = run_excerpt(DATA / name, MappingMode(mode), base)
            rows.append(row)
            print(f"KITTI {name} {mode:13s} tracked {row['tracked']}/{row['frames']} (init at {row['init_frame']}), "
                  f"Sim(3) ATE {row['ate_sim3_m']:.3f} m = {row['ate_percent_of_path']:.2f} % of {row['path_m']:.1f} m",
                  flush=True)
    write_json_atomic(args.out, {"benchmark": "kitti_odometry", "data": str(DATA.relative_to(REPO.parent)),
                                 "config": args.config, "target_percent_of_path": 0.5, "runs": rows})
    return rows


if __name__ == "__main__":
    main()
