"""Speed of the scene simulator's frame rendering (geometry + layered defocus + sensor noise) at 640x480.

Run from the repository root: ``python -m benchmarks.sim_render_speed [--frames 300] [--threads N]``.
Writes benchmarks/results/sim_render_speed.json: median / p95 ms per frame for the full frame and per stage, along
an orbit trajectory with the N900 lens focused at the centre distance, and the machine load while measuring.
Target: >= 30 frames/s (median <= 33.3 ms) in one process. Also times a whole ``simulate_session`` (frames, the
full-resolution AF window, autofocus, PNG writing) for the same number of frames.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import cv2
import numpy as np

from slamscale.io_utils import write_json_atomic
from slamscale.sim.cameras import nokia_n900
from slamscale.sim.scene import build_scene
from slamscale.sim.scene_render import (
    RenderConfig, add_sensor_noise, apply_layered_defocus, blur_diameter_px, render_view,
)
from slamscale.session_sim import module_camera
from slamscale.sim.trajectories import orbit_trajectory

RESULTS = Path(__file__).resolve().parent / "results" / "sim_render_speed.json"


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"median_ms": round(float(np.median(a)), 2), "p95_ms": round(float(np.percentile(a, 95)), 2),
            "mean_ms": round(float(a.mean()), 2)}


def _whole_session(frames: int) -> dict:
    """simulate_session end to end: frame + full-resolution AF window renders, autofocus, per-unit calibration
    (before the first frame) and PNG writing, for ``frames`` frames of an orbit."""
    import tempfile

    from slamscale.session_sim import simulate_session

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = simulate_session(Path(tmp) / "s", trajectory="orbit", duration_s=frames / 30.0, seed=0)
        elapsed = time.perf_counter() - t0
    return {"frames": summary.n_frames, "elapsed_s": round(elapsed, 2),
            "fps_including_calibration_and_png": round(summary.n_frames / elapsed, 1),
            "note": "includes the one-off per-unit lens calibration of the simulated phone and writing PNGs"}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads (default: OpenCV's)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    module = nokia_n900()
    camera, pitch_mm = module_camera(module)
    scene = build_scene(seed=0)
    config = RenderConfig()
    traj = orbit_trajectory(args.frames / 30.0, 30.0, seed=0)
    poses = traj.world_from_cam()[: args.frames]
    rng = np.random.default_rng(0)
    load_before = os.getloadavg()
    geometry, defocus, noise, total = [], [], [], []
    for i, pose in enumerate(poses):
        t0 = time.perf_counter()
        view = render_view(scene, camera, pose, config)
        t1 = time.perf_counter()
        centre_mm = float(np.median(view.depth_m[200:280, 280:360])) * 1000.0
        v_mm = module.lens.image_distance_mm(centre_mm * (1.0 + 0.2 * np.sin(i / 7.0)))  # some frames defocused
        blurred = apply_layered_defocus(view.image, blur_diameter_px(view.depth_m, module.lens, v_mm, pitch_mm),
                                        config.defocus)
        t2 = time.perf_counter()
        add_sensor_noise(blurred, rng, config.noise)
        t3 = time.perf_counter()
        geometry.append(1e3 * (t1 - t0))
        defocus.append(1e3 * (t2 - t1))
        noise.append(1e3 * (t3 - t2))
        total.append(1e3 * (t3 - t0))
    load_after = os.getloadavg()
    frame = _stats(total)
    session = _whole_session(args.frames)
    result = {
        "benchmark": "sim_render_speed",
        "image_size": [camera.width_px, camera.height_px],
        "frames": len(total),
        "frame": frame,
        "fps_at_median": round(1000.0 / frame["median_ms"], 1),
        "meets_30_fps": frame["median_ms"] <= 1000.0 / 30.0,
        "stages": {"geometry": _stats(geometry), "defocus": _stats(defocus), "noise": _stats(noise)},
        "whole_session": session,
        "scene_planes": len(scene.planes),
        "defocus_levels": config.defocus.n_levels,
        "cv2_threads": cv2.getNumThreads(),
        "cpu_count": os.cpu_count(),
        "load_average_1_5_15_before": [round(x, 2) for x in load_before],
        "load_average_1_5_15_after": [round(x, 2) for x in load_after],
        "python": platform.python_version(),
        "opencv": cv2.__version__,
        "numpy": np.__version__,
    }
    write_json_atomic(RESULTS, result)
    return result


if __name__ == "__main__":
    print(json.dumps(main(), indent=2))
