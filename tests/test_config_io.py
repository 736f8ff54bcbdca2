"""The strict dataclass config loader and atomic writes."""

from __future__ import annotations

import enum
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from slamscale.config import dump_config, from_mapping, load_config, resolve_config, to_mapping, with_overrides
from slamscale.errors import DataFormatError
from slamscale.io_utils import atomic_path, write_json_atomic


@dataclass(frozen=True)
class Inner:
    a: int = 1
    b: tuple[float, ...] = (1.0, 2.0)


@dataclass(frozen=True)
class Outer:
    inner: Inner = field(default_factory=Inner)
    name: str = "x"


def test_round_trip_and_nesting():
    cfg = from_mapping(Outer, {"inner": {"a": 3, "b": [4.0]}, "name": "y"})
    assert cfg == Outer(Inner(3, (4.0,)), "y")
    assert from_mapping(Outer, to_mapping(cfg)) == cfg


def test_unknown_keys_are_rejected_with_their_path():
    with pytest.raises(DataFormatError, match="inner.*unknown key.*'c'"):
        from_mapping(Outer, {"inner": {"c": 1}})
    with pytest.raises(DataFormatError, match="expected a table"):
        from_mapping(Outer, {"inner": 5})


def test_load_toml_and_json(tmp_path):
    (tmp_path / "c.toml").write_text('name = "t"\n[inner]\na = 7\n')
    assert load_config(Outer, tmp_path / "c.toml") == Outer(Inner(7), "t")
    (tmp_path / "c.json").write_text('{"name": "j"}')
    assert load_config(Outer, tmp_path / "c.json").name == "j"
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(DataFormatError, match="bad.json"):
        load_config(Outer, tmp_path / "bad.json")
    with pytest.raises(DataFormatError, match="cannot read"):
        load_config(Outer, tmp_path / "missing.json")


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.json"
    write_json_atomic(target, {"a": 1})
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert target.read_text().strip().startswith("{")  # the old file is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


# --- every type a config can hold ---------------------------------------------------------------------------------

class Mode(enum.Enum):
    FAST = "fast"
    CAREFUL = "careful"


@dataclass(frozen=True)
class Step:
    name: str = "s"
    weight: float = 1.0


@dataclass(frozen=True)
class Rich:
    mode: Mode = Mode.FAST
    maybe: float | None = None
    maybe_step: Step | None = None
    steps: tuple[Step, ...] = (Step("a"), Step("b", 2.0))
    pair: tuple[int, float] = (1, 2.0)
    ranges: tuple[tuple[float, float], ...] = ((0.0, 1.0),)
    modes: tuple[Mode, ...] = ()
    flag: bool = False
    count: int = 3
    kind: Literal["x", "y"] = "x"
    path: Path = Path("a/b")
    table: dict[str, int] = field(default_factory=dict)
    either: int | str = 0


RICH = Rich(Mode.CAREFUL, 0.5, Step("m", 3.0), (Step("c", 4.0),), (7, 8.5), ((1.0, 2.0), (3.0, 4.0)),
            (Mode.FAST, Mode.CAREFUL), True, 9, "y", Path("c/d"), {"k": 1}, "word")


def test_every_type_round_trips_through_json_and_toml():
    data = to_mapping(RICH)
    assert data["mode"] == "careful" and data["modes"] == ["fast", "careful"]
    assert data["steps"] == [{"name": "c", "weight": 4.0}] and data["path"] == "c/d"
    assert from_mapping(Rich, data) == RICH
    assert from_mapping(Rich, json.loads(json.dumps(data))) == RICH
    for fmt in ("json", "toml"):
        assert from_mapping(Rich, (json.loads if fmt == "json" else tomllib.loads)(dump_config(RICH, fmt))) == RICH
    assert from_mapping(Rich, to_mapping(Rich())) == Rich()  # the None-valued optionals too


def test_enums_by_value_with_the_choices_in_the_error():
    assert from_mapping(Rich, {"mode": "careful"}).mode is Mode.CAREFUL
    with pytest.raises(DataFormatError, match=r"mode: 'CAREFUL' is not a Mode; choose one of 'fast', 'careful'"):
        from_mapping(Rich, {"mode": "CAREFUL"})  # by value, not by name
    with pytest.raises(DataFormatError, match=r"modes\[1\]: 'slow' is not a Mode"):
        from_mapping(Rich, {"modes": ["fast", "slow"]})


def test_optionals_and_tuples_of_dataclasses():
    cfg = from_mapping(Rich, {"maybe": None, "maybe_step": {"weight": 2}, "steps": [{"name": "z"}, {}]})
    assert cfg.maybe is None and cfg.maybe_step == Step("s", 2.0)
    assert cfg.steps == (Step("z"), Step()) and isinstance(cfg.steps, tuple)
    assert from_mapping(Rich, {"maybe_step": None}).maybe_step is None
    with pytest.raises(DataFormatError, match=r"steps\[0\]: unknown key\(s\) \['nme'\]"):
        from_mapping(Rich, {"steps": [{"nme": "z"}]})
    with pytest.raises(DataFormatError, match=r"pair: expected an array of 2 values, got 3"):
        from_mapping(Rich, {"pair": [1, 2, 3]})
    with pytest.raises(DataFormatError, match=r"ranges\[0\]\[1\]: expected a number, got string"):
        from_mapping(Rich, {"ranges": [[0.0, "1"]]})
    with pytest.raises(DataFormatError, match="count: a value is required|count: expected an integer"):
        from_mapping(Rich, {"count": None})


@pytest.mark.parametrize("key, value, message", [
    ("count", True, "count: expected an integer, got boolean True"),
    ("count", 2.5, "count: expected an integer, got number 2.5"),
    ("count", "3", "count: expected an integer, got string '3'"),
    ("maybe", False, "maybe: expected a number, got boolean False"),
    ("flag", 1, "flag: expected a boolean, got integer 1"),
    ("kind", "z", "kind: 'z' is not one of 'x', 'y'"),
    ("table", {"k": 1.5}, "table.k: expected an integer"),
    ("either", 1.5, "either: number 1.5 fits none of"),
])
def test_scalars_are_strict(key, value, message):
    with pytest.raises(DataFormatError, match=message.replace("(", r"\(").replace("[", r"\[")):
        from_mapping(Rich, {key: value})


def test_a_float_field_takes_an_int_and_stays_a_float():
    cfg = from_mapping(Rich, {"maybe": 2, "pair": [1, 2]})
    assert cfg.maybe == 2.0 and type(cfg.maybe) is float and type(cfg.pair[1]) is float
    assert from_mapping(Rich, {"either": 5}).either == 5 and from_mapping(Rich, {"either": "w"}).either == "w"


def test_an_unknown_type_hint_is_a_programming_error():
    @dataclass(frozen=True)
    class Odd:
        value: complex = 1j

    with pytest.raises(TypeError, match="unsupported type hint complex"):
        from_mapping(Odd, {"value": 1})


def test_overrides_by_dotted_key():
    cfg = with_overrides(Outer(), {"inner.a": 5, "name": "n"})
    assert cfg == Outer(Inner(5), "n")
    assert with_overrides(Rich(), {"mode": "careful", "maybe_step.name": "q"}).maybe_step == Step("q")
    assert with_overrides(Rich(), {"mode": Mode.CAREFUL}).mode is Mode.CAREFUL
    with pytest.raises(DataFormatError, match=r"flags: inner: unknown key\(s\) \['z'\]"):
        with_overrides(Outer(), {"inner.z": 1}, where="flags")
    with pytest.raises(DataFormatError, match="name is not a table"):
        with_overrides(Outer(), {"name.x": 1})
    with pytest.raises(DataFormatError, match="inner.a: expected an integer"):
        with_overrides(Outer(), {"inner.a": "5"})


def test_resolve_config_file_or_preset(tmp_path):
    (tmp_path / "o.toml").write_text("[inner]\na = 2\n")
    assert resolve_config(Outer, "pipeline", tmp_path / "o.toml") == Outer(Inner(2))
    assert resolve_config(Outer, "pipeline", None) == Outer()
    with pytest.raises(DataFormatError, match=r"no pipeline preset named 'nope' \(presets: .*default"):
        resolve_config(Outer, "pipeline", "nope")
    with pytest.raises(DataFormatError, match="cannot read config"):
        resolve_config(Outer, "pipeline", "missing.toml")


def test_override_tables_merge_like_dotted_keys():
    assert with_overrides(Rich(), {"maybe_step": {"name": "q"}}) == with_overrides(Rich(), {"maybe_step.name": "q"})
    assert with_overrides(Outer(Inner(4)), {"inner": {"b": [9.0]}}) == Outer(Inner(4, (9.0,)))
