"""slamscale.outputs: what may be replaced, atomic replacement, leftovers of killed runs, locks, permissions."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import slamscale.outputs as outputs
from slamscale.errors import OutputError
from slamscale.outputs import MARKER_FILE, OutputKind, claim_output, clean_legacy_demo_folders, output_problem


def _write_report(path: Path, generation: int, n_files: int = 3) -> None:
    with claim_output(path, OutputKind.REPORT) as slot, slot.folder() as d:
        for k in range(n_files):
            (d / f"part{k}.txt").write_text(f"{generation}\n" * 100)
        (d / "summary.json").write_text(json.dumps({"sequence": "s", "frames": generation, "metric": False}))


def _generation(path: Path) -> int:
    """The generation of the complete report at ``path`` (fails on a partial or mixed one); no writer may be
    running (a reader concurrent with a replacement finds a complete report at each lookup of the path, but two
    lookups may find two different ones)."""
    marker = json.loads((path / MARKER_FILE).read_text())
    names = sorted(p.name for p in path.iterdir())
    assert names == sorted(marker["files"] + [MARKER_FILE]), names
    gen = _summary_generation(path)
    for name in marker["files"]:
        if name.startswith("part"):
            assert (path / name).read_text() == f"{gen}\n" * 100
    return gen


def _summary_generation(path: Path) -> int:
    """One lookup: safe while a writer replaces the report."""
    return json.loads((path / "summary.json").read_text())["frames"]


def test_a_new_report_is_marked_and_gets_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        _write_report(tmp_path / "deep" / "R", 1)
    finally:
        os.umask(old)
    out = tmp_path / "deep" / "R"
    assert _generation(out) == 1
    assert out.stat().st_mode & 0o777 == 0o750 and (tmp_path / "deep").stat().st_mode & 0o777 == 0o750
    assert all(p.stat().st_mode & 0o777 == 0o640 for p in out.iterdir())
    assert sorted(p.name for p in (tmp_path / "deep").iterdir()) == ["R"]  # no lock, no staging left


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2-exchange", "two-rename-fallback"])
def test_a_report_is_replaced_whole(tmp_path, monkeypatch, exchange):
    if not exchange:
        monkeypatch.setattr(outputs, "exchange_paths", lambda a, b: False)
    out = tmp_path / "R"
    _write_report(out, 1, n_files=5)
    _write_report(out, 2, n_files=2)
    assert _generation(out) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["R"]


def test_what_may_not_be_replaced(tmp_path):
    (tmp_path / "user").mkdir()
    (tmp_path / "user" / "a.txt").write_text("mine")
    assert "not a slamscale report" in output_problem(tmp_path / "user", OutputKind.REPORT)
    _write_report(tmp_path / "R", 1)
    (tmp_path / "R" / "my notes.txt").write_text("added by the user")
    assert "files slamscale did not write (my notes.txt)" in output_problem(tmp_path / "R", OutputKind.REPORT)
    _write_report(tmp_path / "R2", 1)
    assert "is a slamscale report folder" in output_problem(tmp_path / "R2", OutputKind.STUDY)
    assert "is a folder" in output_problem(tmp_path / "R2", OutputKind.CALIBRATION)
    (tmp_path / "empty").mkdir()
    assert output_problem(tmp_path / "empty", OutputKind.REPORT) is None  # holds nothing to lose
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "summary.json").write_text(json.dumps({"sequence": "x", "frames": 3, "metric": True}))
    (legacy / "map.ply").write_text("ply\n")
    assert output_problem(legacy, OutputKind.REPORT) is None  # a report of a version before the marker
    (tmp_path / "e.json").write_text(json.dumps({"gt_path": "a", "est_path": "b", "n_matched": 3, "ate_m": {}}))
    assert output_problem(tmp_path / "e.json", OutputKind.EVALUATION) is None
    assert "not a slamscale measurement JSON" in output_problem(tmp_path / "e.json", OutputKind.MEASUREMENTS)
    os.symlink(tmp_path / "nowhere", tmp_path / "dangling")
    assert "broken symbolic link" in output_problem(tmp_path / "dangling", OutputKind.REPORT)


def test_a_symlinked_report_is_replaced_behind_the_link(tmp_path):
    _write_report(tmp_path / "real", 1)
    os.symlink("real", tmp_path / "link")
    _write_report(tmp_path / "link", 2)
    assert (tmp_path / "link").is_symlink() and _generation(tmp_path / "real") == 2


def test_json_outputs_carry_their_kind_and_only_replace_their_kind(tmp_path):
    path = tmp_path / "m.json"
    with claim_output(path, OutputKind.MEASUREMENTS) as slot:
        slot.write_json({"measurements": []})
    assert json.loads(path.read_text()) == {"slamscale_output": "measurements", "measurements": []}
    with pytest.raises(OutputError, match="not a slamscale evaluation JSON"):
        claim_output(path, OutputKind.EVALUATION)


def test_folders_made_for_an_output_that_never_came_are_removed(tmp_path):
    with claim_output(tmp_path / "a" / "b" / "R", OutputKind.REPORT):
        assert (tmp_path / "a" / "b").is_dir()
    assert list(tmp_path.iterdir()) == []


def test_leftovers_are_removed_and_a_lost_report_is_restored(tmp_path):
    # the two-rename fallback was killed between its renames: R is missing, the complete old report beside it
    _write_report(tmp_path / "R", 7)
    os.rename(tmp_path / "R", tmp_path / ".R.slamscale-old-12345678")
    (tmp_path / ".R.slamscale-new-abcdef01").mkdir()  # the half-written new one
    (tmp_path / ".R.slamscale-work-abcdef02").mkdir()
    (tmp_path / ".R.slamscale-lock").write_text("")
    with claim_output(tmp_path / "R", OutputKind.REPORT):
        assert _generation(tmp_path / "R") == 7
    assert sorted(p.name for p in tmp_path.iterdir()) == ["R"]


def test_leftovers_of_older_versions_are_recognised_by_their_content(tmp_path):
    legacy_old = tmp_path / ".R.old.ab12cd34"  # old write_report, killed between its two renames
    legacy_old.mkdir()
    (legacy_old / "summary.json").write_text(json.dumps({"sequence": "x", "frames": 1, "metric": False}))
    (tmp_path / ".R.zz9yy8xx").mkdir()  # old write_report's staging folder
    (tmp_path / ".R.zz9yy8xx" / "map.ply").write_text("ply\n")
    user = tmp_path / ".R.settings"  # same shape of name, but the user's: kept
    user.mkdir()
    (user / "colours.txt").write_text("blue\n")
    with claim_output(tmp_path / "R", OutputKind.REPORT):
        assert json.loads((tmp_path / "R" / "summary.json").read_text())["sequence"] == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".R.settings", "R"]
    partial = tmp_path / ".S.q1w2e3r4.partial"  # old SessionWriter
    (partial / "images").mkdir(parents=True)
    (tmp_path / ".c.json.a1b2c3d4.tmp.json").write_text("{")  # old atomic_path
    with claim_output(tmp_path / "S", OutputKind.SESSION), claim_output(tmp_path / "c.json", OutputKind.CALIBRATION):
        pass
    assert sorted(p.name for p in tmp_path.iterdir()) == [".R.settings", "R"]


def test_a_second_command_on_the_same_path_is_refused_until_the_first_ends(tmp_path):
    code = ("import sys, time; from slamscale.outputs import claim_output, OutputKind; "
            f"s = claim_output({str(tmp_path / 'R')!r}, OutputKind.REPORT); s.begin_folder(); "
            "print('ready', flush=True); time.sleep(60)")
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "ready"
        with pytest.raises(OutputError, match="another slamscale command is writing it right now"):
            claim_output(tmp_path / "R", OutputKind.REPORT)
    finally:
        holder.kill()
        holder.wait()
    _write_report(tmp_path / "R", 1)  # the dead holder's lock and staging folder are gone
    assert sorted(p.name for p in tmp_path.iterdir()) == ["R"]


def test_old_demo_work_folders_are_removed_only_when_old_and_ours(tmp_path):
    old = tmp_path / "slamscale-demo-aaaa1111"
    (old / "session" / "images").mkdir(parents=True)
    fresh = tmp_path / "slamscale-demo-bbbb2222"
    (fresh / ".session.abcdefgh.partial" / "images").mkdir(parents=True)
    foreign = tmp_path / "slamscale-demo-cccc3333"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("not a demo's")
    past = time.time() - 7200
    for p in (old, old / "session", old / "session" / "images", foreign):
        os.utime(p, (past, past))
    assert clean_legacy_demo_folders(tmp_path) == 1
    assert not old.exists() and fresh.exists() and foreign.exists()


_WRITER = """
import json, sys
from pathlib import Path
from slamscale.outputs import OutputKind, claim_output
out, base = Path(sys.argv[1]), int(sys.argv[2])
for g in range(base + 1, base + 10**6):
    with claim_output(out, OutputKind.REPORT) as slot, slot.folder() as d:
        for k in range(4):
            (d / f"part{k}.txt").write_text(f"{g}\\n" * 100)
        (d / "summary.json").write_text(json.dumps({"sequence": "s", "frames": g, "metric": False}))
"""


def test_sigkill_at_any_instant_leaves_a_complete_report(tmp_path):
    """A writer replaces a report as fast as it can and is killed at random instants: the path always holds a
    complete report, and the next writer cleans up whatever the killed one left."""
    out = tmp_path / "R"
    _write_report(out, 0)
    rng = np.random.default_rng(7)
    generations = []
    for base in (10**6, 2 * 10**6, 3 * 10**6, 4 * 10**6):
        writer = subprocess.Popen([sys.executable, "-c", _WRITER, str(out), str(base)])
        while _summary_generation(out) < base:  # wait for its first replacement
            time.sleep(0.005)
        time.sleep(rng.uniform(0.0, 0.2))  # then a replacement every few ms: kill it somewhere among them
        writer.send_signal(signal.SIGKILL)
        writer.wait()
        generations.append(_generation(out))
    assert all(base < g < base + 10**6 for base, g in zip((10**6, 2 * 10**6, 3 * 10**6, 4 * 10**6), generations))
    _write_report(out, 7)
    assert _generation(out) == 7 and sorted(p.name for p in tmp_path.iterdir()) == ["R"]


_CRASH = """
import os, signal, sys
import slamscale.outputs as o
from pathlib import Path
die = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)
exchange, rename = o.exchange_paths, os.rename
point = sys.argv[2]
if point == "before-swap":
    o.exchange_paths = die
elif point == "after-swap":
    o.exchange_paths = lambda a, b: (exchange(a, b), die())
else:  # the two-rename fallback, killed between its renames
    o.exchange_paths = lambda a, b: False
    os.rename = lambda a, b: (rename(a, b), die()) if Path(a).name == "R" else rename(a, b)
with o.claim_output(Path(sys.argv[1]), o.OutputKind.REPORT) as slot, slot.folder() as d:
    (d / "summary.json").write_text('{"sequence": "s", "frames": 2, "metric": false}')
"""


@pytest.mark.parametrize("point, at_path", [("before-swap", 1), ("after-swap", 2), ("between-renames", None)])
def test_sigkill_at_each_step_of_a_replacement(tmp_path, point, at_path):
    """The instants a random kill rarely hits, hit on purpose: the path holds the old report until the swap and the
    new one after it; only the fallback (no renameat2) has an instant without it, and the next writer restores it."""
    out = tmp_path / "R"
    _write_report(out, 1)
    assert subprocess.run([sys.executable, "-c", _CRASH, str(out), point]).returncode == -signal.SIGKILL
    if at_path is None:
        assert not out.exists() and len(list(tmp_path.glob(".R.slamscale-old-*"))) == 1
        with claim_output(out, OutputKind.REPORT):
            assert _generation(out) == 1  # restored before anything else happens
    else:
        assert _generation(out) == at_path
    _write_report(out, 3)
    assert _generation(out) == 3 and sorted(p.name for p in tmp_path.iterdir()) == ["R"]


def test_sigkill_during_slamscale_run_leaves_the_old_or_the_new_report(tmp_path, tiny_session):
    """`slamscale run` on a tiny session, killed while it writes its report: the output is always a complete
    report (the old one or the new one), and the next run leaves nothing else behind."""
    out = tmp_path / "R"
    _write_report(out, 0)  # the old report
    cmd = [sys.executable, "-c", "import sys; from slamscale.cli import main; sys.exit(main(sys.argv[1:]))",
           "run", str(tiny_session), "--out", str(out), "--no-progress"]
    rng = np.random.default_rng(3)
    for _ in range(2):
        run = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        while run.poll() is None and not any(p.name.startswith(".R.slamscale-new-") for p in tmp_path.iterdir()):
            time.sleep(0.002)  # tracking; the report's staging folder appears when writing starts
        time.sleep(rng.uniform(0.0, 0.3))  # writing files, plotting, swapping, removing the old one
        run.send_signal(signal.SIGKILL)
        run.wait()
        marker = json.loads((out / MARKER_FILE).read_text())
        assert sorted(p.name for p in out.iterdir()) == sorted(marker["files"] + [MARKER_FILE])
        assert json.loads((out / "summary.json").read_text())["frames"] in (0, 31)  # old, or the run's 31 frames
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    marker = json.loads((out / MARKER_FILE).read_text())
    assert sorted(p.name for p in out.iterdir()) == sorted(marker["files"] + [MARKER_FILE])
    assert json.loads((out / "summary.json").read_text())["frames"] == 31
    assert sorted(p.name for p in tmp_path.iterdir()) == ["R"]
