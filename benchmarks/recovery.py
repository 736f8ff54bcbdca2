"""Recovery after the view is lost: a blackout, a hand over the lens, a motion-blurred whip, and a long blackout after
which the camera is back where the map began (a revisit), each applied to the rendered 30 s long session.

    python -m benchmarks.recovery [--sessions-dir DIR] [--modes deterministic parallel] [--out RESULTS.json]
                                  [--config FILE|PRESET]

Perturbations (``slamscale.sim.perturb`` on the session of ``benchmarks.long_session``): ``blackout`` 1 s of black
frames from 15 s; ``covered`` 1 s of a dark, smooth image from 15 s; ``blur`` 0.5 s of a 60 px horizontal motion blur
from 15 s; ``whip`` the session rendered again with the camera whipping 60 degrees away and back in [15, 15.5) s
(``whip_pan_trajectory``), those frames blurred by 60 px; ``revisit`` 6 s of black frames from 6 s (the camera then
looks at what the first second saw, 8 cm and 2 degrees from the map's first keyframes, far from its last ones).
Per run (iSAM2, ``run_pipeline`` in process): frames from the last perturbed frame to the first tracked one;
whether that frame is on the existing map (no map set aside); the map's metric scale error (all its keyframes so far
against ground truth, ``tracker.report.scale_over_time``) just before the perturbation and 1 s after the view
returned, and their ratio - 1 (the scale change), beside the same change over the same interval of the unperturbed
session in the same mode (the map's own scale moves too: a reading, the mapper catching up); final scale error and
Sim(3) ATE.
Targets (issue 14): on the existing map within 10 frames, |scale change| <= 1 %.
Writes benchmarks/results/recovery.json.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.long_session import DEFAULT_SESSIONS, RESULTS, ensure_session, machine
from slamscale.config import resolve_config
from slamscale.io_utils import write_json_atomic
from slamscale.sequences import read_session
from slamscale.session_sim import simulate_session
from slamscale.sim.perturb import perturb_session, perturbation, whip_pan_trajectory
from slamscale.sim.trajectories import long_session_trajectory
from tracker.mapping_worker import MappingMode
from tracker.pipeline import PipelineConfig, run_pipeline
from tracker.report import evaluate_result, scale_over_time

PERTURBATIONS = {"blackout": ("blackout", 15.0, 1.0), "covered": ("covered", 15.0, 1.0),
                 "blur": ("blur", 15.0, 0.5), "whip": ("blur", 15.0, 0.5), "revisit": ("blackout", 6.0, 6.0)}


def _whip_session(sessions_dir: Path, out: Path) -> None:
    """The 30 s long session rendered again with a 60 degree whip pan in [15, 15.5) s, its frames then blurred."""
    raw = sessions_dir / "long30_whip_raw"
    if not (raw / "session.json").exists():
        print(f"rendering the whip-pan session into {raw} ...", flush=True)
        simulate_session(raw, trajectory=whip_pan_trajectory(long_session_trajectory(30.0), 15.0, 0.5),
                         duration_s=30.0)
    perturb_session(raw, out, "blur", 15.0, 0.5)


def _scale_at(history: list[dict], t: float, before: bool) -> float | None:
    """The map's scale error (all its keyframes so far against ground truth) at the last sample before ``t`` or
    the first one from ``t`` on."""
    samples = [h for h in history if (h["timestamp_s"] < t if before else h["timestamp_s"] >= t)]
    if not samples:
        return None
    return float((samples[-1] if before else samples[0])["scale_error"])


def _change(history: list[dict], t_start: float, t_after: float) -> tuple[float | None, float | None, float | None]:
    """(scale error before t_start, at t_after, their ratio - 1)."""
    before = _scale_at(history, t_start, before=True)
    later = _scale_at(history, t_after, before=False)
    return before, later, None if before is None or later is None else (1 + later) / (1 + before) - 1


def run_case(session: Path, name: str, mode: MappingMode, unperturbed_history: list[dict],
             base: PipelineConfig = PipelineConfig()) -> dict:
    """One perturbed session; ``unperturbed_history``: the scale over time of the same session without the
    perturbation in the same mode (its scale change over the same interval is the run's own drift); ``base``: the
    configuration (``--config``), run in ``mode``."""
    info = perturbation(session)
    seq = read_session(session)
    t0 = time.perf_counter()
    res = run_pipeline(seq, replace(base, mode=mode))
    wall = time.perf_counter() - t0
    ts = np.asarray(seq.timestamps_s)
    last = int(info["last_frame"])
    tracked_ts = res.trajectory.timestamps_s if res.trajectory is not None else np.zeros(0)
    after = tracked_ts[tracked_ts > ts[last] + 1e-9]
    first = int(np.argmin(np.abs(ts - after[0]))) if len(after) else None
    same_map = not res.earlier_maps
    t_start, t_back = ts[int(info["first_frame"])], ts[last] + 1e-9
    before, later, change = _change(scale_over_time(res, seq.groundtruth), t_start, t_back + 1.0)
    *_, change_unperturbed = _change(unperturbed_history, t_start, t_back + 1.0)
    ev = evaluate_result(res, seq.groundtruth) or {}
    return {"perturbation": name, "mode": mode.value, **info,
            "frames_to_recover": None if first is None else first - last, "on_the_existing_map": same_map,
            "earlier_maps": len(res.earlier_maps), "scale_error_before": before, "scale_error_after_1s": later,
            "scale_change": change, "scale_change_unperturbed": change_unperturbed, "final_scale_error": ev.get("scale_error"), "ate_sim3_mm": ev.get("ate_sim3_mm"),
            "tracked_frames": int(res.n_tracked), "frames": int(res.n_frames), "wall_s": wall,
            "tracking_p95_ms": float(np.percentile(res.frame_times_ms, 95)),
            "tracking_max_ms": float(np.max(res.frame_times_ms)), "notes": list(res.notes)}


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sessions-dir", type=Path, default=DEFAULT_SESSIONS)
    parser.add_argument("--modes", nargs="+", default=["deterministic", "parallel"])
    parser.add_argument("--cases", nargs="+", default=list(PERTURBATIONS), choices=list(PERTURBATIONS))
    parser.add_argument("--out", type=Path, default=RESULTS / "recovery.json")
    parser.add_argument("--config", default=None, metavar="FILE|PRESET",
                        help="pipeline configuration of every run (e.g. benchmarks/configs/map_search.toml)")
    args = parser.parse_args(argv)
    base = resolve_config(PipelineConfig, "pipeline", args.config)
    source = ensure_session(args.sessions_dir, 30)
    rows = []
    unperturbed = {}
    for mode in args.modes:
        seq = read_session(source)
        res = run_pipeline(seq, replace(base, mode=MappingMode(mode)))
        unperturbed[mode] = scale_over_time(res, seq.groundtruth)
    for name in args.cases:
        kind, start, duration = PERTURBATIONS[name]
        session = args.sessions_dir / f"long30_{name}"
        if not session.exists() and name == "whip":
            _whip_session(args.sessions_dir, session)
        elif not session.exists():
            perturb_session(source, session, kind, start, duration)
        for mode in args.modes:
            row = run_case(session, name, MappingMode(mode), unperturbed[mode], base)
            rows.append(row)
            pct = (lambda x: "n/a" if x is None else f"{100 * x:+.2f} %")
            print(f"{name:9s} {mode:13s} recovered after {row['frames_to_recover']} frames, existing map "
                  f"{row['on_the_existing_map']}, scale {pct(row['scale_error_before'])} -> "
                  f"{pct(row['scale_error_after_1s'])} (change {pct(row['scale_change'])}, unperturbed "
                  f"{pct(row['scale_change_unperturbed'])}), final "
                  f"{pct(row['final_scale_error'])}, ATE {row['ate_sim3_mm']:.1f} mm", flush=True)
            write_json_atomic(args.out, {"benchmark": "recovery", "machine": machine(), "config": args.config,
                                         "runs": rows})
    return rows


if __name__ == "__main__":
    main()
