"""The ``slamscale`` command: the composition root (the only module that may import ``tracker``).

Every command maps expected errors (bad input, malformed files) to one clear line on stderr and exit code 1.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import textwrap
from pathlib import Path
from typing import Callable, Sequence

from slamscale.errors import SlamScaleError

log = logging.getLogger("slamscale")


class CliError(SlamScaleError):
    """A command-line usage problem reported as one line."""


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("-v", "--verbose", action="count", default=0, help="log progress (-vv for debug)")


def _parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(
        prog="slamscale", formatter_class=fmt,
        description="Metric scale for monocular AR maps from the camera's autofocus (depth from focus).",
        epilog=textwrap.dedent("""\
            examples:
              slamscale demo                                  # simulated session end to end, report in ./slamscale-report
              slamscale study                                 # the paper's N900 DFF study (quick preset)
              slamscale calibrate samples.csv --model thin-lens-actuator --focal-length-mm 5.2 --out cal.json
              slamscale dff SWEEP_DIR --calibration cal.json --roi 960,728,640,480
              slamscale eval groundtruth.txt estimate.txt
              slamscale simulate --trajectory groundtruth.txt --out session/
              slamscale run session/ --mapping incremental --out report/
              slamscale measure session/ --frame 40 --points 300,200,420,260
            """),
    )
    _add_common(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("demo", formatter_class=fmt, help="run the built-in simulated demo and write a report",
                       epilog="example:\n  slamscale demo --out slamscale-report")
    p.add_argument("--out", type=Path, default=Path("slamscale-report"), help="report folder (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulated session (default: %(default)s)")
    p.add_argument("--duration-s", type=float, default=6.0, help="length of the simulated session")
    p.add_argument("--mapping", choices=("incremental", "batch"), default="incremental")
    p.add_argument("--keep-session", action="store_true", help="keep the simulated session in OUT/session")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _add_common(p)

    p = sub.add_parser("study", formatter_class=fmt, help="the reference paper's N900 DFF study in simulation",
                       epilog="example:\n  slamscale study --out study/          # quick preset, ~30 s\n"
                              "  slamscale study --full --out study/   # 4 phones x 20 reps x 14 distances, ~6 min")
    p.add_argument("--full", action="store_true", help="the full study instead of the quick preset")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON and the figures into this folder")
    p.add_argument("--no-progress", action="store_true")
    _add_common(p)

    p = sub.add_parser("calibrate", formatter_class=fmt, help="fit a lens-position model to distance samples",
                       epilog="example:\n  slamscale calibrate samples.csv --model hyperbolic --out cal.json\n"
                              "SAMPLES.csv has the columns distance_mm,lens_position.")
    p.add_argument("samples", type=Path, help="CSV with columns distance_mm,lens_position")
    p.add_argument("--model", required=True,
                   help="two-point | hyperbolic | hyperbolic-one-step | linear-dioptre | thin-lens-actuator")
    p.add_argument("--out", type=Path, required=True, help="calibration JSON to write")
    p.add_argument("--focal-length-mm", type=float, default=None, help="focal length (thin-lens models)")
    p.add_argument("--position-sigma", type=float, default=None,
                   help="expected lens-position noise (sets the robust loss scale and the monotonicity tolerance)")
    p.add_argument("--near-mm", type=float, default=None, help="two-point: the near calibration distance to use")
    p.add_argument("--far-mm", type=float, default=None, help="two-point: the far calibration distance to use")
    p.add_argument("--reference-mm", type=float, default=70.0,
                   help="hyperbolic-one-step: the user calibration distance (default %(default)s mm); SAMPLES.csv then "
                        "needs a column 'unit' naming each sample's camera, with samples of every unit at it")
    _add_common(p)

    p = sub.add_parser("dff", formatter_class=fmt, help="distance to the focused plane from a focus sweep",
                       epilog="example:\n  slamscale dff sweep/ --calibration cal.json --roi 100,80,320,240\n"
                              "SWEEP_DIR holds images and sweep.csv with the columns image,lens_position.")
    p.add_argument("sweep_dir", type=Path)
    p.add_argument("--calibration", type=Path, required=True, help="calibration JSON (slamscale calibrate)")
    p.add_argument("--roi", default=None, help="focus region X,Y,W,H in pixels (default: the whole frame)")
    p.add_argument("--method", default=None, help="focus measure (default: the library default)")
    _add_common(p)

    p = sub.add_parser("eval", formatter_class=fmt, help="compare an estimated trajectory with ground truth",
                       epilog="example:\n  slamscale eval groundtruth.txt estimate.txt --align sim3")
    p.add_argument("groundtruth", type=Path)
    p.add_argument("estimate", type=Path)
    p.add_argument("--align", choices=("sim3", "se3"), default="sim3")
    p.add_argument("--max-difference-s", type=float, default=0.01, help="timestamp association tolerance")
    p.add_argument("--json", type=Path, default=None, help="also write the result as JSON")
    p.add_argument("--keep-duplicate-timestamps", action="store_true",
                   help="keep the first pose of a repeated timestamp instead of failing")
    _add_common(p)

    p = sub.add_parser("simulate", formatter_class=fmt, help="render a simulated recorded AR session",
                       epilog="example:\n  slamscale simulate --trajectory fr1_xyz_groundtruth.txt --out session/")
    p.add_argument("--trajectory", default=None,
                   help="TUM trajectory file (world_from_cam), or a generated one: orbit, rotation, planar, long")
    p.add_argument("--module", default="n900", choices=("n900", "rpi3"), help="simulated camera module")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--duration-s", type=float, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    _add_common(p)

    p = sub.add_parser("run", formatter_class=fmt, help="track, map and scale a recorded sequence",
                       epilog="example:\n  slamscale run session/ --mapping batch --out report/")
    p.add_argument("sequence", type=Path, help="recorded-session folder, TUM RGB-D folder or EuRoC mav0 folder")
    p.add_argument("--mapping", choices=("incremental", "batch"), default="incremental")
    p.add_argument("--out", type=Path, default=Path("slamscale-report"))
    p.add_argument("--dff-method", choices=("sweep", "af-lock"), default="sweep",
                   help="DFF from a sub-step peak of the recorded AF figure of merit (sweep) or the AF-lock position")
    p.add_argument("--synthetic-focus", default=None, metavar="MODULE", choices=("n900", "rpi3"),
                   help="for recordings without focus readings but with depth (TUM RGB-D): synthesize an AF lock "
                        "from the real depth map through this simulated camera module")
    p.add_argument("--max-frames", type=int, default=0, help="stop after this many frames (0: all)")
    p.add_argument("--no-progress", action="store_true")
    _add_common(p)

    p = sub.add_parser("measure", formatter_class=fmt, help="Metre: metric distance between two image points",
                       epilog="example:\n  slamscale measure session/ --frame 40 --points 300,200,420,260")
    p.add_argument("sequence", type=Path)
    p.add_argument("--frame", type=int, required=True)
    p.add_argument("--points", required=True, help="X1,Y1,X2,Y2 in pixels of that frame")
    p.add_argument("--follow", type=int, default=30, help="frames to follow the pair with pyramidal LK")
    p.add_argument("--synthetic-focus", default=None, metavar="MODULE", choices=("n900", "rpi3"),
                   help="as for run: synthesize the focus reading from real depth")
    p.add_argument("--json", type=Path, default=None, help="also write the measurements as JSON")
    p.add_argument("--no-progress", action="store_true")
    _add_common(p)
    return parser


# --- commands ---------------------------------------------------------------------------------------------------
def cmd_calibrate(args) -> int:
    from slamscale import calibration

    if args.model not in calibration.MODEL_NAMES:
        raise CliError(f"unknown model {args.model!r}; choose one of {', '.join(calibration.MODEL_NAMES)}")
    kwargs = {}
    if args.model == "hyperbolic-one-step":
        distances, positions, units = calibration.read_unit_samples_csv(args.samples)
        kwargs["reference_distance_mm"] = args.reference_mm
        kwargs["reference_positions"] = calibration.per_unit_reference_positions(
            distances, positions, units, reference_distance_mm=args.reference_mm)
    else:
        distances, positions = calibration.read_samples_csv(args.samples)
    if args.model == "two-point":
        if args.near_mm is not None:
            kwargs["near_distance_mm"] = args.near_mm
        if args.far_mm is not None:
            kwargs["far_distance_mm"] = args.far_mm
    if args.focal_length_mm is not None:
        kwargs["focal_length_mm"] = args.focal_length_mm
    if args.position_sigma is not None:
        kwargs["position_sigma"] = args.position_sigma
    fit = calibration.fit_calibration(args.model, distances, positions, **kwargs)
    calibration.save_calibration(fit.model, args.out)
    print(fit.report())
    print(f"wrote {args.out}")
    return 0


def _parse_roi(text: str | None):
    if text is None:
        return None
    from slamscale.focus import Roi

    try:
        return Roi.parse(text)
    except SlamScaleError:
        raise
    except ValueError as exc:
        raise CliError(f"--roi must be X,Y,W,H in pixels: {exc}") from None


def cmd_dff(args) -> int:
    from slamscale.calibration import load_calibration
    from slamscale.dff import observation_from_sweep
    from slamscale.sweep_io import read_sweep_dir

    model = load_calibration(args.calibration)
    recording = read_sweep_dir(args.sweep_dir)
    roi = _parse_roi(args.roi)
    if roi is not None:
        h, w = recording.frames[0].shape[:2]
        if roi.x < 0 or roi.y < 0 or roi.x + roi.width > w or roi.y + roi.height > h:
            raise CliError(f"--roi {args.roi} lies outside the {w}x{h} frames")
    if len(recording.frames) < 3:
        obs = {"status": "rejected", "distance_mm": None, "sigma_mm": None,
               "reason": f"a sweep needs at least 3 frames at distinct lens positions, got {len(recording.frames)}"}
        print(json.dumps(obs))
        return 0
    observation = observation_from_sweep(
        list(recording.frames), recording.lens_positions, model, roi=roi,
        timestamps_s=recording.timestamps_s, method=args.method,
    )
    print(json.dumps(observation.to_dict()))
    return 0


def cmd_eval(args) -> int:
    from slamscale.evaluation import format_table, run_eval
    from slamscale.io_utils import write_json_atomic

    result = run_eval(args.groundtruth, args.estimate, max_difference_s=args.max_difference_s, align=args.align,
                      duplicates="keep_first" if args.keep_duplicate_timestamps else "error")
    print(format_table(result))
    if args.json is not None:
        write_json_atomic(args.json, result.to_dict())
    return 0


def cmd_simulate(args) -> int:
    from slamscale.sim.session import simulate_session

    summary = simulate_session(args.out, trajectory=args.trajectory, duration_s=args.duration_s, seed=args.seed,
                               module=args.module, progress=not args.no_progress)
    print(f"wrote {args.out}: {summary}")
    return 0


def _progress_bar(enabled: bool, desc: str):
    """A tqdm-driven ``progress(done, total)`` callback, and a closer."""
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=None, desc=desc, unit="frame", leave=False, file=sys.stderr)

    def update(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
        bar.n = done
        bar.refresh()

    return update, bar.close


def _pipeline_config(args):
    from slamscale.focus_events import LockObservationConfig
    from tracker.pipeline import PipelineConfig, SyntheticFocusConfig

    synth = SyntheticFocusConfig(enabled=args.synthetic_focus is not None, module=args.synthetic_focus or "n900")
    return PipelineConfig(mapping=getattr(args, "mapping", "incremental"),
                          dff=LockObservationConfig(method=getattr(args, "dff_method", "sweep")),
                          synthetic_focus=synth, max_frames=max(0, int(getattr(args, "max_frames", 0) or 0)))


def _run_and_report(sequence, config, out: Path, show_progress: bool, desc: str, name: str | None = None):
    from tracker.pipeline import run_pipeline
    from tracker.report import format_summary, write_report

    progress, close = _progress_bar(show_progress, desc)
    try:
        result = run_pipeline(sequence, config, progress=progress)
    finally:
        close()
    summary = write_report(out, result, sequence.groundtruth, name or sequence.name)
    print(format_summary(summary))
    print(f"report written to {out}/ (trajectory.txt, keyframes.txt, map.ply, summary.json, *.png)")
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
        args.synthetic_focus = None
        args.dff_method = "sweep"
        _run_and_report(sequence, _pipeline_config(args), args.out, not args.no_progress, "tracking + mapping",
                        name=f"simulated orbit session (seed {args.seed}, {args.duration_s:g} s)")
        if args.keep_session:
            shutil.copytree(session_dir, Path(args.out) / "session")
        print(f"demo finished in {time.perf_counter() - t0:.1f} s")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def cmd_study(args) -> int:
    from slamscale.dff_experiment import DffExperimentConfig, run_dff_experiment

    config = DffExperimentConfig.full() if args.full else DffExperimentConfig.quick()
    progress, close = None, (lambda: None)
    if not args.no_progress:
        from tqdm import tqdm

        state: dict = {}

        def stage_bar(stage: str, done: int, total: int) -> None:
            if state.get("stage") != stage:
                if "bar" in state:
                    state["bar"].close()
                state["stage"], state["bar"] = stage, tqdm(total=total, desc=stage, leave=False, file=sys.stderr)
            state["bar"].n = done
            state["bar"].refresh()

        progress = stage_bar
        close = lambda: state["bar"].close() if "bar" in state else None  # noqa: E731
    try:
        result = run_dff_experiment(config, progress=progress)
    finally:
        close()
    print(result.table())
    if args.out is not None:
        from slamscale.io_utils import write_json_atomic
        from slamscale.plots import save_experiment_figures

        write_json_atomic(Path(args.out) / "dff_study.json", result.to_dict())
        paths = save_experiment_figures(result, args.out, "dff_study")
        print(f"wrote {Path(args.out) / 'dff_study.json'} and {len(paths)} figures")
    return 0


def cmd_run(args) -> int:
    from slamscale.sequences import open_sequence

    sequence = open_sequence(args.sequence)
    _run_and_report(sequence, _pipeline_config(args), args.out, not args.no_progress, f"run {sequence.name}")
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
    progress, close = _progress_bar(not args.no_progress, f"measure {sequence.name}")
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


COMMANDS: dict[str, Callable] = {
    "study": cmd_study,
    "demo": cmd_demo,
    "run": cmd_run,
    "measure": cmd_measure,
    "simulate": cmd_simulate,
    "eval": cmd_eval,
    "calibrate": cmd_calibrate,
    "dff": cmd_dff,
}


def _configure_logging(verbosity: int) -> None:
    level = logging.WARNING if verbosity <= 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr, force=True)


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    _configure_logging(args.verbose)
    if args.command is None:
        parser.print_help()
        return 1
    handler = COMMANDS.get(args.command)
    if handler is None:
        print(f"slamscale: error: the {args.command!r} command is not available yet", file=sys.stderr)
        return 1
    try:
        return int(handler(args) or 0)
    except SlamScaleError as exc:
        print(f"slamscale {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"slamscale {args.command}: error: {exc.strerror or exc}: {exc.filename or ''}".rstrip(": "),
              file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"slamscale {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
