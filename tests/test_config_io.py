"""The strict dataclass config loader and atomic writes."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from slamscale.config import from_mapping, load_config, to_mapping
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
