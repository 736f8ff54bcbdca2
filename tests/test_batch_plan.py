"""slamscale.batch.plan: the plan file is read strictly and resolved before any task runs."""

from __future__ import annotations

import pytest

from _batch_tasks import ToyConfig
from slamscale.batch import load_plan
from slamscale.batch.plan import parse_plan
from slamscale.errors import DataFormatError


@pytest.fixture
def tree(tmp_path):
    for rel in ("rec/V101/mav0", "rec/V102/mav0", "rec/tum_a", "one"):
        (tmp_path / rel).mkdir(parents=True)
    (tmp_path / "rec" / "README.md").write_text("not a sequence")
    (tmp_path / "mine.toml").write_text("level = 5\n")
    return tmp_path


def _plan(tree, text: str):
    (tree / "plan.toml").write_text(text)
    return load_plan(tree / "plan.toml", ToyConfig, "toy")


def test_globs_labels_and_the_task_grid(tree):
    plan = _plan(tree, """
set = { level = 2 }
[[sequences]]
path = "rec/*/mav0"
[[sequences]]
path = "rec/*/"
[[sequences]]
path = "one"
name = "first"
set = { fail_while = "x" }
[[configs]]
[[configs]]
file = "mine.toml"
set = { fail_while = "y" }
[grid]
level = [7, 8]
""")
    labels = [s.label for s in plan.sequences]
    assert labels == ["V101/mav0", "V102/mav0", "V101", "V102", "tum_a", "first"]  # README.md is no folder
    assert [c.name for c in plan.configs] == ["default[level=7]", "default[level=8]", "mine[level=7]",
                                              "mine[level=8]"]
    assert plan.configs[0].config == ToyConfig(level=7) and plan.configs[3].config == ToyConfig("y", 8)
    tasks = plan.tasks()
    assert len(tasks) == 6 * 4
    seq, cfg, effective = tasks[-1]
    assert (seq.label, cfg.name, effective) == ("first", "mine[level=8]", ToyConfig("x", 8))  # sequence set last


def test_later_layers_override_earlier_ones(tree):
    plan = _plan(tree, '[[sequences]]\npath = "one"\n[[configs]]\nfile = "mine.toml"\n')
    assert plan.configs[0].config.level == 5 and plan.configs[0].name == "mine"
    plan = _plan(tree, 'set = { level = 1 }\n[[sequences]]\npath = "one"\n[[configs]]\nfile = "mine.toml"\n')
    assert plan.configs[0].config.level == 1


@pytest.mark.parametrize("text, message", [
    ("", "names no sequences"),
    ('[[sequences]]\npth = "one"\n', r"sequences\[0\]: unknown key\(s\) \['pth'\]"),
    ('[[sequences]]\npath = "nope/*"\n', r"'nope/\*' matches nothing"),
    ('[[sequences]]\npath = "missing"\n', "'missing': no such file or folder"),
    ('[[sequences]]\npath = "rec/*/"\nname = "x"\n', "a glob .* names many sequences"),
    ('[[sequences]]\npath = "one"\n[[configs]]\nset = { levl = 3 }\n', r"configs\[0\].set: ToyConfig: unknown key\(s\) \[.levl.\]"),
    ('[[sequences]]\npath = "one"\n[[configs]]\nset = { level = 2.5 }\n', "level: expected an integer"),
    ('[[sequences]]\npath = "one"\n[[configs]]\npreset = "fast"\n', "no toy preset named 'fast'"),
    ('[[sequences]]\npath = "one"\n[[configs]]\npreset = "a"\nfile = "b.toml"\n', "'preset' or 'file', not both"),
    ('[[sequences]]\npath = "one"\n[[configs]]\n[[configs]]\n', "two configurations are named 'default'"),
    ('[[sequences]]\npath = "one"\nname = "a"\n[[sequences]]\npath = "rec/tum_a"\nname = "a"\n',
     "two sequences are labelled 'a'"),
    ('[[sequences]]\npath = "one"\n[grid]\nlevel = []\n', "grid.level: an empty list"),
    ('[[sequences]]\npath = "one"\n[grid]\nlevel = [1, "2"]\n', "level: expected an integer"),
    ("[[sequences]\n", "not valid TOML"),
])
def test_bad_plans_are_refused_with_a_reason(tree, text, message):
    with pytest.raises(DataFormatError, match=message):
        _plan(tree, text)


def test_the_same_path_twice_runs_once_but_not_with_different_overrides(tree):
    plan = _plan(tree, '[[sequences]]\npath = "one"\n[[sequences]]\npath = "./one/"\n')
    assert len(plan.sequences) == 1
    with pytest.raises(DataFormatError, match="listed twice with different 'set'"):
        _plan(tree, '[[sequences]]\npath = "one"\n[[sequences]]\npath = "one"\nset = { level = 3 }\n')


def test_plan_paths_are_relative_to_the_plan_file(tree):
    plan = parse_plan({"sequences": [{"path": "one"}]}, tree / "sub" / ".." / "plan.toml", ToyConfig, "toy")
    assert plan.sequences[0].path == (tree / "one").resolve()


def test_the_documented_example_plan_is_valid():
    from pathlib import Path

    from conftest import shared_path
    from slamscale.cli.config_commands import config_class

    shared_path("tum_fr1_xyz_37")
    shared_path("euroc_v101_static_95")
    example = Path(__file__).resolve().parent.parent / "docs" / "examples" / "batch_plan.toml"
    plan = load_plan(example, config_class("pipeline"), "pipeline")
    assert [s.label for s in plan.sequences] == ["tum_fr1_xyz", "euroc_static"]
    assert [c.name for c in plan.configs] == [
        "default[mapping.backend=incremental]", "default[mapping.backend=batch]",
        "sweep-precision[mapping.backend=incremental]", "sweep-precision[mapping.backend=batch]"]
    assert len(plan.tasks()) == 8 and plan.tasks()[0][2].synthetic_focus.enabled
