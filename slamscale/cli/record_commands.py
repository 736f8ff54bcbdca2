"""Commands for recordings and real cameras: export, sweep, preset; and the sweeps-at-known-distances samples of
``slamscale calibrate``."""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from pathlib import Path
from typing import Callable

from slamscale.cli._common import CliError, progress_bar


def add_record_parsers(sub, add_common: Callable[[argparse.ArgumentParser], None]) -> None:
    """The subparsers of this module's commands."""
    fmt = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser("export", formatter_class=fmt, help="write a recording in another recorder's format",
                       epilog=textwrap.dedent("""\
                           example:
                             slamscale export session/ --format mars --out session-mars/
                           formats: mars (MARS logger), videoimu (VideoIMUCapture), kitti (KITTI odometry), tum (TUM
                           RGB-D); see datasets/README.md for what each keeps."""))
    p.add_argument("sequence", type=Path, help="a slamscale session (or any folder `slamscale run` reads)")
    p.add_argument("--format", required=True, choices=("mars", "videoimu", "kitti", "tum"))
    p.add_argument("--out", type=Path, required=True, help="the new folder to write")
    add_common(p)

    p = sub.add_parser("sweep", formatter_class=fmt, help="record a focus sweep with a UVC webcam (V4L2)",
                       epilog=textwrap.dedent("""\
                           example:
                             slamscale sweep --device 0 --out sweep-150mm/ --focus-min 0 --focus-max 255 --step 5
                           Find the focus range with `v4l2-ctl -d /dev/video0 --list-ctrls` (focus_absolute)."""))
    p.add_argument("--device", type=int, required=True, help="V4L2 device number (/dev/videoN)")
    p.add_argument("--out", type=Path, required=True, help="the sweep folder to write (images + sweep.csv)")
    p.add_argument("--focus-min", type=int, default=0)
    p.add_argument("--focus-max", type=int, default=255)
    p.add_argument("--step", type=int, default=5)
    p.add_argument("--settle-s", type=float, default=0.5, help="read frames this long after each step, keep the last")
    p.add_argument("--no-progress", action="store_true")
    add_common(p)

    p = sub.add_parser("preset", formatter_class=fmt, help="a published lens-driver calibration as a calibration file",
                       epilog=textwrap.dedent("""\
                           examples:
                             slamscale preset                                   # list the presets
                             slamscale preset fcam-n900 --out n900.json
                             slamscale preset --from-table ../shared/data/af_calibrations/libcamera_rpi_af_maps.json \\
                                 --entry imx708 --out imx708.json"""))
    p.add_argument("name", nargs="?", default=None, help="preset name (none: list them)")
    p.add_argument("--from-table", type=Path, default=None, help="read an FCam / libcamera table file instead")
    p.add_argument("--entry", default=None, help="with --from-table: the libcamera sensor (imx708, imx708_wide, ...)")
    p.add_argument("--out", type=Path, default=None, help="calibration JSON to write (default: print it)")
    add_common(p)


def cmd_export(args) -> int:
    from slamscale.sequences.export import export_recording

    sequence = export_recording(args.sequence, args.format, args.out)
    print(f"wrote {args.out} ({args.format}, {len(sequence)} frames from {sequence.name})")
    return 0


def _open_camera(device: int):
    """(capture, clock) of V4L2 device ``device``; tests replace this with a simulated camera."""
    import time

    from slamscale.sweep_capture import open_v4l2_camera

    return open_v4l2_camera(device), time.monotonic


def cmd_sweep(args) -> int:
    from slamscale.sweep_capture import SweepCaptureConfig, capture_sweep

    config = SweepCaptureConfig(args.focus_min, args.focus_max, args.step, args.settle_s)
    if args.out.exists():
        raise CliError(f"--out {args.out} already exists; choose a new folder")
    capture, clock = _open_camera(args.device)
    try:
        with progress_bar(not args.no_progress, "sweep") as progress:
            result = capture_sweep(capture, args.out, config, clock=clock, progress=progress)
    finally:
        capture.release()
    print(f"wrote {result.out_dir}: {len(result.lens_positions)} frames, focus {result.lens_positions[0]:g} .. "
          f"{result.lens_positions[-1]:g}")
    return 0


def cmd_preset(args) -> int:
    from slamscale.calibration import save_calibration
    from slamscale.calibration.presets import PRESETS, load_af_table, preset_calibration

    if args.from_table is not None:
        if args.name is not None:
            raise CliError("give a preset name or --from-table, not both")
        model = load_af_table(args.from_table, args.entry)
    elif args.name is None:
        for name, (_, what) in PRESETS.items():
            print(f"{name:24s} {what}")
        return 0
    else:
        model = preset_calibration(args.name)
    if args.out is None:
        print(json.dumps(model.to_dict()))
        return 0
    save_calibration(model, args.out)
    near, far = model.distance_range_mm
    print(f"wrote {args.out}: {model.kind}, lens positions {model.position_range[0]:g} .. {model.position_range[1]:g} "
          f"({near:.0f} mm .. {'infinity' if far == float('inf') else f'{far:.0f} mm'})")
    return 0


def sweep_samples_for_fit(path: Path):
    """``slamscale calibrate`` on a ``distance_mm,sweep_dir`` CSV: each sweep's peak, printed, as the samples."""
    from slamscale.sweep_calibration import accepted_samples, samples_from_sweeps

    samples = samples_from_sweeps(path)
    for s in samples:
        what = f"peak {s.peak.peak_position:.2f} +- {s.peak.peak_sigma:.2f}" if s.peak.ok else \
            f"rejected ({s.peak.status.value}: {s.peak.reason})"
        print(f"sweep {s.sweep_dir.name} at {s.distance_mm:g} mm: {what}", file=sys.stdout)
    distances, positions, _ = accepted_samples(samples)
    return distances, positions
