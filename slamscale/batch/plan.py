"""A batch plan: which sequences, under which configurations (a TOML file, read strictly).

::

    set = { max_frames = 300 }                 # optional: overrides for every task (dotted keys or tables)

    [[sequences]]
    path = "recordings/*/"                     # a path or a glob, relative to the plan file ("/" at the end: folders)

    [[sequences]]
    path = "../data/tum_fr1_xyz_37"
    name = "fr1_xyz"                           # optional label (default: the shortest unique end of the path)
    set = { "synthetic_focus.enabled" = true } # optional: overrides for this sequence's tasks

    [[configs]]
    preset = "default"                         # a preset of the configuration kind, or file = "my.toml"; or neither
    name = "isam2"                             # optional (default: the preset name or the file's stem)
    set = { "dff.method" = "af-lock" }         # optional overrides

    [grid]                                     # optional: every configuration crossed with every combination
    "mapping.backend" = ["incremental", "batch"]

Each (sequence, configuration) is one task. A configuration is resolved as: preset or file, the plan's ``set``, the
configuration's ``set``, one combination of the grid, then the sequence's ``set``. Everything is checked when the
plan is read (unknown keys, bad values, globs that match nothing, duplicate names), before any task runs.
"""

from __future__ import annotations

import glob
import itertools
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from slamscale.config import from_mapping, load_config, load_preset, to_mapping, with_overrides
from slamscale.errors import DataFormatError

__all__ = ["BatchPlan", "PlannedConfig", "PlannedSequence", "load_plan", "parse_plan"]


# --- the file's schema (read with slamscale.config's strict loader) ---------------------------------------------
@dataclass(frozen=True)
class SequenceEntry:
    path: str
    name: str | None = None
    set: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ConfigEntry:
    name: str | None = None
    preset: str | None = None
    file: str | None = None
    set: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PlanFile:
    sequences: tuple[SequenceEntry, ...]
    configs: tuple[ConfigEntry, ...] = (ConfigEntry(),)
    set: dict[str, Any] = field(default_factory=dict)
    grid: dict[str, tuple[Any, ...]] = field(default_factory=dict)


# --- the resolved plan -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlannedSequence:
    label: str
    path: Path  # absolute
    overrides: dict[str, Any] = field(default_factory=dict, compare=False)


@dataclass(frozen=True)
class PlannedConfig:
    name: str
    config: Any  # before the sequence's overrides


@dataclass(frozen=True)
class BatchPlan:
    source: Path
    sequences: tuple[PlannedSequence, ...]
    configs: tuple[PlannedConfig, ...]

    def tasks(self) -> list[tuple[PlannedSequence, PlannedConfig, Any]]:
        """Every (sequence, configuration, effective configuration), sequence-major."""
        out = []
        for seq in self.sequences:
            for cfg in self.configs:
                where = f"{self.source.name}: sequence {seq.label!r}"
                effective = with_overrides(cfg.config, seq.overrides, where) if seq.overrides else cfg.config
                out.append((seq, cfg, effective))
        return out


def load_plan(path: str | Path, config_cls: type, kind: str) -> BatchPlan:
    """Read and resolve the plan file ``path``; configurations are ``config_cls``, presets of ``kind``."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise DataFormatError(f"cannot read the plan: {exc.strerror}", path) from None
    except tomllib.TOMLDecodeError as exc:
        raise DataFormatError(f"not valid TOML: {exc}", path) from None
    return parse_plan(data, path, config_cls, kind)


def parse_plan(data: Any, path: Path, config_cls: type, kind: str) -> BatchPlan:
    """Resolve the plan ``data`` (as read from ``path``; relative paths are relative to its folder)."""
    if not isinstance(data, dict) or not data.get("sequences"):
        raise DataFormatError("the plan names no sequences ([[sequences]] path = ...)", path)
    try:
        plan = from_mapping(PlanFile, data)
    except DataFormatError as exc:
        raise DataFormatError(str(exc), path) from None
    base = path.resolve().parent
    sequences = _sequences(plan.sequences, base, path)
    configs = _configs(plan, base, path, config_cls, kind)
    return BatchPlan(path.resolve(), sequences, configs)


def _is_glob(text: str) -> bool:
    return any(c in text for c in "*?[")


def _sequences(entries: tuple[SequenceEntry, ...], base: Path, plan_path: Path) -> tuple[PlannedSequence, ...]:
    found: dict[Path, tuple[str | None, dict]] = {}
    for k, entry in enumerate(entries):
        raw = Path(entry.path).expanduser()
        pattern = str(raw if raw.is_absolute() else base / raw) + ("/" if entry.path.endswith("/") else "")
        if _is_glob(entry.path):
            if entry.name is not None:
                raise DataFormatError(f"sequences[{k}]: a glob ({entry.path!r}) names many sequences: drop 'name'",
                                      plan_path)
            matches = sorted(Path(m) for m in glob.glob(pattern, recursive=True))
            if not matches:
                raise DataFormatError(f"sequences[{k}]: {entry.path!r} matches nothing", plan_path)
        else:
            matches = [Path(pattern)]
            if not matches[0].exists():
                raise DataFormatError(f"sequences[{k}]: {entry.path!r}: no such file or folder", plan_path)
        for match in matches:
            resolved = match.resolve()
            if resolved in found and found[resolved][1] != entry.set:
                raise DataFormatError(f"sequences[{k}]: {match} is listed twice with different 'set' overrides",
                                      plan_path)
            found.setdefault(resolved, (entry.name, dict(entry.set)))
    labels = _labels([p for p, (name, _) in found.items() if name is None])
    out, seen = [], set()
    for p, (name, overrides) in found.items():
        label = name if name is not None else labels[p]
        if label in seen:
            raise DataFormatError(f"two sequences are labelled {label!r}: give them distinct names", plan_path)
        seen.add(label)
        out.append(PlannedSequence(label, p, overrides))
    return tuple(out)


def _labels(paths: list[Path]) -> dict[Path, str]:
    """The shortest end of each path that no other path shares (``V101/mav0`` and ``V102/mav0``)."""
    out = {}
    for p in paths:
        for n in range(1, len(p.parts) + 1):
            tail = p.parts[-n:]
            if all(q.parts[-n:] != tail for q in paths if q != p):
                out[p] = "/".join(tail)
                break
    return out


def _configs(plan: PlanFile, base: Path, plan_path: Path, config_cls: type, kind: str) -> tuple[PlannedConfig, ...]:
    grid_keys = list(plan.grid)
    for key, values in plan.grid.items():
        if not values:
            raise DataFormatError(f"grid.{key}: an empty list makes no task", plan_path)
    combos = list(itertools.product(*(plan.grid[k] for k in grid_keys))) or [()]
    out: list[PlannedConfig] = []
    for k, entry in enumerate(plan.configs):
        where = f"configs[{k}]"
        if entry.preset is not None and entry.file is not None:
            raise DataFormatError(f"{where}: give 'preset' or 'file', not both", plan_path)
        if entry.file is not None:
            file = Path(entry.file).expanduser()
            config = load_config(config_cls, file if file.is_absolute() else base / file)
            name = entry.name or file.stem
        elif entry.preset is not None:
            try:
                config = load_preset(config_cls, kind, entry.preset)
            except DataFormatError as exc:
                raise DataFormatError(f"{where}: {exc}", plan_path) from None
            name = entry.name or entry.preset
        else:
            config, name = config_cls(), entry.name or "default"
        config = with_overrides(config, plan.set, f"{plan_path.name}: set") if plan.set else config
        config = with_overrides(config, entry.set, f"{plan_path.name}: {where}.set") if entry.set else config
        for combo in combos:
            values = dict(zip(grid_keys, combo))
            grid_config = with_overrides(config, values, f"{plan_path.name}: grid") if values else config
            label = name + ("[" + ",".join(f"{k}={_short(v)}" for k, v in values.items()) + "]" if values else "")
            out.append(PlannedConfig(label, grid_config))
    names = [c.name for c in out]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise DataFormatError(f"two configurations are named {duplicates[0]!r}: give each a distinct 'name'", plan_path)
    return tuple(out)


def _short(value: Any) -> str:
    value = to_mapping(value)
    return value if isinstance(value, str) else repr(value)
