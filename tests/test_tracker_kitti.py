"""The whole pipeline on the real KITTI excerpt b (a 98 degree curve of 51.8 m): the keyframe policy decides the same
way whether the mapper runs in a worker process or in-process, and the Sim(3) trajectory stays close to the truth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import shared_path
from slamscale.sequences import open_sequence
from tracker.mapping_worker import MappingMode
from tracker.pipeline import PipelineConfig, run_pipeline
from tracker.report import evaluate_result


@pytest.fixture(scope="module")
def curve():
    return open_sequence(shared_path("kitti_odometry_2x51") / "b")


@pytest.fixture(scope="module")
def runs(curve):
    return {mode: run_pipeline(curve, replace(PipelineConfig(), mode=mode))
            for mode in (MappingMode.DETERMINISTIC, MappingMode.PARALLEL)}


def test_keyframes_do_not_depend_on_where_the_mapper_runs(runs):
    """A worker returns a keyframe's new points some frames later; the tracked ratio of the next keyframe decision
    must count them (counted at the keyframe only, the parallel run made 14 keyframes here, the in-process one 24)."""
    n = {mode: len(r.keyframes.timestamps_s) for mode, r in runs.items()}
    assert abs(n[MappingMode.PARALLEL] - n[MappingMode.DETERMINISTIC]) <= 2, n
    assert n[MappingMode.DETERMINISTIC] >= 20, n  # a curve at 10 Hz: KLT tracks leave the image within a few frames


@pytest.mark.parametrize("mode", [MappingMode.DETERMINISTIC, MappingMode.PARALLEL])
def test_sim3_ate_within_one_percent_of_the_path(runs, curve, mode):
    result = runs[mode]
    ev = evaluate_result(result, curve.groundtruth)
    path_m = float(np.sum(np.linalg.norm(np.diff(curve.groundtruth.positions_m, axis=0), axis=1)))
    assert result.n_tracked >= 45 and ev["matched_poses"] >= 45
    assert ev["ate_sim3_mm"] / 1000.0 <= 0.01 * path_m, f"{ev['ate_sim3_mm']:.0f} mm on {path_m:.1f} m"
