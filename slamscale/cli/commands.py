"""Commands that need only the slamscale library: calibrate, dff, eval, simulate, study."""

from __future__ import annotations

import json
from pathlib import Path

from slamscale.cli._common import CliError, progress_bar, stage_progress_bars
from slamscale.cli.config_commands import build_config
from slamscale.config import resolve_config
from slamscale.errors import SlamScaleError


def cmd_calibrate(args) -> int:
    from slamscale import calibration
    from slamscale.cli.record_commands import sweep_samples_for_fit
    from slamscale.outputs import OutputKind, claim_output
    from slamscale.sweep_calibration import is_sweep_samples_csv

    if args.model not in calibration.MODEL_NAMES:
        raise CliError(f"unknown model {args.model!r}; choose one of {', '.join(calibration.MODEL_NAMES)}")
    if args.model in ("two-point", "thin-lens-actuator") and args.focal_length_mm is None:
        raise CliError(f"--model {args.model} needs --focal-length-mm (the lens focal length in mm)")
    with claim_output(args.out, OutputKind.CALIBRATION, inputs=[args.samples]) as out:
        kwargs = {}
        if args.model == "hyperbolic-one-step":
            distances, positions, units = calibration.read_unit_samples_csv(args.samples)
            kwargs["reference_distance_mm"] = args.reference_mm
            kwargs["reference_positions"] = calibration.per_unit_reference_positions(
                distances, positions, units, reference_distance_mm=args.reference_mm)
        elif is_sweep_samples_csv(args.samples):  # distance_mm,sweep_dir: each sweep's own peak is a sample
            distances, positions = sweep_samples_for_fit(args.samples)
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
        out.write_json(fit.model.to_dict())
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
        if roi.x + roi.width > w or roi.y + roi.height > h:
            raise CliError(f"--roi {args.roi} lies outside the {w}x{h} frames")
    observation = observation_from_sweep(
        list(recording.frames), recording.lens_positions, model, roi=roi,
        timestamps_s=recording.timestamps_s, method=args.method,
        focal_length_mm=args.focal_length_mm,
    )
    print(json.dumps(observation.to_dict()))
    return 0


def cmd_eval(args) -> int:
    from contextlib import nullcontext

    from slamscale.evaluation import format_table, run_eval
    from slamscale.outputs import OutputKind, claim_output

    inputs = [args.groundtruth, args.estimate]
    with claim_output(args.json, OutputKind.EVALUATION, inputs=inputs) if args.json else nullcontext() as out:
        result = run_eval(args.groundtruth, args.estimate, max_difference_s=args.max_difference_s, align=args.align,
                          duplicates="error" if args.strict_timestamps else "keep_first")
        print(format_table(result))
        if out is not None:
            out.write_json(result.to_dict())
    return 0


def cmd_simulate(args) -> int:
    from slamscale.outputs import OutputKind, claim_output
    from slamscale.session_sim import simulate_session

    trajectory_file = args.trajectory if args.trajectory and Path(args.trajectory).exists() else None
    with claim_output(args.out, OutputKind.SESSION, inputs=[trajectory_file]):
        with progress_bar(not args.no_progress, "simulate") as progress:
            s = simulate_session(args.out, trajectory=args.trajectory, duration_s=args.duration_s, seed=args.seed,
                                 module=args.module, config=build_config(args, "simulate"), progress=progress)
    print(f"wrote {args.out}: {s.n_frames} frames ({s.duration_s:g} s at {s.fps:g} fps) from the {s.module_name} "
          f"camera model, {len(s.lock_frames)} AF lock(s) in {s.n_hunts} hunt(s)")
    return 0


def cmd_study(args) -> int:
    from contextlib import nullcontext

    from slamscale.dff_experiment import DffExperimentConfig
    from slamscale.outputs import OutputKind, claim_output

    if args.full and args.config is not None:
        raise CliError("give either --full or --config, not both (--full is --config full)")
    config = resolve_config(DffExperimentConfig, "study", args.config or ("full" if args.full else "quick"))
    with claim_output(args.out, OutputKind.STUDY) if args.out is not None else nullcontext() as out:
        result = _study(config, args.no_progress)
        print(result.table())
        if out is not None:
            from slamscale.plots import save_experiment_figures

            with out.folder() as folder:
                (folder / "dff_study.json").write_text(json.dumps(result.to_dict(), indent=2) + "\n")
                paths = save_experiment_figures(result, folder, "dff_study")
            print(f"wrote {Path(args.out) / 'dff_study.json'} and {len(paths)} figures")
    return 0


def _study(config, no_progress: bool):
    from slamscale.dff_experiment import run_dff_experiment

    with stage_progress_bars(not no_progress) as progress:
        return run_dff_experiment(config, progress=progress)
