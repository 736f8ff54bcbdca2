"""``slamscale batch`` end to end on a local 2-worker Dask cluster (the session's, through --scheduler): real TUM
frames, the static EuRoC excerpt (never initialised, not a failure), two short simulated sessions; a re-run on a
LocalCluster of its own does no work; batch-report summarises."""

from __future__ import annotations

import json

import pytest

from conftest import shared_path
from slamscale.batch.table import PARQUET_NAME, read_rows
from slamscale.cli import main
from slamscale.session_sim import FocusCalibration, SessionSimConfig, simulate_session

# The KITTI odometry excerpts (shared/data/kitti_odometry_2x51/a and /b) join this plan once the KITTI reader lands
# in slamscale.sequences.open_sequence: add them here as (label, path, overrides) entries.
KITTI_EXCERPTS: list[tuple[str, str, dict]] = []


@pytest.fixture(scope="module")
def sim_sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    config = SessionSimConfig(focus_calibration=FocusCalibration.PUBLISHED)  # the realistic actuator, no per-unit calibration run
    for seed in (2, 3):
        simulate_session(root / f"sim{seed}", trajectory="orbit", duration_s=1.5, seed=seed, config=config)
    return [root / "sim2", root / "sim3"]


def _toml_entry(label: str, path, overrides: dict) -> str:
    sets = ", ".join(f'"{k}" = {str(v).lower() if isinstance(v, bool) else v}' for k, v in overrides.items())
    return f'[[sequences]]\npath = "{path}"\nname = "{label}"\n' + (f"set = {{ {sets} }}\n" if sets else "")


def test_batch_on_real_and_simulated_sequences(tmp_path, sim_sessions, dask_client, capsys):
    entries = [("tum_fr1_xyz", shared_path("tum_fr1_xyz_37"), {"synthetic_focus.enabled": True}),
               ("euroc_static", shared_path("euroc_v101_static_95"), {"max_frames": 30}),
               ("sim1", sim_sessions[0], {}), ("sim2", sim_sessions[1], {}), *KITTI_EXCERPTS]
    plan = tmp_path / "plan.toml"
    plan.write_text("".join(_toml_entry(*e) for e in entries) + '[[configs]]\npreset = "default"\n')
    out = tmp_path / "results"

    address = dask_client.scheduler.address
    assert main(["batch", str(plan), "--out", str(out), "--scheduler", address, "--no-progress"]) == 0
    printed = capsys.readouterr()
    assert f"{len(entries)} task(s): {len(entries)} ran" in printed.out and "0 failed" in printed.out
    assert f"Dask scheduler {address}: 2 worker(s); dashboard: " in printed.err
    rows = {r["sequence"]: r for r in read_rows(out)}
    assert sorted(rows) == sorted(e[0] for e in entries)
    euroc = rows["euroc_static"]
    assert (euroc["status"], euroc["error"], euroc["metric"]) == ("never_initialised", None, False)
    assert euroc["initialised_at_frame"] is None and euroc["frames"] == 30
    for name in ("tum_fr1_xyz", "sim1", "sim2"):
        row = rows[name]
        assert (row["status"], row["metric"], row["error"]) == ("ok", True, None), row
        summary = json.loads((out / row["report"] / "summary.json").read_text())  # the row is the report's
        assert summary["sequence"] == name and row["frames"] == summary["frames"]
        assert row["scale_error"] == summary["evaluation"]["scale_error"]
        assert row["ate_se3_mm"] == summary["evaluation"]["ate_se3_mm"] and row["distance_m"] > 0
        assert row["run_time_s"] > 0 and row["worker"].startswith("tcp://")
    assert rows["tum_fr1_xyz"]["dff_used"] == 1 and rows["tum_fr1_xyz"]["frames"] == 37

    stamp = (out / PARQUET_NAME).stat().st_mtime_ns
    assert main(["batch", str(plan), "--out", str(out), "--workers", "2"]) == 0  # a re-run does no work
    printed = capsys.readouterr()
    assert f"0 ran (0 ok, 0 never initialised, 0 failed), {len(entries)} done earlier" in printed.out
    assert "Dask local cluster: 2 worker(s)" in printed.err
    assert (out / PARQUET_NAME).stat().st_mtime_ns == stamp

    assert main(["batch-report", str(out)]) == 0
    report = capsys.readouterr().out
    assert report.splitlines()[1].split()[:6] == ["default", str(len(entries)), str(len(entries) - 1), "1", "0", "3"]
    assert (out / "summary" / "scale_error_per_sequence.png").is_file()


def test_batch_errors_are_one_line(tmp_path, capsys):
    plan = tmp_path / "plan.toml"
    plan.write_text('[[sequences]]\npath = "nowhere"\n')
    assert main(["batch", str(plan), "--out", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "sequences[0]: 'nowhere': no such file or folder" in err
    assert not (tmp_path / "r").exists()  # nothing was started
    assert main(["batch", str(plan), "--out", str(tmp_path / "r"), "--memory-limit", "lots"]) == 1
    assert "--memory-limit must be a size" in capsys.readouterr().err
    assert main(["batch-report", str(tmp_path)]) == 1
    assert "not a slamscale batch results folder" in capsys.readouterr().err
