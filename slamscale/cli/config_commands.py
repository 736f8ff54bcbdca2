"""``--config FILE|PRESET`` for the commands, and ``slamscale config``: which configuration a command runs with.

A command's configuration is its preset or file (or the defaults), then the command-line flags the user gave on top
(a flag left at None keeps the configuration's value). Flags are applied as dotted-key overrides through the strict
loader, so they are checked exactly like a config file.
"""

from __future__ import annotations

import argparse
import importlib
from typing import Any, Mapping

from slamscale.cli._common import CliError
from slamscale.config import dump_config, preset_names, resolve_config, with_overrides

# kind -> the configuration class ("module:attribute", imported when used: the pipeline's lives in tracker)
CONFIG_KINDS = {
    "pipeline": "tracker.pipeline:PipelineConfig",
    "simulate": "slamscale.session_sim:SessionSimConfig",
    "study": "slamscale.dff_experiment:DffExperimentConfig",
}


def config_class(kind: str) -> type:
    module, _, attr = CONFIG_KINDS[kind].partition(":")
    return getattr(importlib.import_module(module), attr)


def add_config_option(parser: argparse.ArgumentParser, kind: str, default_help: str = "the defaults") -> None:
    presets = ", ".join(preset_names(kind)) or "none"
    parser.add_argument("--config", default=None, metavar="FILE|PRESET",
                        help=f"{kind} configuration: a .toml/.json file or a preset ({presets}); flags given on the "
                             f"command line override it (default: {default_help}; see slamscale config --show "
                             f"--kind {kind})")


def build_config(args: argparse.Namespace, kind: str, flags: Mapping[str, Any] | None = None) -> Any:
    """The configuration of ``kind`` that ``args.config`` names, with the non-None ``flags`` (dotted keys) on top."""
    config = resolve_config(config_class(kind), kind, getattr(args, "config", None))
    given = {key: value for key, value in (flags or {}).items() if value is not None}
    return with_overrides(config, given, where="command-line flags") if given else config


def add_config_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("config", formatter_class=argparse.RawDescriptionHelpFormatter,
                       help="show the effective configuration of a command, or list the presets",
                       epilog="examples:\n  slamscale config --show                        # the pipeline defaults\n"
                              "  slamscale config --show --config tum-n900 > my.toml\n"
                              "  slamscale config --show --kind study --config quick --format json\n"
                              "  slamscale config --list")
    action = p.add_mutually_exclusive_group(required=True)
    action.add_argument("--show", action="store_true", help="print the effective configuration (loadable with --config)")
    action.add_argument("--list", action="store_true", help="list the presets of every kind")
    p.add_argument("--kind", choices=sorted(CONFIG_KINDS), default="pipeline",
                   help="pipeline (run, demo, batch), simulate or study (default: %(default)s)")
    p.add_argument("--config", default=None, metavar="FILE|PRESET", help="a .toml/.json file or a preset name")
    p.add_argument("--format", choices=("toml", "json"), default="toml")
    return p


def cmd_config(args) -> int:
    if args.list:
        for kind in sorted(CONFIG_KINDS):
            print(f"{kind:9s} {', '.join(preset_names(kind)) or '(none)'}")
        return 0
    if args.kind not in CONFIG_KINDS:  # pragma: no cover - argparse checks the choices
        raise CliError(f"unknown kind {args.kind!r}")
    print(dump_config(build_config(args, args.kind), args.format), end="")
    return 0
