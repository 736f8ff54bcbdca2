"""The README's "Try it from the docs" commands run, as written, on the example data in docs/examples/data."""

from __future__ import annotations

import json
import re
import shlex
import shutil
from pathlib import Path

import pytest

from slamscale.cli import main

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "docs" / "examples" / "data"


def _commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"<!-- try-from-docs -->\s*```bash\n(.*?)```\s*<!-- /try-from-docs -->", text, re.S)
    assert block, "README.md has no try-from-docs block"
    return [line.strip() for line in block.group(1).splitlines() if line.strip().startswith("slamscale ")]


def test_example_data_is_small_and_generated_here():
    files = [p for p in DATA.rglob("*") if p.is_file()]
    assert sum(p.stat().st_size for p in files) < 2_000_000
    assert (DATA / "generate.py").is_file()
    assert {"session", "sweep_150", "samples.csv", "sweeps.csv"} <= {p.name for p in DATA.iterdir()}


def test_readme_commands_run_on_the_example_data(tmp_path, monkeypatch, capsys):
    commands = _commands()
    assert len(commands) >= 8
    shutil.copytree(DATA, tmp_path / "docs" / "examples" / "data", ignore=shutil.ignore_patterns("generate.py"))
    monkeypatch.chdir(tmp_path)
    for command in commands:
        argv = shlex.split(command)[1:]
        if argv[0] in ("run", "measure"):
            argv.append("--no-progress")
        assert main(argv) == 0, (command, capsys.readouterr().err)
    out = capsys.readouterr().out
    # what the README says about the sweep calibration: 150 mm back within its sigma
    dff = [json.loads(line) for line in out.splitlines() if line.startswith('{"status"')]
    assert dff and dff[0]["status"] == "ok"
    assert abs(dff[0]["distance_mm"] - 150.0) < 3 * dff[0]["sigma_mm"]
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert summary["metric"]


@pytest.mark.parametrize("command", _commands())
def test_readme_commands_have_valid_arguments(command):
    from slamscale.cli import _parser

    _parser().parse_args(shlex.split(command)[1:])
