"""The report of a pipeline run: metric trajectory (TUM), keyframes (TUM), map (PLY), plots and a JSON summary,
written as one slamscale output folder (``slamscale.outputs``): built beside the path, then swapped into place
atomically, so the path always holds a complete old or a complete new report, and only ever replaces a report."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Mapping

import numpy as np

from slamscale.errors import InvalidInputError, SlamScaleError
from slamscale.evaluation import EvaluationResult, evaluate, umeyama_alignment
from slamscale.geometry import invert_rigid
from slamscale.dff import DffSource
from slamscale.online_dff import DffReadingStatus
from slamscale.outputs import OutputKind, claim_output
from slamscale.trajectory import Trajectory
from tracker.pipeline import PipelineResult

log = logging.getLogger(__name__)

_UP_TO_SCALE_NOTE = ("the map is up to scale (no DFF reading was used): the Sim(3) scale is the size of its arbitrary "
                     "unit in metres and only the Sim(3)-aligned ATE means anything; there is no metric error")


def evaluate_result(result: PipelineResult, groundtruth: Trajectory | None) -> dict | None:
    """The run against ground truth (None without ground truth or with fewer than 3 tracked poses).

    Always: matched_poses, sim3_scale, ate_sim3_mm. Only for a metric map (``result.is_metric``): scale_error
    (Sim(3) scale - 1) and ate_se3_mm; for a map that is up to scale they are None and ``note`` says why. When no
    tracked pose matches the ground truth in time, matched_poses is 0 and ``reason`` says so.
    """
    if groundtruth is None or result.trajectory is None or len(result.trajectory) < 3:
        return None
    try:
        sim3: EvaluationResult = evaluate(groundtruth, result.trajectory, align="sim3", max_difference_s=0.02)
        se3 = evaluate(groundtruth, result.trajectory, align="se3", max_difference_s=0.02) if result.is_metric \
            else None
    except InvalidInputError as exc:  # no time overlap, or degenerate (motionless) matched poses
        return {"matched_poses": 0, "sim3_scale": None, "scale_error": None, "ate_sim3_mm": None,
                "ate_se3_mm": None, "reason": f"no evaluation: {exc}"}
    return {
        "matched_poses": sim3.n_matched,
        "sim3_scale": sim3.sim3_scale,
        "scale_error": sim3.scale_error if se3 is not None else None,
        "ate_sim3_mm": 1000.0 * sim3.ate_m.rmse,
        "ate_se3_mm": 1000.0 * se3.ate_m.rmse if se3 is not None else None,
        "note": ("scale_error = Sim(3) scale - 1: +0.05 means the estimate is about 5 % too small"
                 if se3 is not None else _UP_TO_SCALE_NOTE),
    }


LOCAL_SCALE_WINDOW_S = 10.0


def _sim3_scale(centres: np.ndarray, gt_centres: np.ndarray) -> float | None:
    if len(centres) < 3 or np.linalg.norm(gt_centres - gt_centres.mean(0)) < 1e-6:
        return None
    try:
        _, _, s = umeyama_alignment(centres, gt_centres, with_scale=True)
    except SlamScaleError:  # degenerate geometry (e.g. collinear keyframes): no sample
        return None
    return float(s)


def scale_over_time(result: PipelineResult, groundtruth: Trajectory | None,
                    local_window_s: float = LOCAL_SCALE_WINDOW_S) -> list[dict]:
    """Per sample of the map (``result.scale_history``, metric samples only): the Sim(3) scale error of all the
    keyframe centres so far against the ground truth (``scale_error``), and of the keyframes of the last
    ``local_window_s`` seconds only (``local_scale_error``: the scale of the map where the camera is now).
    Sim(3) scale s maps the estimate onto the truth: error s - 1 (+0.05: the estimate is 5 % too small)."""
    if groundtruth is None:
        return []
    from slamscale.sequences.base import nearest_indices

    out = []
    for sample in result.scale_history:
        if not sample.is_metric or len(sample.centres_world) < 3:
            continue
        idx = nearest_indices(groundtruth.timestamps_s, sample.keyframe_times_s)
        close = np.abs(groundtruth.timestamps_s[idx] - sample.keyframe_times_s) <= 0.05
        gt_c, est_c, times = groundtruth.positions_m[idx][close], sample.centres_world[close], sample.keyframe_times_s[close]
        s_all = _sim3_scale(est_c, gt_c)
        if s_all is None:
            continue
        recent = times >= sample.timestamp_s - local_window_s
        s_local = _sim3_scale(est_c[recent], gt_c[recent])
        out.append({"timestamp_s": sample.timestamp_s, "n_keyframes": int(len(est_c)), "scale_error": s_all - 1.0,
                    "local_scale_error": None if s_local is None else s_local - 1.0})
    return out


#: what a reading of a finished run is (PENDING ones became SKIPPED)
_FINAL_STATUSES = (DffReadingStatus.USED, DffReadingStatus.REJECTED, DffReadingStatus.SKIPPED)


def _count_statuses(result: PipelineResult) -> dict[str, int]:
    """How many DFF readings were used, rejected and skipped (keyed by the status value)."""
    return {s.value: sum(u.status is s for u in result.dff) for s in _FINAL_STATUSES}


def _percentiles(name: str, values_ms: np.ndarray) -> dict[str, float]:
    v = np.asarray(values_ms, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {}
    return {f"{name}_median_ms": float(np.median(v)), f"{name}_p95_ms": float(np.percentile(v, 95)),
            f"{name}_max_ms": float(np.max(v))}


def _mapper_summary(result: PipelineResult) -> dict:
    s = result.mapping_stats
    solves = np.asarray(s.solve_times_s, dtype=np.float64)
    return {"status": s.status.value, "reason": s.reason, "keyframes_sent": s.keyframes_sent,
            "updates_applied": s.updates_applied, "max_keyframes_merged": s.max_keyframes_merged,
            "keyframes_deferred": s.keyframes_deferred, "graph_keyframes": s.graph_keyframes,
            "graph_points": s.graph_points, "points_made": s.points_made,
            "observations_per_point": s.observations_per_point, "points_found_again": s.points_found_again,
            "points_merged": s.points_merged,
            "refind_steps_done": s.refind_steps[0], "refind_steps_skipped": s.refind_steps[1],
            "solve_median_s": float(np.median(solves)) if solves.size else None,
            "solve_max_s": float(np.max(solves)) if solves.size else None}


def summary_dict(result: PipelineResult, evaluation: dict | None, scale_history: list[dict], sequence_name: str) -> dict:
    times = result.frame_times_ms[np.isfinite(result.frame_times_ms)] if len(result.frame_times_ms) else np.zeros(1)
    used = [u for u in result.dff if u.status is DffReadingStatus.USED]
    return {
        "sequence": sequence_name,
        "frames": result.n_frames,
        "tracked_frames": result.n_tracked,
        "initialised_at_frame": result.init_frame,
        "keyframes": 0 if result.keyframes is None else len(result.keyframes),
        "map_points": int(len(result.points_world)),
        "mapping": result.mapping.value,
        "mapping_mode": result.mode.value,
        "mapping_status": result.mapping_stats.status.value,
        "metric": result.is_metric,
        "scale_source": [
            {
                "frame": u.frame_index,
                "status": u.status.value,
                "synthesized": u.synthesized,
                "how": u.how,
                "source": u.observation.source.value,
                "motion_correction": u.motion_correction,
                "distance_mm": None if not u.observation.ok else u.observation.distance_mm,
                "sigma_mm": None if not u.observation.ok else u.observation.sigma_mm,
                "keyframe_id": u.keyframe_id,
                "points": u.n_points,
                **({"reason": u.reason} if u.reason else {}),
            }
            for u in result.dff
        ],
        "dff_observations_used": len(used),
        "dff_readings": _count_statuses(result),
        "evaluation": evaluation,
        "scale_over_time": scale_history,
        "timing": {
            "total_s": result.elapsed_s,
            "tracking_median_ms": float(np.median(times)),
            "tracking_p95_ms": float(np.percentile(times, 95)),
            "tracking_max_ms": float(np.max(times)),
            **_percentiles("tracking_cpu", result.frame_cpu_ms),
            **_percentiles("frame_read", result.io_times_ms),
            "playback_waits_for_mapper": int(len(result.mapper_waits_s)),
            "playback_wait_for_mapper_s": float(np.sum(result.mapper_waits_s)),
            "playback": "fast" if result.lateness_s is None else "real-time",
            **({} if result.lateness_s is None else _percentiles("real_time_lateness", 1e3 * result.lateness_s)),
        },
        "mapper": _mapper_summary(result),
        "earlier_maps": [
            {"generation": m.generation, "lost_at_frame": m.lost_at_frame, "tracked_frames": len(m.timestamps_s),
             "keyframes": m.n_keyframes, "map_points": int(len(m.points_world)), "metric": m.is_metric,
             "folder": f"earlier_maps/map_{m.generation}"}
            for m in result.earlier_maps
        ],
        "notes": list(result.notes),
    }


def format_summary(summary: dict) -> str:
    """The one-screen summary the CLI prints: every DFF reading with its status, metric figures only for a metric
    map."""
    ev = summary.get("evaluation")
    lines = [
        f"sequence            {summary['sequence']}",
        f"frames              {summary['frames']} ({summary['tracked_frames']} tracked, initialised at frame "
        f"{summary['initialised_at_frame']})",
        f"map                 {summary['keyframes']} keyframes, {summary['map_points']} points, "
        f"{summary['mapping']} mapping, {'METRIC' if summary['metric'] else 'up to scale (no DFF used)'}",
    ]
    counts = summary.get("dff_readings") or {}
    if summary["scale_source"]:
        lines.append(f"DFF readings        {len(summary['scale_source'])}: " +
                     ", ".join(f"{counts.get(s.value, 0)} {s.value}" for s in _FINAL_STATUSES))
    for s in summary["scale_source"]:
        if DffReadingStatus(s["status"]) is DffReadingStatus.USED:
            how = "focus sweep peak" if DffSource(s["source"]) is DffSource.SWEEP else "AF-lock position"
            if s["synthesized"]:
                how += ", synthesized from real depth"
            if abs(s["motion_correction"] - 1.0) > 1e-6:
                how += f", x{s['motion_correction']:.3f} for camera motion"
            lines.append(f"scale from          DFF at frame {s['frame']}: {s['distance_mm']:.1f} +- {s['sigma_mm']:.1f} mm"
                         f" on {s['points']} map points ({how})")
        else:
            lines.append(f"                    DFF at frame {s['frame']} {s['status']}: {s.get('reason', '')}")
    if ev and ev.get("matched_poses"):
        if ev.get("scale_error") is not None:
            lines.append(f"metric scale error  {100 * ev['scale_error']:+.2f} %  (Sim(3) scale {ev['sim3_scale']:.4f} "
                         f"over {ev['matched_poses']} poses)")
            lines.append(f"ATE                 {ev['ate_se3_mm']:.1f} mm with SE(3) alignment (metric), "
                         f"{ev['ate_sim3_mm']:.1f} mm with Sim(3)")
        else:
            lines.append(f"ATE                 {ev['ate_sim3_mm']:.1f} mm after Sim(3) alignment over "
                         f"{ev['matched_poses']} poses (up to scale: no metric error; one map unit = "
                         f"{ev['sim3_scale']:.4f} m)")
    elif ev:
        lines.append(f"evaluation          {ev.get('reason', 'none')}")
    t = summary["timing"]
    lines.append(f"time                {t['total_s']:.1f} s (tracking median {t['tracking_median_ms']:.1f} ms, "
                 f"p95 {t['tracking_p95_ms']:.1f} ms per frame)")
    for note in summary.get("notes", []):
        lines.append(f"note                {note}")
    return "\n".join(lines)


def write_ply(path: Path, points_world: np.ndarray) -> None:
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    header = ("ply\nformat ascii 1.0\n" f"element vertex {len(pts)}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n")
    body = "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in pts)
    path.write_text(header + body)


# --- plots (each takes an ax; matplotlib only imported by write_report) ---------------------------------------------
def plot_trajectory_xy(ax, estimate: Trajectory | None, groundtruth: Trajectory | None, *, metric: bool = True) -> None:
    """Top view of the estimate and the ground truth: a metric estimate SE(3)-aligned to the ground truth, one that
    is up to scale Sim(3)-aligned (it has no metric size of its own)."""
    from slamscale.evaluation import align, matched

    pair = None
    if groundtruth is not None and estimate is not None and len(estimate) >= 3:
        try:
            gt_m, est_m = matched(groundtruth, estimate, 0.02)
            pair = gt_m, align(gt_m, est_m, "se3" if metric else "sim3").apply(estimate)
        except InvalidInputError:  # no time overlap or too few matches: plot the estimate alone
            pair = None
    if pair is not None:
        gt_m, est_plot = pair
        ax.plot(gt_m.positions_m[:, 0], gt_m.positions_m[:, 1], "k-", lw=2, label="ground truth")
        ax.plot(est_plot.positions_m[:, 0], est_plot.positions_m[:, 1], "r.-", ms=3, lw=1,
                label="slamscale (metric, SE(3)-aligned)" if metric else "slamscale (up to scale, Sim(3)-aligned)")
    elif estimate is not None:
        ax.plot(estimate.positions_m[:, 0], estimate.positions_m[:, 1], "r.-", ms=3,
                label="estimate" if metric else "estimate (map units)")
    else:
        ax.text(0.5, 0.5, "no tracked trajectory", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    ax.set_title("trajectory (top view)")


def plot_focus_curve(ax, result: PipelineResult) -> None:
    """The AF figure of merit over the lens positions of the first used hunt, with the DFF peak."""
    uses = [u for u in result.dff if u.curve is not None and len(u.curve[1]) > 0]
    if not uses:
        ax.text(0.5, 0.5, "no recorded focus curve", ha="center", va="center", transform=ax.transAxes)
        return
    use = next((u for u in uses if u.status is DffReadingStatus.USED), uses[0])
    pos, fom = np.asarray(use.curve[0]), np.asarray(use.curve[1])
    order = np.argsort(pos)
    ax.plot(pos[order], fom[order], "o-", ms=4, label=f"AF hunt ending at frame {use.frame_index} (raw positions)")
    if use.observation.ok:
        ax.axvline(use.observation.lens_position, color="r", ls="--",
                   label=f"DFF peak {use.observation.lens_position:.1f} -> {use.observation.distance_mm:.0f} mm\n"
                         "(after hysteresis / gravity compensation)")
    ax.set_xlabel("lens position [driver units]")
    ax.set_ylabel("focus figure of merit")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("focus curve and its peak")


def plot_scale_history(ax, scale_history: list[dict], dff_times_s: tuple[float, ...] = ()) -> None:
    """Scale error of the keyframe map against ground truth after each update; dashed lines: DFF observations."""
    if not scale_history:
        ax.text(0.5, 0.5, "no ground truth or no metric map", ha="center", va="center", transform=ax.transAxes)
        return
    t = np.array([s["timestamp_s"] for s in scale_history])
    e = np.array([100.0 * s["scale_error"] for s in scale_history])
    ax.plot(t - t[0], e, "o-", ms=3, label="scale error after each keyframe update")
    for k, td in enumerate(dff_times_s):
        ax.axvline(td - t[0], color="r", ls="--", lw=0.8, label="DFF observation" if k == 0 else None)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("time since the first metric keyframe [s]")
    ax.set_ylabel("scale error [%]")
    ax.set_title("metric scale over time")


def write_report(out_dir: str | Path, result: PipelineResult, groundtruth: Trajectory | None,
                 sequence_name: str, *, include: Mapping[str, Path] | None = None) -> dict:
    """Write the report folder; returns the summary dict.

    ``out_dir`` must be new or a slamscale report folder (anything else raises OutputError and is left alone); the
    old report is replaced atomically, only once the new one is complete. ``include``: extra files or folders
    (name in the report -> path on the same file system) moved into the report, e.g. the demo's session.
    """
    from matplotlib.figure import Figure  # no pyplot: no backend, no global figure state

    evaluation = evaluate_result(result, groundtruth)
    history = scale_over_time(result, groundtruth)
    summary = summary_dict(result, evaluation, history, sequence_name)
    dff_times = tuple(u.observation.timestamp_s for u in result.dff
                      if u.status is DffReadingStatus.USED and u.observation.timestamp_s is not None)
    with claim_output(out_dir, OutputKind.REPORT) as slot, slot.folder() as tmp:
        if result.trajectory is not None:
            result.trajectory.write_tum(tmp / "trajectory.txt")
        if result.keyframes is not None:
            result.keyframes.write_tum(tmp / "keyframes.txt")
        write_ply(tmp / "map.ply", result.points_world)
        for m in result.earlier_maps:
            folder = tmp / "earlier_maps" / f"map_{m.generation}"
            folder.mkdir(parents=True)
            if len(m.timestamps_s):
                Trajectory.from_matrices(m.timestamps_s, invert_rigid(m.cam_from_world)).write_tum(
                    folder / "trajectory.txt")
            write_ply(folder / "map.ply", m.points_world)
        for name, draw in (("trajectory.png", lambda ax: plot_trajectory_xy(ax, result.trajectory, groundtruth,
                                                                            metric=result.is_metric)),
                           ("focus_curve.png", lambda ax: plot_focus_curve(ax, result)),
                           ("scale.png", lambda ax: plot_scale_history(ax, history, dff_times))):
            fig = Figure(figsize=(6, 4.5))
            draw(fig.subplots())
            fig.tight_layout()
            fig.savefig(tmp / name, dpi=110)
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        for name, source in (include or {}).items():
            os.replace(source, tmp / name)
    return summary
