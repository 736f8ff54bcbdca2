"""slamscale.batch.runner on a 2-worker Dask cluster: a task that raises, a worker killed mid-task, a re-run that
does no work, --retry-failed, a changed recording, and the results folder's guards."""

from __future__ import annotations

from pathlib import Path

import pytest

from _batch_tasks import ToyConfig, toy_task
from slamscale.batch import load_plan, run_batch
from slamscale.batch.table import read_rows
from slamscale.errors import InvalidInputError


def _plan(tmp_path: Path, names: list[str], marker: Path) -> Path:
    for name in names:
        (tmp_path / "seqs" / name).mkdir(parents=True, exist_ok=True)
        (tmp_path / "seqs" / name / "frames.txt").write_text(name)
    plan = tmp_path / "plan.toml"
    plan.write_text(f'set = {{ fail_while = "{marker}" }}\n[[sequences]]\npath = "seqs/*/"\n')
    return plan


def _by_sequence(out: Path) -> dict[str, dict]:
    return {r["sequence"]: r for r in read_rows(out)}


def test_failures_are_rows_and_reruns_skip_what_is_done(tmp_path, dask_client):
    marker = tmp_path / "fail-now"
    marker.touch()
    plan = load_plan(_plan(tmp_path, ["ok-a", "static-b", "raise-c", "kill-d"], marker), ToyConfig, "toy")
    out = tmp_path / "results"
    started = []
    summary = run_batch(plan, out, toy_task, client=dask_client, on_start=lambda n, s: started.append((n, s)))
    assert started == [(4, 0)]
    assert (summary.ran, summary.ok, summary.never_initialised, summary.failed) == (4, 1, 1, 2)
    rows = _by_sequence(out)
    assert rows["ok-a"]["status"] == "ok" and rows["ok-a"]["scale_error"] == pytest.approx(0.01)
    assert rows["static-b"]["status"] == "never_initialised" and rows["static-b"]["error"] is None
    assert rows["raise-c"]["status"] == "failed" and rows["raise-c"]["error"].startswith("ValueError: boom in raise-c")
    assert rows["kill-d"]["status"] == "failed" and "worker running this task died" in rows["kill-d"]["error"]
    assert (out / rows["ok-a"]["report"] / "summary.json").is_file() and rows["kill-d"]["report"] is None
    assert (out / "results.csv").read_text().count("\n") == 5  # header + 4 rows

    again = run_batch(plan, out, toy_task, client=dask_client)  # nothing changed: no work, failures kept
    assert (again.ran, again.skipped, again.skipped_failed) == (0, 4, 2)
    assert _by_sequence(out) == rows

    marker.unlink()  # the cause of the failures is gone
    retried = run_batch(plan, out, toy_task, client=dask_client, retry_failed=True)
    assert (retried.ran, retried.ok, retried.failed, retried.skipped) == (2, 2, 0, 2)
    rows2 = _by_sequence(out)
    assert len(rows2) == 4 and all(r["status"] != "failed" for r in rows2.values())
    assert rows2["ok-a"] == rows["ok-a"]  # untouched


def test_a_changed_recording_or_config_is_redone_and_replaces_its_row(tmp_path):
    plan_path = _plan(tmp_path, ["ok-a", "ok-b"], tmp_path / "never")
    out = tmp_path / "results"
    run_batch(load_plan(plan_path, ToyConfig, "toy"), out, toy_task)  # serially, in this process
    before = _by_sequence(out)
    (tmp_path / "seqs" / "ok-b" / "frames.txt").write_text("new content")
    (tmp_path / "seqs" / "ok-b" / ".hidden").write_text("not content")
    summary = run_batch(load_plan(plan_path, ToyConfig, "toy"), out, toy_task)
    after = _by_sequence(out)
    assert (summary.ran, summary.skipped) == (1, 1) and len(after) == 2
    assert after["ok-a"] == before["ok-a"] and after["ok-b"]["sequence_hash"] != before["ok-b"]["sequence_hash"]
    plan_path.write_text(plan_path.read_text() + "[[configs]]\nset = { level = 2 }\n")
    summary = run_batch(load_plan(plan_path, ToyConfig, "toy"), out, toy_task)
    assert summary.ran == 2 and len(read_rows(out)) == 2
    assert all(r["scale_error"] == pytest.approx(0.02) for r in read_rows(out))


def test_the_results_folder_is_guarded(tmp_path):
    plan = load_plan(_plan(tmp_path, ["ok-a"], tmp_path / "never"), ToyConfig, "toy")
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(InvalidInputError, match="not a slamscale batch results folder"):
        run_batch(plan, other, toy_task)
    with pytest.raises(InvalidInputError, match="overlap: an output is never an input"):
        run_batch(plan, tmp_path / "seqs" / "ok-a" / "results", toy_task)
    (tmp_path / "file").write_text("x")
    with pytest.raises(InvalidInputError, match="is a file"):
        run_batch(plan, tmp_path / "file", toy_task)
    assert (other / "notes.txt").read_text() == "keep me"
