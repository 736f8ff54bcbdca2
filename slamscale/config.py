"""Strict loading of nested frozen dataclasses from JSON/TOML mappings: unknown keys are an error."""

from __future__ import annotations

import dataclasses
import json
import tomllib
import typing
from pathlib import Path
from typing import Any, TypeVar

from slamscale.errors import DataFormatError

T = TypeVar("T")


def from_mapping(cls: type[T], data: Any, where: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; nested dataclass fields recurse; unknown keys raise."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    if not isinstance(data, dict):
        raise DataFormatError(f"{where or cls.__name__}: expected a table/object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise DataFormatError(
            f"{where or cls.__name__}: unknown key(s) {unknown}; allowed: {sorted(fields)}"
        )
    kwargs = {}
    for name, value in data.items():
        hint = hints.get(name)
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            value = from_mapping(hint, value, f"{where}.{name}" if where else name)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise DataFormatError(f"{where or cls.__name__}: {exc}") from None


def to_mapping(obj: Any) -> dict[str, Any]:
    """Dataclass -> plain dict (tuples become lists) suitable for JSON."""
    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [conv(x) for x in v]
        if hasattr(v, "value") and hasattr(v, "name") and type(v).__module__ != "builtins":
            return v.value  # enums
        return v
    return conv(obj)


def load_config(cls: type[T], path: str | Path) -> T:
    """Load ``cls`` from a ``.json`` or ``.toml`` file, strictly."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataFormatError(f"cannot read config: {exc.strerror}", path) from None
    try:
        data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise DataFormatError(f"not valid {path.suffix[1:] or 'json'}: {exc}", path) from None
    return from_mapping(cls, data, path.name)
