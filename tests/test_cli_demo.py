"""`slamscale demo`, `slamscale simulate` + `slamscale run` end to end, in-process, on short simulated sessions."""

from __future__ import annotations

import json

import pytest

from slamscale.cli import main


def test_demo_writes_a_metric_report(tmp_path, capsys):
    out = tmp_path / "report"
    code = main(["demo", "--out", str(out), "--duration-s", "3", "--no-progress"])
    stdout = capsys.readouterr().out
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    for name in ("trajectory.txt", "keyframes.txt", "map.ply", "trajectory.png", "focus_curve.png", "scale.png"):
        assert (out / name).is_file(), name
    assert summary["metric"] is True, summary["scale_source"]
    assert summary["dff_observations_used"] >= 1
    ev = summary["evaluation"]
    # a loose correctness tier: the simulated phone uses its published (first-order) calibration
    assert abs(ev["scale_error"]) < 0.15
    assert ev["ate_se3_mm"] < 20.0
    assert "metric scale error" in stdout and "ATE" in stdout and "demo finished" in stdout
    assert not (out / "session").exists()


def test_simulate_then_run_batch(tmp_path, capsys):
    session = tmp_path / "session"
    assert main(["simulate", "--out", str(session), "--duration-s", "2.5", "--trajectory", "orbit", "--seed", "1",
                 "--no-progress"]) == 0
    assert (session / "session.json").is_file() and (session / "frames.csv").is_file()
    out = tmp_path / "report"
    assert main(["run", str(session), "--mapping", "batch", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mapping"] == "batch"
    assert summary["evaluation"] is not None
    capsys.readouterr()


def test_simulate_bad_trajectory_is_a_one_line_error(tmp_path, capsys):
    code = main(["simulate", "--out", str(tmp_path / "s"), "--trajectory", str(tmp_path / "missing.txt"),
                 "--no-progress"])
    err = capsys.readouterr().err
    assert code == 1 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("argv", [["--help"], ["demo", "--help"], ["run", "--help"], ["measure", "--help"],
                                  ["calibrate", "--help"], ["dff", "--help"], ["eval", "--help"],
                                  ["simulate", "--help"]])
def test_every_command_has_help_with_an_example(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    assert "example" in capsys.readouterr().out


def test_measure_on_a_simulated_session_matches_the_true_depth(tmp_path, capsys):
    import numpy as np

    from slamscale.sequences import read_session

    session = tmp_path / "session"
    assert main(["simulate", "--out", str(session), "--duration-s", "3", "--trajectory", "orbit", "--seed", "0",
                 "--no-progress"]) == 0
    frame, a, b = 60, (280.0, 220.0), (360.0, 260.0)
    code = main(["measure", str(session), "--frame", str(frame), "--points", f"{a[0]:g},{a[1]:g},{b[0]:g},{b[1]:g}",
                 "--follow", "10", "--no-progress", "--json", str(tmp_path / "m.json")])
    assert code == 0, capsys.readouterr().err
    rows = json.loads((tmp_path / "m.json").read_text())["measurements"]
    seq = read_session(session)
    depth = seq.depth_m(frame)
    pa = seq.camera.unproject(np.array([a]), depth[int(a[1]), int(a[0])])
    pb = seq.camera.unproject(np.array([b]), depth[int(b[1]), int(b[0])])
    true_mm = 1000.0 * float(np.linalg.norm(pa - pb))
    assert rows[0]["distance_mm"] == pytest.approx(true_mm, rel=0.10)
    followed = [r["distance_mm"] for r in rows if r["distance_mm"] is not None]
    assert len(followed) >= 5 and np.std(followed) < 0.05 * np.mean(followed)
