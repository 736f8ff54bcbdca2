"""Commands that run the tracker and the mapping: demo, run, measure.

Each one claims its output (``slamscale.outputs``) and checks its inputs before any tracking: a mistake costs a
second, not a whole run.
"""

from __future__ import annotations

import sys
from contextlib import nullcontext

import numpy as np

from slamscale.cli._common import CliError, progress_bar
from slamscale.cli.config_commands import build_config
from slamscale.outputs import OutputKind, claim_output

#: the association tolerance of the report's evaluation (tracker.report.evaluate_result)
_EVAL_MAX_DIFFERENCE_S = 0.02


def _pipeline_config(args):
    """--config (or the defaults) with the pipeline flags the command has and the user gave on top."""
    synthetic = getattr(args, "synthetic_focus", None)
    return build_config(args, "pipeline", {
        "mapping.backend": getattr(args, "mapping", None),
        "mode": getattr(args, "mapping_mode", None),
        "dff_readings": getattr(args, "dff_readings", None),
        "dff.method": getattr(args, "dff_method", None),
        "max_frames": getattr(args, "max_frames", None),
        "playback_real_time": True if getattr(args, "real_time", False) else None,
        "synthetic_focus.enabled": None if synthetic is None else True,
        "synthetic_focus.module": synthetic,
    })


def for_pipeline(sequence, config):
    """The sequence the pipeline runs on: with synthesized focus readings when ``config.synthetic_focus`` says so
    (:func:`slamscale.sim.synthetic_focus.with_synthetic_focus`), else the sequence itself."""
    from slamscale.sim.synthetic_focus import with_synthetic_focus

    return with_synthetic_focus(sequence, config.synthetic_focus)


def check_sequence(sequence, where: str, n_frames: int, synthetic_focus: str | None) -> None:
    """What can be known about ``sequence`` before tracking its first ``n_frames`` frames: synthetic focus needs
    depth, and ground truth must overlap the frames in time (else the evaluation would fail after all the work)."""
    if synthetic_focus is not None and not sequence.has_depth:
        raise CliError(f"--synthetic-focus {synthetic_focus} makes the focus reading from depth maps, and {where} has "
                       "none; run without --synthetic-focus (the map stays up to scale) or use a recording with depth")
    gt = sequence.groundtruth
    if gt is None or len(gt) == 0:
        return
    from slamscale.sequences.base import nearest_indices

    frames_t = np.asarray(sequence.timestamps_s[:n_frames], dtype=np.float64)
    k = nearest_indices(gt.timestamps_s, frames_t)
    if not np.any(np.abs(gt.timestamps_s[k] - frames_t) <= _EVAL_MAX_DIFFERENCE_S):
        raise CliError(
            f"the ground truth of {where} spans [{gt.timestamps_s[0]:.3f}, {gt.timestamps_s[-1]:.3f}] s and the "
            f"{len(frames_t)} frames [{frames_t[0]:.3f}, {frames_t[-1]:.3f}] s: no frame has a ground-truth pose "
            f"within {_EVAL_MAX_DIFFERENCE_S * 1000:g} ms; the two clocks differ (fix the timestamps, or move the "
            "ground-truth file away to run without evaluation)")


def _run_and_report(out, sequence, config, show_progress: bool, desc: str, name: str | None = None,
                    include: dict | None = None):
    from tracker.pipeline import run_pipeline
    from tracker.report import format_summary, write_report

    with progress_bar(show_progress, desc) as progress:
        result = run_pipeline(for_pipeline(sequence, config), config, progress=progress)
    summary = write_report(out.path, result, sequence.groundtruth, name or sequence.name, include=include)
    print(format_summary(summary))
    files = ", ".join(sorted(p.name for p in out.path.iterdir() if not p.name.startswith(".")))
    print(f"report written to {out.display}/ ({files})")
    return result


def cmd_demo(args) -> int:
    import time

    from slamscale.outputs import clean_legacy_demo_folders
    from slamscale.sequences import read_session
    from slamscale.session_sim import simulate_session

    t0 = time.perf_counter()
    with claim_output(args.out, OutputKind.REPORT) as out:
        clean_legacy_demo_folders()
        session_dir = out.work_dir() / "session"  # next to the report: moved into it by --keep-session
        print(f"simulating a {args.duration_s:g} s hand-held AR session (Nokia N900 camera model, 640x480, 30 fps)...",
              file=sys.stderr)
        with progress_bar(not args.no_progress, "simulate") as progress:
            simulate_session(session_dir, trajectory="orbit", duration_s=args.duration_s, seed=args.seed,
                             progress=progress)
        sequence = read_session(session_dir)
        _run_and_report(out, sequence, _pipeline_config(args), not args.no_progress, "tracking + mapping",
                        name=f"simulated orbit session (seed {args.seed}, {args.duration_s:g} s)",
                        include={"session": session_dir} if args.keep_session else None)
    print(f"demo finished in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_run(args) -> int:
    from slamscale.sequences import open_sequence

    with claim_output(args.out, OutputKind.REPORT, inputs=[args.sequence]) as out:
        config = _pipeline_config(args)
        sequence = open_sequence(args.sequence)
        n = len(sequence) if config.max_frames == 0 else min(len(sequence), config.max_frames)
        check_sequence(sequence, str(args.sequence), n, args.synthetic_focus)
        _run_and_report(out, sequence, config, not args.no_progress, f"run {sequence.name}")
    return 0


def _parse_points(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4 or not all(np.isfinite(values)):
        raise CliError(f"--points must be X1,Y1,X2,Y2 in pixels, got {text!r}")
    return values  # type: ignore[return-value]


def cmd_measure(args) -> int:
    from dataclasses import replace

    from slamscale.metre import MetreStatus, map_scale_relative_sigma, measure_along
    from slamscale.online_dff import DffReadingStatus
    from slamscale.sequences import open_sequence
    from tracker.pipeline import run_pipeline

    x1, y1, x2, y2 = _parse_points(args.points)
    with claim_output(args.json, OutputKind.MEASUREMENTS, inputs=[args.sequence]) if args.json else nullcontext() \
            as out:
        sequence = open_sequence(args.sequence)
        if not 0 <= args.frame < len(sequence):
            raise CliError(f"--frame {args.frame} is outside the sequence's {len(sequence)} frames")
        w, h = sequence.camera.width_px, sequence.camera.height_px
        if not all(0 <= x < w and 0 <= y < h for x, y in ((x1, y1), (x2, y2))):
            raise CliError(f"--points {args.points} lie outside the {w}x{h} frames")
        last = min(len(sequence), args.frame + 1 + args.follow)
        check_sequence(sequence, str(args.sequence), last, args.synthetic_focus)
        config = replace(_pipeline_config(args), max_frames=last)
        with progress_bar(not args.no_progress, f"measure {sequence.name}") as progress:
            result = run_pipeline(for_pipeline(sequence, config), config, progress=progress)
        if not result.is_metric:
            raise CliError("the map never became metric (no usable DFF observation up to the measured frames): "
                           "there is no scale to measure with")
        used = [u for u in result.dff if u.status is DffReadingStatus.USED]
        metre = measure_along(sequence, result.trajectory, result.points_world, result.camera,
                              frame_index=args.frame, pixel_a=(x1, y1), pixel_b=(x2, y2), follow=args.follow,
                              scale_relative_sigma=map_scale_relative_sigma(u.observation.relative_sigma for u in used))
        if metre.status is MetreStatus.NO_POSE:
            raise CliError(f"{metre.reason} (the tracker initialised at frame {result.init_frame}); pick a later "
                           "--frame")
        if metre.status is not MetreStatus.OK:
            raise CliError(metre.reason)
        first = metre.frames[0].measurement
        print(f"distance at frame {args.frame}: {first.distance_mm:.1f} +- {first.sigma_mm:.1f} mm "
              f"(scale from {len(used)} DFF observation(s), relative sigma {100 * metre.scale_relative_sigma:.1f} %)")
        measured = metre.distances_mm()
        line = f"followed over {metre.followed_frames} of {args.follow} requested frame(s) with pyramidal LK"
        if len(measured) > 1:
            line += f": {np.mean(measured):.1f} mm mean, {np.std(measured):.1f} mm std over {len(measured)} frames"
        if metre.stopped is not None:
            line += f" (stopped: {metre.stopped})"
        print(line)
        if out is not None:
            out.write_json(metre.to_dict())
    return 0
