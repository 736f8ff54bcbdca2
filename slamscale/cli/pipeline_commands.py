"""Commands that run the tracker and the mapping: demo, run, measure."""

from __future__ import annotations

import sys
from pathlib import Path

from slamscale.cli._common import CliError, progress_bar
from slamscale.cli.config_commands import build_config


def _pipeline_config(args):
    """--config (or the defaults) with the pipeline flags the command has and the user gave on top."""
    synthetic = getattr(args, "synthetic_focus", None)
    max_frames = getattr(args, "max_frames", None)
    return build_config(args, "pipeline", {
        "mapping": getattr(args, "mapping", None),
        "dff.method": getattr(args, "dff_method", None),
        "max_frames": None if max_frames is None else max(0, max_frames),
        "synthetic_focus.enabled": None if synthetic is None else True,
        "synthetic_focus.module": synthetic,
    })


def _run_and_report(sequence, config, out: Path, show_progress: bool, desc: str, name: str | None = None):
    from tracker.pipeline import run_pipeline
    from tracker.report import format_summary, write_report

    progress, close = progress_bar(show_progress, desc)
    try:
        result = run_pipeline(sequence, config, progress=progress)
    finally:
        close()
    summary = write_report(out, result, sequence.groundtruth, name or sequence.name)
    print(format_summary(summary))
    files = ", ".join(sorted(p.name for p in Path(out).iterdir()))
    print(f"report written to {out}/ ({files})")
    return result


def cmd_demo(args) -> int:
    import shutil
    import tempfile
    import time

    from slamscale.sequences import read_session
    from slamscale.sim.session import simulate_session

    t0 = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="slamscale-demo-"))
    try:
        session_dir = work / "session"
        print(f"simulating a {args.duration_s:g} s hand-held AR session (Nokia N900 camera model, 640x480, 30 fps)...",
              file=sys.stderr)
        simulate_session(session_dir, trajectory="orbit", duration_s=args.duration_s, seed=args.seed,
                         progress=not args.no_progress)
        sequence = read_session(session_dir)
        _run_and_report(sequence, _pipeline_config(args), args.out, not args.no_progress, "tracking + mapping",
                        name=f"simulated orbit session (seed {args.seed}, {args.duration_s:g} s)")
        if args.keep_session:
            shutil.copytree(session_dir, Path(args.out) / "session")
        print(f"demo finished in {time.perf_counter() - t0:.1f} s")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def cmd_run(args) -> int:
    from slamscale.sequences import open_sequence

    config = _pipeline_config(args)
    sequence = open_sequence(args.sequence)
    _run_and_report(sequence, config, args.out, not args.no_progress, f"run {sequence.name}")
    return 0


def cmd_measure(args) -> int:
    import numpy as np

    from slamscale.metre import MeasureStatus, follow_pair, measure_distance
    from slamscale.sequences import open_sequence
    from tracker.pipeline import run_pipeline

    try:
        x1, y1, x2, y2 = (float(v) for v in args.points.split(","))
    except ValueError:
        raise CliError(f"--points must be X1,Y1,X2,Y2 in pixels, got {args.points!r}") from None
    sequence = open_sequence(args.sequence)
    if not 0 <= args.frame < len(sequence):
        raise CliError(f"--frame {args.frame} is outside the sequence's {len(sequence)} frames")
    last = min(len(sequence), args.frame + 1 + max(0, args.follow))
    config = _pipeline_config(args)
    from dataclasses import replace

    config = replace(config, max_frames=last)
    progress, close = progress_bar(not args.no_progress, f"measure {sequence.name}")
    try:
        result = run_pipeline(sequence, config, progress=progress)
    finally:
        close()
    if not result.is_metric:
        raise CliError("the map never became metric (no usable DFF observation up to the measured frames): "
                       "there is no scale to measure with")
    used = [u for u in result.dff if u.status == "used"]
    scale_rel_sigma = min(u.observation.relative_sigma for u in used)
    traj = result.trajectory
    poses = {float(t): np.linalg.inv(T) for t, T in zip(traj.timestamps_s, traj.world_from_cam())}
    frames = list(range(args.frame, last))
    images = [sequence.image(i, grey=True, undistort=True) for i in frames]
    tracks = follow_pair(images, (x1, y1), (x2, y2))
    rows = []
    for k, i in enumerate(frames):
        t = float(sequence.timestamps_s[i])
        pose = poses.get(t)
        if pose is None or not np.all(np.isfinite(tracks[k])):
            if k == 0:
                raise CliError(f"frame {i} has no tracked pose (the tracker initialised at frame "
                               f"{result.init_frame}); pick a later --frame")
            break
        m = measure_distance(result.camera, pose, result.points_world, tracks[k, 0], tracks[k, 1],
                             scale_relative_sigma=scale_rel_sigma)
        if m.status is not MeasureStatus.OK and k == 0:
            raise CliError(f"cannot measure at frame {i}: {m.reason}")
        rows.append({"frame": i, "point_a_px": tracks[k, 0].tolist(), "point_b_px": tracks[k, 1].tolist(),
                     "status": m.status.value, "distance_mm": m.distance_mm if m.status is MeasureStatus.OK else None,
                     "sigma_mm": m.sigma_mm if m.status is MeasureStatus.OK else None})
    first = rows[0]
    print(f"distance at frame {first['frame']}: {first['distance_mm']:.1f} +- {first['sigma_mm']:.1f} mm "
          f"(scale from {len(used)} DFF observation(s), relative sigma {100 * scale_rel_sigma:.1f} %)")
    ok = [r["distance_mm"] for r in rows if r["distance_mm"] is not None]
    if len(ok) > 1:
        print(f"followed over {len(rows)} frames with pyramidal LK: {np.mean(ok):.1f} mm mean, "
              f"{np.std(ok):.1f} mm std")
    if args.json is not None:
        from slamscale.io_utils import write_json_atomic

        write_json_atomic(args.json, {"measurements": rows, "scale_relative_sigma": scale_rel_sigma})
    return 0
