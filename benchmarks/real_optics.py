"""slamscale on real optics and real outdoor frames from ../shared/data:

- ``webcam_focus_sweep_v4l2``: a real Logitech sweep (focus_absolute 0..255, step 5): the sub-step peak of every
  cell of a 4 x 4 grid and the cells refused (flat stretch, peak at an end of the range); the focus breathing
  measured from the frames (ECC magnification against lens position) against the thin lens with a linear actuator.
- ``dslr_focal_stacks``: two real Canon stacks, two flat objects at the two end planes: each object's peak against
  its own plane, and their order.
- ``kitti_odometry_2x51``: ``slamscale run`` on both excerpts: Sim(3)-aligned ATE as a fraction of the path length.

    python -m benchmarks.real_optics        # writes benchmarks/results/real_optics.json and real_optics_*.png
"""

from __future__ import annotations

import csv
import json
import math
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from slamscale.breathing import fit_linear_actuator_breathing, focus_distance_in_focal_lengths, measure_breathing
from slamscale.focus import DEFAULT_FOCUS_MEASURE, Roi
from slamscale.io_utils import write_json_atomic
from slamscale.sweep import find_peak, focus_curve
from slamscale.sweep_io import read_sweep_dir
from slamscale.sweep_regions import region_peaks

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data"
RESULTS = ROOT / "benchmarks" / "results"

WEBCAM = DATA / "webcam_focus_sweep_v4l2"
WEBCAM_GRID = (4, 4)
WEBCAM_PRINCIPAL_POINT_PX = (323.525, 247.266)  # intrinsic_boofcv.yaml

# The DSLR stacks: which box of the (cropped) images holds which object, chosen by looking at the first and last
# frames (each box covers one object and none of the other), and the plane each object stands at (the authors').
DSLR_STACKS = {
    "qie": {"step_mm": 5.0, "objects": {"penguin": (Roi(40, 110, 200, 230), -50.0),
                                        "flower": (Roi(285, 75, 145, 145), 50.0)}},
    "ofc": {"step_mm": 10.0, "objects": {"flower": (Roi(110, 55, 200, 190), -50.0),
                                         "card": (Roi(250, 320, 210, 95), 50.0)}},
}
KITTI = ("a", "b")


def webcam_regions(recording) -> dict:
    cells = []
    for cell in region_peaks(recording.frames, recording.lens_positions, *WEBCAM_GRID):
        p = cell.peak
        cells.append({"row": cell.row, "col": cell.col, "roi": list(cell.roi.as_tuple()), "status": p.status.value,
                      "peak_focus_absolute": p.peak_position if p.ok else None,
                      "sigma": p.peak_sigma if p.ok else None, "reason": None if p.ok else p.reason})
    ok = [c for c in cells if c["status"] == "ok"]
    return {"grid": list(WEBCAM_GRID), "focus_measure": DEFAULT_FOCUS_MEASURE, "cells": cells,
            "accepted": len(ok), "refused": len(cells) - len(ok),
            "median_sigma_steps": float(np.median([c["sigma"] for c in ok]) / 5.0) if ok else None}


def webcam_breathing(recording, regions: dict) -> dict:
    b = measure_breathing(recording.frames, recording.lens_positions)
    fit = fit_linear_actuator_breathing(b.lens_positions, b.magnification)
    p, m = b.lens_positions, b.magnification

    def at(position):
        return float(np.interp(position, p, m))

    def slope(lo, hi):
        return (at(hi) - at(lo)) / (hi - lo)

    big = b.ok & (m - 1.0 > 0.01)
    centre = np.median(b.shift_px[big] / (1.0 - m[big])[:, None], axis=0) if big.any() else [math.nan] * 2
    near = [c for c in regions["cells"] if c["status"] == "ok" and c["peak_focus_absolute"] > 40]
    implied = [{"row": c["row"], "col": c["col"], "peak_focus_absolute": c["peak_focus_absolute"],
                "magnification": at(c["peak_focus_absolute"]),
                "focus_distance_in_focal_lengths": float(focus_distance_in_focal_lengths(at(c["peak_focus_absolute"])))}
               for c in near]
    return {
        "reference_frame_focus_absolute": float(p[b.reference_index]),
        "registered": int(b.ok.sum()), "frames": len(p),
        "min_correlation": float(np.nanmin(b.correlation)),
        "magnification": {f"{q:g}": m_q for q, m_q in zip(p.tolist(), m.tolist())},
        "measured_percent_at_65": 100.0 * (at(65.0) - 1.0), "measured_percent_at_120": 100.0 * (at(120.0) - 1.0),
        "readme_percent_at_65_and_120": [1.0, 2.0],
        "local_slope_per_unit": {"40-60": slope(40, 60), "60-120": slope(60, 120), "120-255": slope(120, 255)},
        "thin_lens_linear_actuator": {"dead_zone_end": fit.dead_zone_end, "slope_per_unit": fit.slope_per_unit,
                                      "rms_residual_percent": 100.0 * fit.rms_residual,
                                      "max_abs_residual_percent": 100.0 * fit.max_abs_residual},
        "magnification_centre_px": [float(v) for v in centre],
        "principal_point_px": list(WEBCAM_PRINCIPAL_POINT_PX),
        "near_cells_focus_distance_from_breathing": implied,
        "_fit": fit, "_measurement": b,
    }


def _read_stack(name: str):
    folder = DATA / "dslr_focal_stacks" / name
    with open(folder / "exif_focus_distance.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    z = np.array([float(r["plane_z_mm"]) for r in rows])
    exif_m = np.array([float(r["exif_approximate_focus_distance_m"]) for r in rows])
    frames = [cv2.imread(str(folder / r["image"]), cv2.IMREAD_GRAYSCALE) for r in rows]
    return frames, z, exif_m


def dslr_stack(name: str) -> dict:
    frames, z, exif_m = _read_stack(name)
    spec = DSLR_STACKS[name]
    farther_with_z = bool(np.polyfit(z, exif_m, 1)[0] > 0)  # the lens's own report: does +z move focus away?
    out = {"planes_mm": z.tolist(), "step_mm": spec["step_mm"], "farther_with_z": farther_with_z, "objects": {}}
    estimates = {}
    for obj, (roi, stated) in spec["objects"].items():
        curve = focus_curve(frames, z, roi=roi)
        peak = find_peak(curve)
        sampled = float(curve.lens_positions[int(np.argmax(curve.focus_values))])
        estimate = peak.peak_position if peak.ok else sampled
        estimates[obj] = estimate
        out["objects"][obj] = {
            "roi": list(roi.as_tuple()), "stated_plane_mm": stated, "sampled_max_plane_mm": sampled,
            "status": peak.status.value, "peak_plane_mm": peak.peak_position if peak.ok else None,
            "sigma_mm": peak.peak_sigma if peak.ok else None, "reason": None if peak.ok else peak.reason,
            "error_mm": estimate - stated, "error_steps": (estimate - stated) / spec["step_mm"],
            "curve": (curve.focus_values / curve.focus_values.max()).tolist(),
        }
    (a, (_, za)), (b, (_, zb)) = spec["objects"].items()
    order_ok = (estimates[a] < estimates[b]) == (za < zb)
    nearer = (a if za < zb else b) if farther_with_z else (b if za < zb else a)
    for obj, (_, stated) in spec["objects"].items():
        other = [s for o, (_, s) in spec["objects"].items() if o != obj][0]
        out["objects"][obj]["nearer_own_plane_than_other"] = abs(estimates[obj] - stated) < abs(estimates[obj] - other)
    out.update({"order_right": bool(order_ok), "nearer_object_by_exif": nearer})
    return out


def kitti_run(name: str) -> dict:
    from slamscale.cli import main as slamscale_main
    from slamscale.sequences import read_kitti

    sequence = read_kitti(DATA / "kitti_odometry_2x51" / name)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        code = slamscale_main(["run", str(sequence.path), "--out", str(Path(tmp) / "report"), "--no-progress"])
        elapsed = time.perf_counter() - t0
        summary = json.loads((Path(tmp) / "report" / "summary.json").read_text()) if code == 0 else None
        trajectory = (Path(tmp) / "report" / "trajectory.txt").read_text() if code == 0 else None
    path_m = sequence.groundtruth.path_length_m()
    ev = (summary or {}).get("evaluation") or {}
    ate_mm = ev.get("ate_sim3_mm")
    return {"exit_code": code, "frames": len(sequence), "path_length_m": path_m,
            "tracked_frames": summary["tracked_frames"] if summary else 0,
            "initialised_at_frame": summary["initialised_at_frame"] if summary else None,
            "ate_sim3_mm": ate_mm, "ate_sim3_fraction_of_path": None if ate_mm is None else ate_mm / 1000.0 / path_m,
            "matched_poses": ev.get("matched_poses"), "time_s": elapsed, "_trajectory": trajectory}


def write_plots(result: dict) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from slamscale.evaluation import align, matched
    from slamscale.sequences import read_kitti
    from slamscale.trajectory import Trajectory

    paths = []
    b, fit = result["webcam"]["breathing"]["_measurement"], result["webcam"]["breathing"]["_fit"]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot(b.lens_positions, 100 * (b.magnification - 1), "o", ms=3, label="measured (ECC registration)")
    ax.plot(b.lens_positions, 100 * (fit.predicted - 1), "-", label="thin lens + linear actuator, fitted")
    ax.set_xlabel("focus_absolute"), ax.set_ylabel("magnification - 1 (%)")
    ax.set_title("Real webcam focus breathing"), ax.legend(), ax.grid(alpha=0.3)
    paths.append(RESULTS / "real_optics_breathing.png")
    fig.tight_layout(), fig.savefig(paths[-1], dpi=110), plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    recording = read_sweep_dir(WEBCAM)
    ax.imshow(recording.frames[12], cmap="gray")
    for c in result["webcam"]["regions"]["cells"]:
        x, y, w, h = c["roi"]
        ok = c["status"] == "ok"
        ax.add_patch(plt.Rectangle((x, y), w, h, fill=False, color="lime" if ok else "red"))
        label = f"{c['peak_focus_absolute']:.1f}\n+-{c['sigma']:.2f}" if ok else c["status"].replace("_", " ")
        ax.text(x + w / 2, y + h / 2, label, color="lime" if ok else "red", ha="center", va="center", fontsize=8)
    ax.set_title("Sub-step peak per region (focus_absolute) or refusal"), ax.axis("off")
    paths.append(RESULTS / "real_optics_webcam_regions.png")
    fig.tight_layout(), fig.savefig(paths[-1], dpi=110), plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(9.6, 3.6))
    for ax, (name, stack) in zip(axes, result["dslr"].items()):
        for obj, o in stack["objects"].items():
            line, = ax.plot(stack["planes_mm"], o["curve"], "o-", ms=3, label=f"{obj} (stated {o['stated_plane_mm']:+.0f})")
            est = o["peak_plane_mm"] if o["peak_plane_mm"] is not None else o["sampled_max_plane_mm"]
            ax.axvline(est, color=line.get_color(), ls="--", lw=1)
        ax.set_title(f"DSLR stack {name}"), ax.set_xlabel("focus plane z (mm)"), ax.set_ylabel("Tenengrad / max")
        ax.legend(fontsize=8), ax.grid(alpha=0.3)
    paths.append(RESULTS / "real_optics_dslr.png")
    fig.tight_layout(), fig.savefig(paths[-1], dpi=110), plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(9.6, 4.0))
    for ax, name in zip(axes, KITTI):
        run = result["kitti"][name]
        gt = read_kitti(DATA / "kitti_odometry_2x51" / name).groundtruth
        ax.plot(gt.positions_m[:, 0], gt.positions_m[:, 2], "k-", label="ground truth")
        if run["_trajectory"]:
            with tempfile.NamedTemporaryFile("w", suffix=".txt") as fh:
                fh.write(run["_trajectory"]), fh.flush()
                est = Trajectory.read_tum(fh.name)
            gt_m, est_m = matched(gt, est, 0.02)
            aligned = align(gt_m, est_m, "sim3").apply(est)
            ax.plot(aligned.positions_m[:, 0], aligned.positions_m[:, 2], "r.-", ms=3, label="tracked, Sim(3)-aligned")
        ax.set_title(f"KITTI excerpt {name}: ATE {100 * (run['ate_sim3_fraction_of_path'] or math.nan):.2f} % of path")
        ax.set_xlabel("x (m)"), ax.set_ylabel("z (m)"), ax.axis("equal"), ax.legend(fontsize=8), ax.grid(alpha=0.3)
    paths.append(RESULTS / "real_optics_kitti.png")
    fig.tight_layout(), fig.savefig(paths[-1], dpi=110), plt.close(fig)
    return paths


def _public(value):
    """The result without the private (``_``) entries kept for the plots."""
    if isinstance(value, dict):
        return {k: _public(v) for k, v in value.items() if not k.startswith("_")}
    if isinstance(value, list):
        return [_public(v) for v in value]
    return value


def main() -> dict:
    t0 = time.perf_counter()
    recording = read_sweep_dir(WEBCAM)
    regions = webcam_regions(recording)
    result = {"webcam": {"regions": regions, "breathing": webcam_breathing(recording, regions)},
              "dslr": {name: dslr_stack(name) for name in DSLR_STACKS},
              "kitti": {name: kitti_run(name) for name in KITTI}}
    plots = write_plots(result)
    public = _public(result)
    public["plots"] = [p.name for p in plots]
    public["time_s"] = time.perf_counter() - t0
    write_json_atomic(RESULTS / "real_optics.json", public)
    return public


if __name__ == "__main__":  # pragma: no cover
    out = main()
    w = out["webcam"]
    print(f"webcam: {w['regions']['accepted']} of {len(w['regions']['cells'])} regions with a peak, "
          f"{w['regions']['refused']} refused; breathing {w['breathing']['measured_percent_at_65']:.2f} % at 65, "
          f"{w['breathing']['measured_percent_at_120']:.2f} % at 120")
    for name, s in out["dslr"].items():
        print(f"dslr {name}: " + ", ".join(f"{o} {v['error_mm']:+.1f} mm ({v['status']})" for o, v in s["objects"].items())
              + f"; order {'right' if s['order_right'] else 'WRONG'}")
    for name, k in out["kitti"].items():
        print(f"kitti {name}: ATE {k['ate_sim3_mm']:.0f} mm over {k['path_length_m']:.1f} m "
              f"({100 * k['ate_sim3_fraction_of_path']:.2f} %)")
