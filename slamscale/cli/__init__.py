"""The ``slamscale`` command: the composition root (this package is the only part of slamscale that may import
``tracker``).

Every command maps expected errors (bad input, malformed files) to one clear line on stderr and exit code 1.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import textwrap
from pathlib import Path
from typing import Callable, Sequence

from slamscale.cli._common import CliError, EnumChoices
from slamscale.cli.batch_commands import add_batch_parsers, cmd_batch, cmd_batch_report
from slamscale.cli.commands import cmd_calibrate, cmd_dff, cmd_eval, cmd_simulate, cmd_study
from slamscale.cli.config_commands import add_config_option, add_config_parser, cmd_config
from slamscale.cli.pipeline_commands import cmd_demo, cmd_measure, cmd_run
from slamscale.cli.record_commands import add_record_parsers, cmd_export, cmd_preset, cmd_sweep
from slamscale.errors import SlamScaleError
from slamscale.sim.cameras import MODULE_ALIASES

# the choices of the options are the enums' values (tracker's are imported only when an option needs them)
BACKENDS = EnumChoices("tracker.local_mapping:BackendKind")
MAPPING_MODES = EnumChoices("tracker.mapping_worker:MappingMode")
DFF_READINGS = EnumChoices("tracker.pipeline:DffReadingPolicy")
DFF_METHODS = EnumChoices("slamscale.focus_events:DffMethod")

log = logging.getLogger("slamscale")

__all__ = ["CliError", "main"]

#: the longest session ``demo`` and ``simulate`` render (30 fps: 108 000 frames, tens of GB of PNG)
MAX_DURATION_S = 3600.0


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``slamscale demo: error: argument --seed: ... (see slamscale demo --help)``."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _int_at_least(low: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {value}")
        return value

    return parse


def _positive_float(high: float | None = None) -> Callable[[str], float]:
    limit = "" if high is None else f" and <= {high:g}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number > 0{limit}, got {text!r}") from None
        if not math.isfinite(value) or value <= 0.0 or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"must be a finite number > 0{limit}, got {text}")
        return value

    return parse


def _path(text: str) -> Path:
    if "\0" in text:
        raise argparse.ArgumentTypeError("a path cannot contain a NUL character")
    if not text:
        raise argparse.ArgumentTypeError("the path is empty")
    return Path(text)


_SEED = _int_at_least(0)
_DURATION = _positive_float(MAX_DURATION_S)
_POSITIVE = _positive_float()


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("-v", "--verbose", action="count", default=0, help="log progress (-vv for debug)")


def _parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    parser = _Parser(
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
              slamscale export session/ --format mars --out session-mars/
              slamscale sweep --device 0 --out sweep/
              slamscale preset fcam-n900 --out n900.json
              slamscale batch plan.toml --out results/ && slamscale batch-report results/

            Outputs never destroy anything: an existing --out / --json is replaced only when it is a slamscale
            output of the same kind (a report folder atomically), and never when it is or holds an input.
            """),
    )
    _add_common(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("demo", formatter_class=fmt, help="run the built-in simulated demo and write a report",
                       epilog="example:\n  slamscale demo --out slamscale-report")
    p.add_argument("--out", type=_path, default=Path("slamscale-report"),
                   help="report folder: new, or a slamscale report to replace (default: %(default)s)")
    p.add_argument("--seed", type=_SEED, default=0, help="random seed of the simulated session, >= 0 (default: %(default)s)")
    p.add_argument("--duration-s", type=_DURATION, default=6.0,
                   help=f"length of the simulated session, in (0, {MAX_DURATION_S:g}] s (default: %(default)s)")
    p.add_argument("--mapping", choices=BACKENDS, metavar="BACKEND", default=None,
                   help="%(choices)s: incremental (iSAM2, the default), batch (Levenberg-Marquardt) or none (no "
                        "optimisation: the tracker's own poses and points); overrides --config")
    add_config_option(p, "pipeline")
    p.add_argument("--keep-session", action="store_true", help="keep the simulated session in OUT/session")
    p.add_argument("--mapping-mode", choices=MAPPING_MODES, metavar="MODE", default=None,
                   help="%(choices)s: parallel (the default) or deterministic mapping (see slamscale run --help)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _add_common(p)

    p = sub.add_parser("study", formatter_class=fmt, help="the reference paper's N900 DFF study in simulation",
                       epilog="example:\n  slamscale study --out study/          # quick preset, ~30 s\n"
                              "  slamscale study --full --out study/   # 4 phones x 20 reps x 14 distances, ~6 min")
    p.add_argument("--full", action="store_true", help="the full study instead of the quick preset")
    add_config_option(p, "study", default_help="the preset quick, or full with --full")
    p.add_argument("--out", type=_path, default=None,
                   help="also write the JSON and the figures into this folder (new, or a study folder to replace)")
    p.add_argument("--no-progress", action="store_true")
    _add_common(p)

    p = sub.add_parser("calibrate", formatter_class=fmt, help="fit a lens-position model to distance samples",
                       epilog="example:\n  slamscale calibrate samples.csv --model hyperbolic --out cal.json\n"
                              "SAMPLES.csv has the columns distance_mm,lens_position.")
    p.add_argument("samples", type=_path, help="CSV with columns distance_mm,lens_position")
    p.add_argument("--model", required=True,
                   help="two-point | hyperbolic | hyperbolic-one-step | linear-dioptre | thin-lens-actuator")
    p.add_argument("--out", type=_path, required=True, help="calibration JSON to write (new, or one to replace)")
    p.add_argument("--focal-length-mm", type=_POSITIVE, default=None, help="focal length (thin-lens models)")
    p.add_argument("--position-sigma", type=_POSITIVE, default=None,
                   help="expected lens-position noise (sets the robust loss scale and the monotonicity tolerance)")
    p.add_argument("--near-mm", type=_POSITIVE, default=None, help="two-point: the near calibration distance to use")
    p.add_argument("--far-mm", type=_POSITIVE, default=None, help="two-point: the far calibration distance to use")
    p.add_argument("--reference-mm", type=_POSITIVE, default=70.0,
                   help="hyperbolic-one-step: the user calibration distance (default %(default)s mm); SAMPLES.csv then "
                        "needs a column 'unit' naming each sample's camera, with samples of every unit at it")
    _add_common(p)

    p = sub.add_parser("dff", formatter_class=fmt, help="distance to the focused plane from a focus sweep",
                       epilog="example:\n  slamscale dff sweep/ --calibration cal.json --roi 100,80,320,240\n"
                              "SWEEP_DIR holds images and sweep.csv with the columns image,lens_position.")
    p.add_argument("sweep_dir", type=_path)
    p.add_argument("--calibration", type=_path, required=True, help="calibration JSON (slamscale calibrate)")
    p.add_argument("--roi", default=None, help="focus region X,Y,W,H in pixels (default: the whole frame)")
    p.add_argument("--method", default=None, help="focus measure (default: the library default)")
    p.add_argument("--focal-length-mm", type=_POSITIVE, default=None,
                   help="the lens focal length: a distance not beyond it is rejected (thin-lens calibrations "
                        "already know theirs)")
    _add_common(p)

    p = sub.add_parser("eval", formatter_class=fmt, help="compare an estimated trajectory with ground truth",
                       epilog="example:\n  slamscale eval groundtruth.txt estimate.txt --align sim3")
    p.add_argument("groundtruth", type=_path)
    p.add_argument("estimate", type=_path)
    p.add_argument("--align", choices=("sim3", "se3"), default="sim3")
    p.add_argument("--max-difference-s", type=_POSITIVE, default=0.01, help="timestamp association tolerance")
    p.add_argument("--json", type=_path, default=None, help="also write the result as JSON (new, or one to replace)")
    p.add_argument("--strict-timestamps", action="store_true",
                   help="refuse a file with a repeated timestamp (default: keep the first pose, as evo does)")
    # accepted for old scripts: keeping the first pose of a repeated timestamp is now the default
    p.add_argument("--keep-duplicate-timestamps", action="store_true", help=argparse.SUPPRESS)
    _add_common(p)

    p = sub.add_parser("simulate", formatter_class=fmt, help="render a simulated recorded AR session",
                       epilog="example:\n  slamscale simulate --trajectory fr1_xyz_groundtruth.txt --out session/")
    p.add_argument("--trajectory", default=None,
                   help="TUM trajectory file (world_from_cam), or a generated one: orbit, rotation, planar, long")
    p.add_argument("--module", default="n900", choices=sorted(MODULE_ALIASES), help="simulated camera module")
    p.add_argument("--out", type=_path, required=True, help="the session folder to create (must not exist)")
    p.add_argument("--duration-s", type=_DURATION, default=None,
                   help=f"length in (0, {MAX_DURATION_S:g}] s (default: the whole file, 10 s for a generated one)")
    p.add_argument("--seed", type=_SEED, default=0, help="random seed, >= 0")
    add_config_option(p, "simulate")
    p.add_argument("--no-progress", action="store_true")
    _add_common(p)

    p = sub.add_parser("run", formatter_class=fmt, help="track, map and scale a recorded sequence",
                       epilog="example:\n  slamscale run session/ --mapping batch --out report/")
    p.add_argument("sequence", type=_path, help="a recorded session, TUM RGB-D, EuRoC mav0, KITTI odometry, MARS "
                   "logger or VideoIMUCapture folder")
    p.add_argument("--mapping", choices=BACKENDS, metavar="BACKEND", default=None,
                   help="%(choices)s: incremental (iSAM2, the default), batch (Levenberg-Marquardt) or none (no "
                        "optimisation: the tracker's own poses and points); overrides --config")
    p.add_argument("--out", type=_path, default=Path("slamscale-report"),
                   help="report folder: new, or a slamscale report to replace (default: %(default)s)")
    add_config_option(p, "pipeline")
    p.add_argument("--dff-method", choices=DFF_METHODS, metavar="METHOD", default=None,
                   help="%(choices)s: DFF from a sub-step peak of the recorded AF figure of merit (sweep) or the AF-lock position "
                        "(overrides --config)")
    p.add_argument("--synthetic-focus", default=None, metavar="MODULE", choices=sorted(MODULE_ALIASES),
                   help="for recordings without focus readings but with depth (TUM RGB-D): synthesize an AF lock "
                        "from the real depth map through this simulated camera module")
    p.add_argument("--max-frames", type=_int_at_least(0), default=None,
                   help="stop after this many frames (0: all; overrides --config)")
    p.add_argument("--dff-readings", choices=DFF_READINGS, metavar="POLICY", default=None,
                   help="%(choices)s: use every DFF reading (the default), or only those until the map is metric (to see how the "
                        "scale drifts from one reading at initialisation); overrides --config")
    p.add_argument("--mapping-mode", choices=MAPPING_MODES, metavar="MODE", default=None,
                   help="%(choices)s: parallel (the default): mapping in a worker process beside tracking (real time); "
                        "deterministic: each keyframe mapped before tracking goes on (reproducible); overrides --config")
    p.add_argument("--real-time", action="store_true",
                   help="play the recording at the rate its camera ran, as a live camera gives its frames (parallel "
                        "mode: the mapper gets the time a live session gives it; by default a recording is read as "
                        "fast as the tracker goes and the playback waits for the mapper)")
    p.add_argument("--no-progress", action="store_true")
    _add_common(p)

    p = sub.add_parser("measure", formatter_class=fmt, help="Metre: metric distance between two image points",
                       epilog="example:\n  slamscale measure session/ --frame 40 --points 300,200,420,260")
    p.add_argument("sequence", type=_path)
    p.add_argument("--frame", type=_int_at_least(0), required=True)
    p.add_argument("--points", required=True, help="X1,Y1,X2,Y2 in pixels of that frame")
    p.add_argument("--follow", type=_int_at_least(0), default=30,
                   help="frames to follow the pair with pyramidal LK after --frame (default: %(default)s)")
    p.add_argument("--synthetic-focus", default=None, metavar="MODULE", choices=sorted(MODULE_ALIASES),
                   help="as for run: synthesize the focus reading from real depth")
    p.add_argument("--mapping-mode", choices=MAPPING_MODES, metavar="MODE", default="deterministic",
                   help="%(choices)s, as for run; deterministic by default: a measurement on a recording is reproducible")
    p.add_argument("--json", type=_path, default=None,
                   help="also write the measurements as JSON (new, or one to replace)")
    p.add_argument("--no-progress", action="store_true")
    _add_common(p)
    add_record_parsers(sub, _add_common)
    _add_common(add_config_parser(sub))
    add_batch_parsers(sub, _add_common)
    return parser


# --- commands ---------------------------------------------------------------------------------------------------
COMMANDS: dict[str, Callable] = {
    "study": cmd_study,
    "demo": cmd_demo,
    "run": cmd_run,
    "measure": cmd_measure,
    "simulate": cmd_simulate,
    "eval": cmd_eval,
    "calibrate": cmd_calibrate,
    "dff": cmd_dff,
    "export": cmd_export,
    "sweep": cmd_sweep,
    "preset": cmd_preset,
    "config": cmd_config,
    "batch": cmd_batch,
    "batch-report": cmd_batch_report,
}


def _configure_logging(verbosity: int) -> None:
    # OpenCV logs its own line for an undecodable image before slamscale reports it (the user's choice wins)
    os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF" if verbosity <= 0 else "WARNING")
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
