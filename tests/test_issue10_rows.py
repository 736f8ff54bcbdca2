"""Every row of issue 10, as a table: a command as a new user types it, and what must come out.

Each row either ends with one clear error line (exit 1, or 2 for a flag out of range) or gives the correct result,
and leaves every file the user had byte for byte as it was (an ok row may change only its own output). Rows that
check "before the work" replace the work function by one that fails the test if it is ever called.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest

from slamscale.cli import main
from tests.conftest import shared_path


@dataclass
class Env:
    root: Path  # the user's folder: everything in it must survive every error row unchanged
    tiny: Path  # the shared 1 s simulated session (copied, never used in place)

    def p(self, name: str) -> str:
        return str(self.root / name)


@dataclass(frozen=True)
class Row:
    id: str
    argv: Callable[[Env], list[str]]
    match: str  # regex: in the error line, or in stdout for an ok row
    ok: bool = False
    exit_code: int = 1
    setup: Callable[[Env], None] | None = None
    output: str | None = None  # the one path an ok row may create or change
    guard: str | None = None  # "module:function" of the work that must not start
    check: Callable[[Env, str, str], None] | None = None


# --- the user's files ---------------------------------------------------------------------------------------------
def _session(env: Env, name: str = "S") -> Path:
    shutil.copytree(env.tiny, env.root / name)
    return env.root / name


def _user_folder(env: Env, name: str = "mine") -> None:
    (env.root / name).mkdir()
    (env.root / name / "thesis.tex").write_text("years of work\n")


def _user_file(env: Env, name: str = "notes.txt") -> None:
    (env.root / name).write_text("my notes\n")


def _samples(env: Env, name: str = "s.csv", positions=None) -> None:
    distances = [70.0, 100.0, 150.0, 200.0, 300.0, 400.0]
    positions = positions or [31746.0 / d + 227.0 for d in distances]
    (env.root / name).write_text("distance_mm,lens_position\n" +
                                 "".join(f"{d},{p}\n" for d, p in zip(distances, positions)))


def _trajectories(env: Env) -> None:
    rng = np.random.default_rng(0)
    t = np.arange(50) / 30.0
    p = np.cumsum(rng.normal(0, 0.01, (50, 3)), axis=0)
    lines = lambda s: "".join(f"{a!r} {x!r} {y!r} {z!r} 0 0 0 1\n" for a, (x, y, z) in zip(t, s * p))  # noqa: E731
    (env.root / "gt.txt").write_text(lines(1.0))
    (env.root / "est.txt").write_text(lines(0.5))


def _sweep(env: Env, calibration: dict) -> None:
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur((rng.random((96, 128)) * 255).astype(np.float32), (0, 0), 0.8)
    positions = np.arange(380.0, 421.0, 4.0)
    folder = env.root / "sweep"
    folder.mkdir()
    rows = ["image,lens_position"]
    for k, p in enumerate(positions):
        frame = np.clip(cv2.GaussianBlur(texture, (0, 0), 0.4 + abs(p - 401.0) / 5.0), 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f"f{k:02d}.png"), frame)
        rows.append(f"f{k:02d}.png,{p}")
    (folder / "sweep.csv").write_text("\n".join(rows) + "\n")
    (env.root / "cal.json").write_text(json.dumps(calibration))


def _shifted_groundtruth(env: Env) -> None:
    s = _session(env)
    gt = (s / "groundtruth.txt").read_text().splitlines()
    out = [line if line.startswith("#") else " ".join([repr(float(line.split()[0]) + 1000.0)] + line.split()[1:])
           for line in gt]
    (s / "groundtruth.txt").write_text("\n".join(out) + "\n")


def _far_lens_session(env: Env) -> None:
    """The tiny session with an f/400 lens: its hyperfocal distance is 9 mm, so its one AF reading (~180 mm) lies
    beyond it (before issue 10 this aborted the run)."""
    s = _session(env)
    meta = json.loads((s / "session.json").read_text())
    meta["lens"]["f_number"] = 400.0
    (s / "session.json").write_text(json.dumps(meta))


def _tum_without_depth(env: Env) -> None:
    folder = env.root / "tum"
    (folder / "rgb").mkdir(parents=True)
    rng = np.random.default_rng(1)
    lines = []
    for k in range(3):
        cv2.imwrite(str(folder / "rgb" / f"{k}.png"), (rng.random((48, 64)) * 255).astype(np.uint8))
        lines.append(f"{k / 30:.6f} rgb/{k}.png")
    (folder / "rgb.txt").write_text("\n".join(lines) + "\n")
    (folder / "camera.yaml").write_text("width: 64\nheight: 48\nfx: 50.0\nfy: 50.0\ncx: 31.5\ncy: 23.5\n")


def _old_report_and_leftovers(env: Env) -> None:
    """A session, a report of it from an older run, and what killed runs of older versions left beside them."""
    _session(env)
    report = env.root / "R"
    report.mkdir()
    (report / "summary.json").write_text(json.dumps({"sequence": "old", "frames": 1, "metric": False}))
    (report / "map.ply").write_text("ply\n")
    staging = env.root / ".R.k3j4h5g6"  # tempfile.mkdtemp(prefix=".R.") of the old write_report
    staging.mkdir()
    (staging / "trajectory.txt").write_text("# half\n")
    (env.root / ".R.slamscale-new-0badf00d").mkdir()  # a staging folder of a killed run of this version


# --- checks of ok rows ----------------------------------------------------------------------------------------------
def _complete_report(path: Path) -> dict:
    marker = json.loads((path / ".slamscale-output").read_text())
    assert marker["slamscale_output"] == "report"
    assert sorted(p.name for p in path.iterdir()) == sorted(marker["files"] + [".slamscale-output"])
    return json.loads((path / "summary.json").read_text())


def _replaced_report_and_clean(env: Env, out: str, err: str) -> None:
    summary = _complete_report(env.root / "R")
    assert summary["sequence"] != "old"
    assert sorted(p.name for p in env.root.iterdir()) == ["R", "S"]  # no leftovers, no lock file
    umask = 0o022
    for p in [env.root / "R", *(env.root / "R").iterdir()]:
        want = (0o777 if p.is_dir() else 0o666) & ~umask
        assert p.stat().st_mode & 0o777 == want, (p, oct(p.stat().st_mode))


def _far_reading_rejected(env: Env, out: str, err: str) -> None:
    summary = _complete_report(env.root / "R")
    (reading,) = summary["scale_source"]
    assert reading["status"] == "rejected" and "hyperfocal" in reading["reason"]
    assert summary["metric"] is False and summary["dff_readings"]["rejected"] == 1
    assert summary["evaluation"]["scale_error"] is None and summary["evaluation"]["ate_se3_mm"] is None
    assert "metric scale error" not in out and "(metric)" not in out and "up to scale" in out


def _follow_reported(env: Env, out: str, err: str) -> None:
    data = json.loads((env.root / "m.json").read_text())
    assert data["follow_requested"] == 5 and data["followed_frames"] == len(data["measurements"]) - 1
    assert data["follow_stopped"]  # the 31-frame session ends before 5 more frames
    assert f"followed over {data['followed_frames']} of 5 requested" in out and "stopped" in out


def _fr2_desk_as_evo(env: Env, out: str, err: str) -> None:
    warnings = [line for line in err.splitlines() if line.strip()]
    assert len(warnings) == 1 and "repeated timestamp" in warnings[0] and "first pose" in warnings[0]
    assert "ATE RMSE             0.773 cm" in out  # evo_ape tum GT EST -as: rmse 0.007729 m


def _dff_rejects_short_distance(env: Env, out: str, err: str) -> None:
    obs = json.loads(out)
    assert obs["status"] == "rejected" and obs["distance_mm"] is None


FR2 = "trajectories/fr2_desk_groundtruth.txt"
ORB = "trajectories/fr2_desk_ORB_kf_mono.txt"

ROWS = [
    # --- data loss ---------------------------------------------------------------------------------------------
    Row("run into its own recording", lambda e: ["run", e.p("S"), "--out", e.p("S")], "is the input itself",
        setup=_session, guard="tracker.pipeline:run_pipeline"),
    Row("run into a user folder", lambda e: ["run", e.p("S"), "--out", e.p("mine")], "not a slamscale report folder",
        setup=lambda e: (_session(e), _user_folder(e)), guard="tracker.pipeline:run_pipeline"),
    Row("run onto a user file", lambda e: ["run", e.p("S"), "--out", e.p("notes.txt")], "is a file, not a slamscale report",
        setup=lambda e: (_session(e), _user_file(e, "notes.txt")), guard="tracker.pipeline:run_pipeline"),
    Row("run into a folder inside the recording", lambda e: ["run", e.p("S"), "--out", str(Path(e.p("S")) / "rep")],
        "lies inside the input", setup=_session, guard="tracker.pipeline:run_pipeline"),
    Row("run into a folder holding the recording", lambda e: ["run", e.p("S"), "--out", str(e.root)],
        "contains the input", setup=_session, guard="tracker.pipeline:run_pipeline"),
    Row("demo into a user folder", lambda e: ["demo", "--out", e.p("mine"), "--no-progress"],
        "not a slamscale report folder", setup=_user_folder, guard="slamscale.session_sim:simulate_session"),
    Row("calibrate over its samples", lambda e: ["calibrate", e.p("s.csv"), "--model", "hyperbolic", "--out", e.p("s.csv")],
        "is the input itself", setup=lambda e: _samples(e, "s.csv"), guard="slamscale.calibration:fit_calibration"),
    Row("calibrate onto a user file", lambda e: ["calibrate", e.p("s.csv"), "--model", "hyperbolic", "--out", e.p("notes")],
        "not a slamscale calibration file", setup=lambda e: (_samples(e, "s.csv"), _user_file(e, "notes")),
        guard="slamscale.calibration:fit_calibration"),
    Row("eval writing over its ground truth", lambda e: ["eval", e.p("gt.txt"), e.p("est.txt"), "--json", e.p("gt.txt")],
        "is the input itself", setup=_trajectories, guard="slamscale.evaluation:run_eval"),
    Row("eval JSON onto a user file", lambda e: ["eval", e.p("gt.txt"), e.p("est.txt"), "--json", e.p("notes")],
        "not a slamscale evaluation JSON", setup=lambda e: (_trajectories(e), _user_file(e, "notes")),
        guard="slamscale.evaluation:run_eval"),
    Row("study into a user folder", lambda e: ["study", "--out", e.p("mine"), "--no-progress"],
        "not a slamscale study folder", setup=_user_folder, guard="slamscale.dff_experiment:run_dff_experiment"),
    Row("simulate onto a recording", lambda e: ["simulate", "--out", e.p("S"), "--duration-s", "1", "--no-progress"],
        "never replaces a recording", setup=_session, guard="slamscale.session_sim:simulate_session"),
    # --- replacing a report, leftovers, permissions ------------------------------------------------------------
    Row("run replaces its old report and cleans leftovers", lambda e: ["run", e.p("S"), "--out", e.p("R"), "--no-progress"],
        r"report written to .*R/", ok=True, exit_code=0, setup=_old_report_and_leftovers, output="R",
        check=_replaced_report_and_clean),
    # --- one far reading ---------------------------------------------------------------------------------------
    Row("a reading beyond the hyperfocal distance is one rejected reading",
        lambda e: ["run", e.p("S"), "--out", e.p("R"), "--no-progress"], r"DFF at frame 28 rejected: .*hyperfocal",
        ok=True, exit_code=0, setup=_far_lens_session, output="R", check=_far_reading_rejected),
    # --- late checks ---------------------------------------------------------------------------------------------
    Row("ground truth with no time overlap", lambda e: ["run", e.p("S"), "--out", e.p("R")],
        "ground truth of .* no frame has a ground-truth pose", setup=_shifted_groundtruth,
        guard="tracker.pipeline:run_pipeline"),
    Row("run into an impossible folder", lambda e: ["run", e.p("S"), "--out", str(Path(e.p("notes")) / "R")],
        "is a file, not a folder", setup=lambda e: (_session(e), _user_file(e, "notes")),
        guard="tracker.pipeline:run_pipeline"),
    Row("demo into an impossible folder", lambda e: ["demo", "--out", str(Path(e.p("notes")) / "R")],
        "is a file, not a folder", setup=lambda e: _user_file(e, "notes"), guard="slamscale.session_sim:simulate_session"),
    Row("study into an impossible folder", lambda e: ["study", "--out", str(Path(e.p("notes")) / "st")],
        "is a file, not a folder", setup=lambda e: _user_file(e, "notes"), guard="slamscale.dff_experiment:run_dff_experiment"),
    Row("simulate into an impossible folder", lambda e: ["simulate", "--out", str(Path(e.p("notes")) / "S")],
        "is a file, not a folder", setup=lambda e: _user_file(e, "notes"), guard="slamscale.session_sim:simulate_session"),
    Row("calibrate into an impossible folder",
        lambda e: ["calibrate", e.p("s.csv"), "--model", "hyperbolic", "--out", str(Path(e.p("notes")) / "c.json")],
        "is a file, not a folder", setup=lambda e: (_samples(e, "s.csv"), _user_file(e, "notes")),
        guard="slamscale.calibration:fit_calibration"),
    Row("eval into an impossible folder", lambda e: ["eval", e.p("gt.txt"), e.p("est.txt"), "--json", str(Path(e.p("notes")) / "e")],
        "is a file, not a folder", setup=lambda e: (_trajectories(e), _user_file(e, "notes")),
        guard="slamscale.evaluation:run_eval"),
    Row("measure into an impossible folder",
        lambda e: ["measure", e.p("S"), "--frame", "28", "--points", "1,2,3,4", "--json", str(Path(e.p("notes")) / "m")],
        "is a file, not a folder", setup=lambda e: (_session(e), _user_file(e, "notes")),
        guard="tracker.pipeline:run_pipeline"),
    Row("a failed write names the user's path", lambda e: ["run", e.p("S"), "--out", e.p("R"), "--no-progress"],
        r"^slamscale run: error: cannot write \S*R: No space left on device$", setup=_session),
    # --- tracebacks and flags out of range ----------------------------------------------------------------------
    Row("demo --seed=-1", lambda e: ["demo", "--seed=-1"], "--seed: must be an integer >= 0", exit_code=2),
    Row("simulate --seed=-1", lambda e: ["simulate", "--out", e.p("S"), "--seed=-1"], "--seed: must be an integer >= 0",
        exit_code=2),
    Row("demo --duration-s 1e9", lambda e: ["demo", "--duration-s", "1e9"], "--duration-s: .* <= 3600", exit_code=2),
    Row("simulate --duration-s 1e9", lambda e: ["simulate", "--out", e.p("S"), "--duration-s", "1e9"], "<= 3600",
        exit_code=2),
    Row("demo --duration-s 0", lambda e: ["demo", "--duration-s", "0"], "--duration-s: must be a finite number > 0",
        exit_code=2),
    Row("run --max-frames -5", lambda e: ["run", e.p("S"), "--max-frames", "-5"], "--max-frames: must be an integer >= 0",
        exit_code=2, setup=_session),
    # --- silently wrong ----------------------------------------------------------------------------------------
    Row("a calibration with a boolean", lambda e: ["dff", e.p("sweep"), "--calibration", e.p("cal.json")],
        "a must be a number, got a boolean",
        setup=lambda e: _sweep(e, {"model": "hyperbolic", "a": True, "b": 227.0, "position_range": [228.0, 800.0]})),
    Row("a distance shorter than the focal length",
        lambda e: ["dff", e.p("sweep"), "--calibration", e.p("cal.json"), "--focal-length-mm", "5.2"],
        "not beyond the focal length 5.2 mm", ok=True, exit_code=0, check=_dff_rejects_short_distance,
        setup=lambda e: _sweep(e, {"model": "hyperbolic", "a": 1.0, "b": 227.0, "position_range": [228.0, 800.0]})),
    Row("lens positions that run the wrong way",
        lambda e: ["calibrate", e.p("s.csv"), "--model", "hyperbolic", "--out", e.p("c.json")],
        r"samples do not follow this model: position residual [-+]\d",
        setup=lambda e: _samples(e, "s.csv", positions=[300.0 + d / 10.0 for d in (70, 100, 150, 200, 300, 400)])),
    Row("lens positions that step back", lambda e: ["calibrate", e.p("s.csv"), "--model", "hyperbolic", "--out", e.p("c.json")],
        r"not monotonic in distance: .* a step of \+",
        setup=lambda e: _samples(e, "s.csv", positions=[680.5, 544.5, 440.6, 500.0, 332.8, 306.4])),
    Row("synthetic focus without depth", lambda e: ["run", e.p("tum"), "--synthetic-focus", "n900", "--out", e.p("R")],
        "--synthetic-focus n900 makes the focus reading from depth maps, and .*tum has none",
        setup=_tum_without_depth, guard="tracker.pipeline:run_pipeline"),
    # both pixels where frame 28 has map points around them (360,260 lies on a bare patch: support 1, refused as it
    # should be; 300,220 and 390,300 had support 3 and 4 before the map search found old points again: fewer now)
    Row("measure reports how far it followed",
        lambda e: ["measure", e.p("S"), "--frame", "28", "--points", "320,220,390,260", "--follow", "5", "--no-progress",
                   "--json", e.p("m.json")], r"distance at frame 28: \d", ok=True, exit_code=0, setup=_session,
        output="m.json", check=_follow_reported),
    # --- the official TUM fr2/desk ground truth ------------------------------------------------------------------
    Row("fr2/desk ground truth read as evo does",
        lambda e: ["eval", str(shared_path(FR2)), str(shared_path(ORB)), "--align", "sim3"], "matched poses",
        ok=True, exit_code=0, check=_fr2_desk_as_evo),
]


def _snapshot(root: Path) -> dict[str, tuple]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            st = p.lstat()
            out[rel] = (st.st_mode, None if p.is_dir() else p.read_bytes())
    return out


def _unchanged_except(before: dict, after: dict, output: str | None) -> None:
    def mine(rel: str) -> bool:  # the output, what is in it, and its leftovers beside it (.R.*)
        return output is not None and (rel == output or rel.startswith(output + os.sep) or
                                       rel.startswith(f".{output}."))

    b = {k: v for k, v in before.items() if not mine(k)}
    a = {k: v for k, v in after.items() if not mine(k)}
    assert a.keys() == b.keys(), f"files appeared {sorted(a.keys() - b.keys())} / vanished {sorted(b.keys() - a.keys())}"
    changed = [k for k in a if a[k] != b[k]]
    assert not changed, f"files changed: {changed}"


@pytest.mark.parametrize("row", ROWS, ids=[r.id for r in ROWS])
def test_issue_row(row: Row, tmp_path, tiny_session, capsys, monkeypatch):
    env = Env(tmp_path / "user", tiny_session)
    env.root.mkdir()
    if row.setup is not None:
        row.setup(env)
    if row.guard is not None:
        module, name = row.guard.split(":")

        def work_started(*_a, **_k):
            raise AssertionError(f"{row.guard} ran: the check came after the work")

        monkeypatch.setattr(f"{module}.{name}", work_started)
    if row.id == "a failed write names the user's path":
        import errno

        import tracker.report

        def disk_full(path, _points):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

        monkeypatch.setattr(tracker.report, "write_ply", disk_full)
    old_umask = os.umask(0o022)
    before = _snapshot(env.root)
    try:
        try:
            code = main(row.argv(env))
        except SystemExit as exc:  # argparse
            code = exc.code
    finally:
        os.umask(old_umask)
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    assert code == row.exit_code, (out, err)
    if row.ok:
        assert re.search(row.match, out), out
        if row.check is not None:
            row.check(env, out, err)
        _unchanged_except(before, _snapshot(env.root), row.output)
    else:
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1, err
        assert re.search(row.match, lines[0]), lines[0]
        assert ".slamscale-" not in lines[0] and "/tmp/slamscale-demo" not in lines[0]  # the user's paths only
        assert _snapshot(env.root) == before  # byte for byte, and nothing added (no lock, no leftovers)
