"""Which of the long-session changes moved the short-session accuracy: ``benchmarks.pipeline_sessions``' rendered 6 s
orbit sessions (deterministic mode) with one change at a time undone.

    python -m benchmarks.pipeline_ablation [--seeds 10] [--mappers incremental] [--variants default no_caps ...]

Variants: ``default`` (today's configuration); ``no_caps`` (no cap on the observations per keyframe / keyframes per
point); ``no_cull`` (redundant keyframes stay in the graph); ``klt15`` (the 15 px KLT window of the first round);
``coc_video`` (the depth of field from two pixels of the recorded video instead of two native sensor pixels of the
focus measurement); ``first_round`` (all four undone). Per variant: median / mean / max |metric scale error| and the
median SE(3) and Sim(3) ATE over the sessions (the SE(3) ATE of a metric map includes its scale error; the Sim(3) one
does not). Sessions are rendered once into ``--sessions-dir``. Writes benchmarks/results/pipeline_ablation.json.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from slamscale.io_utils import write_json_atomic
from slamscale.sequences import read_session
from slamscale.session_sim import simulate_session
from tracker.local_mapping import BackendKind
from tracker.mapping_worker import MappingMode
from tracker.pipeline import PipelineConfig, run_pipeline
from tracker.report import evaluate_result

OUT = Path(__file__).resolve().parent / "results" / "pipeline_ablation.json"
DEFAULT_SESSIONS = Path.home() / ".cache" / "slamscale-benchmarks" / "orbit6"
VARIANTS = ("default", "no_caps", "no_cull", "klt15", "coc_video", "first_round")


def _config(variant: str, backend: BackendKind) -> tuple[PipelineConfig, bool]:
    """(the pipeline configuration, whether the depth of field uses the video's pixels) of ``variant``."""
    base = PipelineConfig(mode=MappingMode.DETERMINISTIC).with_backend(backend)
    m, t = base.mapping, base.tracker
    no_caps = dict(max_observations_per_keyframe=1_000_000, max_observations_per_point=0)
    klt15 = replace(t, klt=replace(t.klt, window_px=15))
    return {
        "default": (base, False),
        "no_caps": (replace(base, mapping=replace(m, **no_caps)), False),
        "no_cull": (replace(base, mapping=replace(m, cull_redundant_keyframes=False)), False),
        "klt15": (replace(base, tracker=klt15), False),
        "coc_video": (base, True),
        "first_round": (replace(base, mapping=replace(m, cull_redundant_keyframes=False, **no_caps), tracker=klt15),
                        True),
    }[variant]


def _session(sessions_dir: Path, seed: int, duration_s: float) -> Path:
    d = sessions_dir / f"s{seed}"
    if not (d / "session.json").exists():
        simulate_session(d, trajectory="orbit", duration_s=duration_s, seed=seed)
    return d


def run(seeds: int, mappers: list[str], variants: list[str], sessions_dir: Path, duration_s: float = 6.0) -> dict:
    sessions = [_session(sessions_dir, s, duration_s) for s in range(seeds)]
    rows, summary = [], {}
    for mapper in mappers:
        for variant in variants:
            config, coc_video = _config(variant, BackendKind(mapper))
            t0 = time.perf_counter()
            sel = []
            for seed, d in enumerate(sessions):
                seq = read_session(d)
                coc = 2.0 * seq.lens.pixel_pitch_um * 1e-3 if coc_video else None
                r = run_pipeline(seq, config, coc_mm=coc)
                ev = evaluate_result(r, seq.groundtruth)
                row = {"seed": seed, "mapper": mapper, "variant": variant, "metric": r.is_metric,
                       "scale_error": None if ev is None else ev["scale_error"],
                       "ate_se3_mm": None if ev is None else ev["ate_se3_mm"],
                       "ate_sim3_mm": None if ev is None else ev["ate_sim3_mm"]}
                rows.append(row)
                if ev is not None and r.is_metric:
                    sel.append(row)
            e = np.abs([r["scale_error"] for r in sel])
            key = f"{mapper}/{variant}"
            summary[key] = {
                "metric": len(sel), "sessions": len(sessions),
                "median_abs_scale_error": float(np.median(e)) if len(e) else None,
                "mean_abs_scale_error": float(np.mean(e)) if len(e) else None,
                "max_abs_scale_error": float(np.max(e)) if len(e) else None,
                "median_ate_se3_mm": float(np.median([r["ate_se3_mm"] for r in sel])) if sel else None,
                "median_ate_sim3_mm": float(np.median([r["ate_sim3_mm"] for r in sel])) if sel else None,
                "seconds": time.perf_counter() - t0}
            s = summary[key]
            print(f"{key:26s} |scale| median {100 * s['median_abs_scale_error']:.2f} % mean "
                  f"{100 * s['mean_abs_scale_error']:.2f} % max {100 * s['max_abs_scale_error']:.2f} %  ATE SE(3) "
                  f"{s['median_ate_se3_mm']:.2f} mm Sim(3) {s['median_ate_sim3_mm']:.2f} mm  ({s['seconds']:.0f} s)",
                  flush=True)
            write_json_atomic(OUT, {"benchmark": "pipeline_ablation", "duration_s": duration_s, "summary": summary,
                                    "runs": rows})
    return summary


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--mappers", nargs="+", default=["incremental"], choices=["incremental", "batch"])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--sessions-dir", type=Path, default=DEFAULT_SESSIONS)
    args = parser.parse_args(argv)
    return run(args.seeds, args.mappers, args.variants, args.sessions_dir)


if __name__ == "__main__":
    main()
