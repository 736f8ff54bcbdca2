"""Metric scale on the REAL TUM fr1/xyz frames with a DFF observation SYNTHESIZED from the real depth map.

The frames, the tracker, the mapping and the ground truth are real; the focus reading is simulated
(slamscale.sim.synthetic_focus): an AF hunt and lock of a calibrated N900 module (ideal actuator, published FCam
dioptre map, Gaussian lock noise) on the centre AF window's contrast-weighted real depth (what a contrast-detect AF
focuses on), DFF from the AF-lock position with the noise as its sigma. Repeated over seeds (lock noise draws), for
both mappings.

    python -m benchmarks.tum_metric_scale          # writes benchmarks/results/tum_metric_scale.json
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from slamscale.sequences import read_tum_rgbd
from slamscale.focus_events import DffMethod, LockObservationConfig
from slamscale.online_dff import DffReadingStatus
from slamscale.sim.synthetic_focus import SyntheticFocusConfig, with_synthetic_focus
from tracker.pipeline import PipelineConfig, run_pipeline
from tracker.local_mapping import BackendKind
from tracker.mapping_worker import MappingMode
from tracker.report import evaluate_result

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data" / "tum_fr1_xyz_37"
OUT = ROOT / "benchmarks" / "results" / "tum_metric_scale.json"


# reading noise in N900 driver ticks: an AF lock (1 tick), and the sub-step sweep peak of our method, whose std the DFF
# study measured (benchmarks/results/dff_accuracy.json, counts.diagnostic_sweep_position_error_ticks.std = 0.376)
READINGS = {"af_lock": 1.0, "sweep": 0.376}


def main(seeds: int = 20) -> dict:
    seq = read_tum_rgbd(DATA)
    rows = []
    for (reading, noise), mapping in [(r, m) for r in READINGS.items() for m in ("incremental", "batch")]:
        for seed in range(seeds):
            t0 = time.perf_counter()
            synth = SyntheticFocusConfig(enabled=True, seed=seed, lock_noise_units=noise)
            dff = LockObservationConfig(method=DffMethod.AF_LOCK, lock_position_sigma=noise)
            config = PipelineConfig(mode=MappingMode.DETERMINISTIC, synthetic_focus=synth, dff=dff)
            focused = with_synthetic_focus(seq, synth)
            result = run_pipeline(focused, config.with_backend(BackendKind(mapping)))
            ev = evaluate_result(result, seq.groundtruth)
            used = [u for u in result.dff if u.status is DffReadingStatus.USED]
            true_mm = focused.lock.true_distance_mm
            dff_mm = used[0].observation.distance_mm if used else None
            rows.append({
                "reading": reading, "mapping": mapping, "seed": seed, "metric": result.is_metric,
                "dff_distance_mm": dff_mm, "true_roi_depth_mm": true_mm,
                "dff_error": None if not used or true_mm is None else dff_mm / true_mm - 1.0,
                "scale_error": ev["scale_error"], "ate_se3_mm": ev["ate_se3_mm"], "ate_sim3_mm": ev["ate_sim3_mm"],
                "points_on_focused_plane": used[0].n_points if used else 0,
                "time_s": time.perf_counter() - t0,
            })
    summary = {}
    for reading in READINGS:
        for mapping in ("incremental", "batch"):
            sel = [r for r in rows if r["reading"] == reading and r["mapping"] == mapping]
            errs = np.array([abs(r["scale_error"]) for r in sel if r["metric"]])
            dff = np.array([abs(r["dff_error"]) for r in sel if r["dff_error"] is not None])
            summary[f"{reading}/{mapping}"] = {
                "reading_noise_ticks": READINGS[reading],
                "runs": len(sel),
                "metric_runs": int(errs.size),
                "median_abs_scale_error": float(np.median(errs)),
                "max_abs_scale_error": float(np.max(errs)),
                "fraction_within_3_percent": float(np.mean(errs <= 0.03)),
                "median_abs_dff_error": float(np.median(dff)),
                "median_ate_se3_mm": float(np.median([r["ate_se3_mm"] for r in sel])),
            }
    out = {
        "benchmark": "tum_metric_scale",
        "note": "real TUM fr1/xyz frames (37), real tracker + GTSAM mapping; the focus reading is SIMULATED from the "
                "real depth map (calibrated N900 module; reading noise 1 tick for an AF lock, 0.376 tick for the "
                "study's sweep peak); target: scale error <= 3 %",
        "target_abs_scale_error": 0.03,
        "summary": summary,
        "runs": rows,
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(out, indent=2) + "\n")
    for mapping, s in summary.items():
        print(f"{mapping:20s} median |scale err| {100 * s['median_abs_scale_error']:.2f} %  max "
              f"{100 * s['max_abs_scale_error']:.2f} %  within 3 %: {100 * s['fraction_within_3_percent']:.0f} %  "
              f"median |DFF err| {100 * s['median_abs_dff_error']:.2f} %  ATE(SE3) {s['median_ate_se3_mm']:.1f} mm")
    return out


if __name__ == "__main__":
    main()
