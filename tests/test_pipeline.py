"""The whole pipeline on the real TUM frames (focus synthesized from real depth), the report, and `slamscale run`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slamscale.cli import main
from slamscale.sequences import read_tum_rgbd
from tests.conftest import shared_path
from slamscale.online_dff import DffReadingStatus
from tracker.local_mapping import BackendKind
from tracker.mapping_worker import MappingMode
from slamscale.errors import InvalidInputError
from slamscale.sim.synthetic_focus import SyntheticFocusConfig, with_synthetic_focus
from slamscale.trajectory import Trajectory
from tracker.pipeline import PipelineConfig, run_pipeline
from tracker.report import evaluate_result, format_summary, summary_dict, write_report

DETERMINISTIC = PipelineConfig(mode=MappingMode.DETERMINISTIC)


@pytest.fixture(scope="module")
def tum():
    return read_tum_rgbd(shared_path("tum_fr1_xyz_37"))


SYNTHETIC = PipelineConfig(mode=MappingMode.DETERMINISTIC, synthetic_focus=SyntheticFocusConfig(enabled=True, seed=1))


@pytest.fixture(scope="module")
def metric_run(tum):
    return run_pipeline(with_synthetic_focus(tum, SYNTHETIC.synthetic_focus), SYNTHETIC)


def test_synthesized_dff_makes_the_real_map_metric(tum, metric_run):
    r = metric_run
    assert r.is_metric
    used = [u for u in r.dff if u.status is DffReadingStatus.USED]
    assert len(used) == 1 and used[0].n_points >= 3, r.dff
    assert used[0].synthesized and any("synthesized" in n for n in r.notes)
    ev = evaluate_result(r, tum.groundtruth)
    # loose correctness tier; the accuracy over many seeds is measured by benchmarks/tum_metric_scale.py
    assert abs(ev["scale_error"]) < 0.10
    assert ev["ate_se3_mm"] < 20.0


def test_without_focus_the_map_stays_up_to_scale(tum):
    r = run_pipeline(tum, DETERMINISTIC)
    assert not r.is_metric
    assert any("up to scale" in n for n in r.notes)
    ev = evaluate_result(r, tum.groundtruth)
    # the initialisation normalises the median depth to 1: the real scene is ~1.2 m away, so it is not metric
    assert abs(ev["sim3_scale"] - 1.0) > 0.10
    # and the evaluation says so instead of reporting a "metric scale error" of an up-to-scale map
    assert ev["scale_error"] is None and ev["ate_se3_mm"] is None and "up to scale" in ev["note"]
    text = format_summary(summary_dict(r, ev, [], tum.name))
    assert "metric scale error" not in text and "(metric)" not in text and "up to scale" in text


def test_synthetic_focus_must_be_applied_to_the_sequence(tum):
    with pytest.raises(InvalidInputError, match="with_synthetic_focus"):
        run_pipeline(tum, SYNTHETIC)


def test_batch_and_incremental_agree_on_the_scale(tum, metric_run):
    batch = run_pipeline(with_synthetic_focus(tum, SYNTHETIC.synthetic_focus), SYNTHETIC.with_backend(BackendKind.BATCH))
    assert batch.is_metric
    s_inc = evaluate_result(metric_run, tum.groundtruth)["sim3_scale"]
    s_batch = evaluate_result(batch, tum.groundtruth)["sim3_scale"]
    assert s_batch == pytest.approx(s_inc, rel=0.03)


def test_report_is_written_whole(tmp_path, tum, metric_run):
    out = tmp_path / "report"
    summary = write_report(out, metric_run, tum.groundtruth, tum.name)
    for name in ("trajectory.txt", "keyframes.txt", "map.ply", "summary.json", "trajectory.png", "focus_curve.png",
                 "scale.png"):
        assert (out / name).is_file(), name
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["metric"] is True and on_disk["evaluation"]["matched_poses"] == summary["evaluation"]["matched_poses"]
    ply = (out / "map.ply").read_text().splitlines()
    assert ply[0] == "ply" and f"element vertex {len(metric_run.points_world)}" in ply


def test_report_keeps_an_earlier_map(tmp_path, tum, metric_run):
    """A map set aside by a re-initialisation is written beside the last one and named in the summary."""
    from dataclasses import replace

    from slamscale.geometry import invert_rigid
    from tracker.tracker import EarlierMap

    traj = metric_run.trajectory
    earlier = EarlierMap(0, 12, traj.timestamps_s[:5], invert_rigid(traj.world_from_cam()[:5]),
                         metric_run.points_world[:40], 2, True)
    summary = write_report(tmp_path / "report", replace(metric_run, earlier_maps=(earlier,)), tum.groundtruth,
                           tum.name)
    assert summary["earlier_maps"] == [{"generation": 0, "lost_at_frame": 12, "tracked_frames": 5, "keyframes": 2,
                                        "map_points": 40, "metric": True, "folder": "earlier_maps/map_0"}]
    back = Trajectory.read_tum(tmp_path / "report" / "earlier_maps" / "map_0" / "trajectory.txt")
    np.testing.assert_allclose(back.positions_m, traj.positions_m[:5], atol=1e-6)
    assert "element vertex 40" in (tmp_path / "report" / "earlier_maps" / "map_0" / "map.ply").read_text()


def test_interrupted_report_leaves_nothing(tmp_path, tum, metric_run, monkeypatch):
    import tracker.report as report

    def broken(*_a, **_k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(report, "write_ply", broken)
    with pytest.raises(RuntimeError):
        write_report(tmp_path / "report", metric_run, tum.groundtruth, tum.name)
    assert list(tmp_path.iterdir()) == []


def test_cli_run_on_tum(tmp_path, capsys):
    out = tmp_path / "rep"
    code = main(["run", str(shared_path("tum_fr1_xyz_37")), "--synthetic-focus", "n900", "--out", str(out),
                 "--no-progress"])
    stdout = capsys.readouterr().out
    assert code == 0
    assert "METRIC" in stdout and "metric scale error" in stdout
    assert (out / "summary.json").is_file()


def test_cli_measure_on_tum(tmp_path, capsys):
    code = main(["measure", str(shared_path("tum_fr1_xyz_37")), "--synthetic-focus", "n900", "--frame", "15",
                 "--points", "300,200,400,260", "--follow", "5", "--no-progress", "--json", str(tmp_path / "m.json")])
    out = capsys.readouterr().out
    assert code == 0 and "distance at frame 15" in out
    rows = json.loads((tmp_path / "m.json").read_text())["measurements"]
    assert len(rows) == 6 and rows[0]["distance_mm"] > 0


@pytest.mark.parametrize("argv, expect", [
    (["run", "/nonexistent/sequence"], "no such"),
    (["measure", "/nonexistent/sequence", "--frame", "3", "--points", "1,2,3,4"], "no such"),
])
def test_cli_bad_sequences_are_one_line_errors(capsys, argv, expect):
    code = main(argv + ["--no-progress"])
    err = capsys.readouterr().err
    assert code == 1 and expect in err.lower() and len(err.strip().splitlines()) == 1


def test_cli_measure_bad_points_and_frame(capsys):
    seq = str(shared_path("tum_fr1_xyz_37"))
    assert main(["measure", seq, "--frame", "3", "--points", "1,2,3", "--no-progress"]) == 1
    assert "X1,Y1,X2,Y2" in capsys.readouterr().err
    assert main(["measure", seq, "--frame", "999", "--points", "1,2,3,4", "--no-progress"]) == 1
    assert "outside" in capsys.readouterr().err
    assert main(["measure", seq, "--frame", "15", "--points", "1,2,3,4", "--no-progress"]) == 1
    assert "metric" in capsys.readouterr().err  # no focus readings: no scale to measure with


def test_static_euroc_invents_no_map_and_no_scale(tmp_path, capsys):
    from slamscale.sequences import read_euroc

    seq = read_euroc(shared_path("euroc_v101_static_95", "mav0"))
    r = run_pipeline(seq, DETERMINISTIC)
    assert r.init_frame is None and r.trajectory is None and len(r.points_world) == 0 and not r.is_metric
    assert any("never initialised" in n for n in r.notes)
    assert main(["run", str(shared_path("euroc_v101_static_95")), "--out", str(tmp_path / "rep"),
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "never initialised" in out and "up to scale" in out
    assert not (tmp_path / "rep" / "trajectory.txt").exists()


def test_playback_stops_waiting_for_a_mapper_that_sends_nothing(monkeypatch):
    """A worker alive but silent must not stall every frame: after one full timeout the playback stops pacing."""
    import time

    import tracker.pipeline as pipeline

    class SilentTracker:
        calls = 0

        def wait_for_mapper(self, max_in_flight, timeout_s):
            SilentTracker.calls += 1
            time.sleep(timeout_s)
            return 0

    monkeypatch.setattr(pipeline, "PACING_TIMEOUT_S", 0.05)
    loop = pipeline._TrackingLoop(None, SilentTracker(), pipeline._Readings(), None, 1.0, max_in_flight=3)
    loop._pace()
    loop._pace()
    assert SilentTracker.calls == 1 and loop.max_in_flight is None
    assert "stopped waiting" in loop.pacing_stopped and loop.waits_s == []


class _FailsOnceMetric:
    """The deterministic transport whose mapper fails at the first keyframe after the map turned metric."""

    def __init__(self, spec) -> None:
        from tracker.mapping_worker import SynchronousMapping
        self._inner = SynchronousMapping(spec)
        self.optimises, self.refinds = self._inner.optimises, self._inner.refinds
        self.failed_at: int | None = None
        self._metric = False

    def submit(self, message) -> None:
        if self._metric and self.failed_at is None:
            self.failed_at = message.keyframe_id
            self._inner._fail(f"mapping failed at keyframe {message.keyframe_id}: injected by the test")
        elif self.failed_at is None:
            self._inner.submit(message)

    def _seen(self, updates):
        self._metric = self._metric or any(u.is_metric for u in updates)
        return updates

    def wait(self, timeout_s):
        return self._seen(self._inner.wait(timeout_s))

    def poll(self):
        return self._seen(self._inner.poll())

    def finish(self):
        return self._seen(self._inner.poll() if self.failed_at is not None else self._inner.finish())

    def close(self) -> None:
        self._inner.close()


def test_a_mapper_failure_keeps_the_map_its_frame_and_its_metric_unit(tum, metric_run, monkeypatch):
    """Tracking goes on without optimisation from the map as it was (the stand-in mapper is seeded with it): the
    result stays metric, its scale as good as a run's without a failure, and it says that the mapper failed."""
    import tracker.pipeline as pipeline
    made = []
    monkeypatch.setattr(pipeline, "open_mapping", lambda mode, spec: made.append(_FailsOnceMetric(spec)) or made[-1])
    r = run_pipeline(with_synthetic_focus(tum, SYNTHETIC.synthetic_focus), SYNTHETIC)
    assert made and made[0].failed_at is not None, "the map never turned metric before its last keyframe"
    assert r.mapping_stats.status.value == "failed" and any("injected by the test" in n for n in r.notes)
    assert r.n_tracked == metric_run.n_tracked and r.keyframes is not None
    assert len(r.keyframes.timestamps_s) > made[0].failed_at  # keyframes after the failure were mapped too
    assert r.is_metric
    ev = evaluate_result(r, tum.groundtruth)
    # the loose tier of the run without a failure (a fresh stand-in that knew nothing of the map made it -35 %)
    assert abs(ev["scale_error"]) < 0.10 and ev["ate_se3_mm"] < 20.0, ev


def test_real_time_playback_gives_frames_at_the_camera_rate(tum):
    """``playback_real_time``: each frame reaches the tracker no earlier than its time after the first frame's (a
    live camera), the playback never waits for the mapper, and the summary says how late the frames came."""
    import time

    import tracker.pipeline as pipeline

    handed = []  # (wall clock, frame time) as each frame goes to the tracker
    original = pipeline._TrackingLoop._at_camera_time

    def at_camera_time(self, t):
        original(self, t)
        handed.append((time.perf_counter(), t))

    config = PipelineConfig(mode=MappingMode.PARALLEL, playback_real_time=True)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(pipeline._TrackingLoop, "_at_camera_time", at_camera_time)
        r = run_pipeline(tum, config)
    wall, t = np.array(handed).T
    assert len(handed) == len(tum) and r.lateness_s is not None and len(r.lateness_s) == len(tum)
    assert np.all(wall - wall[0] >= t - t[0] - 1e-3)  # never ahead of the camera
    assert len(r.mapper_waits_s) == 0  # never waits for the mapper
    timing = summary_dict(r, None, [], "tum")["timing"]
    assert timing["playback"] == "real-time" and "real_time_lateness_p95_ms" in timing
    assert summary_dict(run_pipeline(tum, DETERMINISTIC), None, [], "tum")["timing"]["playback"] == "fast"
    with pytest.raises(InvalidInputError, match="playback_real_time"):
        PipelineConfig(playback_real_time="yes")
