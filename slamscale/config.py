"""Configuration: nested frozen dataclasses loaded strictly from JSON/TOML, driven only by their type hints.

``from_mapping(cls, data)`` builds ``cls`` from plain data (what ``json.load``/``tomllib.load`` give) and
``to_mapping(config)`` turns a config back into plain data; the two round-trip every type a config can hold:
nested dataclasses, enums (written by value), optionals (``X | None``), unions, tuples (``tuple[X, ...]`` and fixed
``tuple[X, Y]``, including tuples of dataclasses), lists, ``dict[str, X]``, ``Literal``, ``Path`` and the scalars.
Scalars are strict: a bool is not a number, an int field refuses 2.5, a float field takes an int (``sigma = 1``).
Unknown keys are an error naming their path and the allowed keys. A type hint the loader does not know is a
programming error (``TypeError``), never a silent pass-through.

Named presets are files shipped in the package, ``slamscale/presets/<kind>/<name>.toml`` (hloc-style: a preset is
a named, versioned configuration, not code): ``load_preset(cls, kind, name)``, ``preset_names(kind)``, and
``resolve_config(cls, kind, spec)`` for a command-line ``--config FILE|PRESET``. ``with_overrides`` applies
dotted-key overrides (``{"dff.method": "af-lock"}``) through the same strict loader.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

from slamscale.errors import DataFormatError

T = TypeVar("T")

__all__ = ["PRESET_DIR", "dump_config", "from_mapping", "load_config", "load_preset", "preset_names", "preset_path",
           "resolve_config", "to_mapping", "with_overrides"]

PRESET_DIR = Path(__file__).resolve().parent / "presets"
CONFIG_SUFFIXES = (".toml", ".json")


# --- plain data -> typed config ----------------------------------------------------------------------------------
def from_mapping(cls: type[T], data: Any, where: str = "") -> T:
    """Build dataclass ``cls`` from ``data`` (a mapping); every field is converted by its type hint; unknown keys
    and wrong values raise DataFormatError naming their dotted key path (below ``where``, if given)."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"{cls!r} is not a dataclass")
    return _convert(cls, data, where)


def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except NameError as exc:  # a hint names something the module does not import at run time
        raise TypeError(f"cannot resolve the type hints of {cls.__qualname__}: {exc}") from None


def _dataclass(cls: type, data: Any, where: str) -> Any:
    at = where or cls.__name__
    if not isinstance(data, Mapping):
        raise DataFormatError(f"{at}: expected a table/object, got {_describe(data)}")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise DataFormatError(f"{at}: unknown key(s) {unknown}; allowed: {sorted(fields)}")
    kwargs = {name: _convert(hints[name], value, _key(where, name)) for name, value in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:  # __post_init__ checks, missing required fields
        raise DataFormatError(f"{at}: {exc}") from None


def _key(where: str, name: str) -> str:
    return f"{where}.{name}" if where else str(name)


def _convert(hint: Any, value: Any, where: str) -> Any:
    """``value`` as type ``hint``, or DataFormatError naming ``where``."""
    if hint is Any:
        return value
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return _union(args, value, where)
    if origin is typing.Literal:
        if any(type(value) is type(a) and value == a for a in args):  # strict: True is not 1
            return value
        raise DataFormatError(f"{where}: {value!r} is not one of {', '.join(repr(a) for a in args)}")
    if origin in (tuple, list):
        return _sequence(origin, args, value, where)
    if origin is dict:
        key_t, value_t = args or (str, Any)
        if not isinstance(value, Mapping):
            raise DataFormatError(f"{where}: expected a table/object, got {_describe(value)}")
        return {_convert(key_t, k, f"{where}[{k!r}]"): _convert(value_t, v, _key(where, k)) for k, v in value.items()}
    if isinstance(hint, type):
        if dataclasses.is_dataclass(hint):
            return value if isinstance(value, hint) else _dataclass(hint, value, where)
        if issubclass(hint, enum.Enum):
            return _enum(hint, value, where)
        return _scalar(hint, value, where)
    raise TypeError(f"{where}: unsupported type hint {hint!r} in a config dataclass")


def _union(args: tuple, value: Any, where: str) -> Any:
    if value is None:
        if type(None) in args:
            return None
        raise DataFormatError(f"{where}: a value is required (got null)")
    options = [a for a in args if a is not type(None)]
    if len(options) == 1:
        return _convert(options[0], value, where)
    errors = []
    for option in options:  # the first alternative that takes the value (ints before floats if declared so)
        try:
            return _convert(option, value, where)
        except DataFormatError as exc:
            errors.append(str(exc).removeprefix(f"{where}: "))
    raise DataFormatError(f"{where}: {_describe(value)} fits none of {_hint_name(args)} ({'; '.join(errors)})")


def _sequence(origin: type, args: tuple, value: Any, where: str) -> Any:
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, (list, tuple)):
        raise DataFormatError(f"{where}: expected an array, got {_describe(value)}")
    if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
        if len(value) != len(args):
            raise DataFormatError(f"{where}: expected an array of {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    item = args[0] if args else Any
    items = [_convert(item, v, f"{where}[{i}]") for i, v in enumerate(value)]
    return tuple(items) if origin is tuple else items


def _enum(cls: type[enum.Enum], value: Any, where: str) -> enum.Enum:
    if isinstance(value, cls):
        return value
    for member in cls:
        if type(member.value) is type(value) and member.value == value:
            return member
    choices = ", ".join(repr(m.value) for m in cls)
    raise DataFormatError(f"{where}: {value!r} is not a {cls.__name__}; choose one of {choices}")


def _scalar(cls: type, value: Any, where: str) -> Any:
    if cls is bool:
        ok = isinstance(value, bool)
    elif cls is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif cls is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif cls is str:
        ok = isinstance(value, str)
    elif issubclass(cls, Path):
        ok = isinstance(value, (str, Path))
        value = cls(value) if ok else value
    else:
        raise TypeError(f"{where}: unsupported type hint {cls.__name__} in a config dataclass")
    if not ok:
        raise DataFormatError(f"{where}: expected {_hint_name((cls,))}, got {_describe(value)}")
    return value


def _hint_name(args: tuple) -> str:
    names = {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}
    return " or ".join(names.get(a, getattr(a, "__name__", repr(a))) for a in args)


def _describe(value: Any) -> str:
    kind = {bool: "boolean", int: "integer", float: "number", str: "string", list: "array", tuple: "array",
            dict: "table", type(None): "null"}.get(type(value), type(value).__name__)
    return f"{kind} {value!r}" if isinstance(value, (bool, int, float, str)) else kind


# --- typed config -> plain data ----------------------------------------------------------------------------------
def to_mapping(obj: Any) -> Any:
    """A config (or any value it holds) as plain data: dataclass -> dict, enum -> its value, tuple -> list,
    Path -> str. ``from_mapping(type(c), to_mapping(c)) == c`` for every config ``c``."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, enum.Enum):
        return to_mapping(obj.value)
    if isinstance(obj, (tuple, list)):
        return [to_mapping(x) for x in obj]
    if isinstance(obj, Mapping):
        return {k: to_mapping(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dump_config(config: Any, fmt: str = "toml") -> str:
    """The config as TOML (None-valued fields are left out: TOML has no null, and a missing key is its default)
    or JSON text that ``load_config`` reads back to the same config."""
    data = to_mapping(config)
    if fmt == "json":
        return json.dumps(data, indent=2) + "\n"
    if fmt != "toml":
        raise ValueError(f"unknown format {fmt!r}; use 'toml' or 'json'")
    import tomli_w

    text = tomli_w.dumps(_drop_none(data))
    if from_mapping(type(config), tomllib.loads(text)) != config:
        raise DataFormatError("this configuration holds a null where the default is not null, which TOML cannot "
                              "write; use JSON")
    return text


def _drop_none(data: Any) -> Any:
    if isinstance(data, dict):
        return {k: _drop_none(v) for k, v in data.items() if v is not None}
    if isinstance(data, list):
        return [_drop_none(v) for v in data]
    return data


# --- files, presets, overrides -----------------------------------------------------------------------------------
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
    try:
        return from_mapping(cls, data)
    except DataFormatError as exc:
        raise DataFormatError(str(exc), path) from None


def preset_names(kind: str) -> tuple[str, ...]:
    """The presets shipped for configurations of ``kind`` (a folder under slamscale/presets)."""
    folder = PRESET_DIR / kind
    return tuple(sorted(p.stem for p in folder.iterdir() if p.suffix in CONFIG_SUFFIXES)) if folder.is_dir() else ()


def preset_path(kind: str, name: str) -> Path:
    for suffix in CONFIG_SUFFIXES:
        path = PRESET_DIR / kind / f"{name}{suffix}"
        if path.is_file():
            return path
    names = ", ".join(preset_names(kind)) or "none"
    raise DataFormatError(f"no {kind} preset named {name!r} (presets: {names}; or give a .toml/.json file)")


def load_preset(cls: type[T], kind: str, name: str) -> T:
    return load_config(cls, preset_path(kind, name))


def resolve_config(cls: type[T], kind: str, spec: str | Path | None) -> T:
    """``--config FILE|PRESET``: a path ending in .toml/.json (or naming an existing file) is loaded, anything else
    is a preset name of ``kind``; None gives the defaults."""
    if spec is None:
        return cls()
    path = Path(spec)
    if path.suffix in CONFIG_SUFFIXES or path.is_file():
        return load_config(cls, path)
    return load_preset(cls, kind, str(spec))


def with_overrides(config: T, overrides: Mapping[str, Any], where: str = "") -> T:
    """A copy of ``config`` with overrides applied through the strict loader: keys are dotted paths
    (``{"dff.method": "af-lock", "max_frames": 40}``), a table merges into the table it names
    (``{"dff": {"method": "af-lock"}}`` is the same), values are written as in a config file (enums by value)."""
    data = to_mapping(config)
    try:
        _merge(data, overrides, "")
        return from_mapping(type(config), data)
    except DataFormatError as exc:
        raise DataFormatError(f"{where}: {exc}" if where else str(exc)) from None


def _merge(data: dict, overrides: Mapping[str, Any], prefix: str) -> None:
    for dotted, value in overrides.items():
        *parents, leaf = str(dotted).split(".")
        node = data
        for depth, key in enumerate(parents):
            if node.get(key) is None:  # a missing or null (optional) table: start from its defaults
                node[key] = {}
            node = node[key]
            if not isinstance(node, dict):
                raise DataFormatError(f"{prefix}{'.'.join(parents[:depth + 1])} is not a table, cannot set "
                                      f"{prefix}{dotted}")
        if isinstance(value, Mapping) and isinstance(node.get(leaf), dict):
            _merge(node[leaf], value, f"{prefix}{dotted}.")
        elif isinstance(value, Mapping) and node.get(leaf) is None:
            node[leaf] = {}
            _merge(node[leaf], value, f"{prefix}{dotted}.")
        else:
            node[leaf] = to_mapping(value)
