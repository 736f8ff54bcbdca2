"""slamscale.batch.summary: per-configuration statistics and the two plots."""

from __future__ import annotations

import pytest

from slamscale.batch.summary import format_summaries, summarise, write_summary


def _row(seq, cfg, status="ok", metric=True, scale_error=None, ate=None, drift=None, distance=None, time_s=1.0):
    return {"sequence": seq, "config": cfg, "status": status, "metric": metric, "scale_error": scale_error,
            "ate_se3_mm": ate, "drift_percent_per_m": drift, "distance_m": distance,
            "run_time_s": None if status == "failed" else time_s}


ROWS = [_row("a", "x", scale_error=0.01, ate=2.0, drift=-1.0, distance=1.0, time_s=2.0),
        _row("b", "x", scale_error=-0.03, ate=4.0, drift=3.0, distance=2.0, time_s=4.0),
        _row("c", "x", status="never_initialised", metric=False, time_s=1.0),
        _row("d", "x", status="failed", metric=None),
        _row("a", "y", metric=False, drift=0.5, distance=1.0)]


def test_statistics_per_configuration():
    x, y = summarise(ROWS)
    assert (x.config, x.tasks, x.ok, x.never_initialised, x.failed, x.metric) == ("x", 4, 2, 1, 1, 2)
    assert x.abs_scale_error_percent.median == pytest.approx(2.0)
    assert x.abs_scale_error_percent.p90 == pytest.approx(2.8)
    assert x.ate_se3_mm.median == pytest.approx(3.0)
    assert x.abs_drift_percent_per_m.median == pytest.approx(2.0) and x.abs_drift_percent_per_m.n == 2
    assert x.run_time_s.n == 3 and x.run_time_s.median == pytest.approx(2.0)
    assert y.metric == 0 and y.abs_scale_error_percent.n == 0
    text = format_summaries((x, y))
    assert "2.00 / 2.80" in text and text.splitlines()[2].endswith("-             -  0.50 / 0.50   1.0 / 1.0")


def test_summary_files(tmp_path):
    paths = write_summary(tmp_path / "summary", ROWS)
    assert [p.name for p in paths] == ["summary.json", "scale_error_per_sequence.png", "drift_against_distance.png"]
    assert all(p.stat().st_size > 1000 for p in paths[1:])
    write_summary(tmp_path / "empty", [_row("d", "x", status="failed", metric=None)])  # nothing to plot: no error
