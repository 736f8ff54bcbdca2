"""slamscale.batch.table, .hashing and .folder: the record a re-run trusts."""

from __future__ import annotations

import math

import pytest

import slamscale.batch.hashing as hashing
from _batch_tasks import ToyConfig
from slamscale.batch.folder import claim_results_folder, existing_results_folder, report_path
from slamscale.batch.hashing import ContentHasher, config_hash
from slamscale.batch.table import CSV_NAME, PARQUET_NAME, ResultsTable, read_rows
from slamscale.errors import DataFormatError, InvalidInputError


def _row(seq="a", cfg="c", **extra):
    return {"sequence": seq, "sequence_path": f"/d/{seq}", "sequence_hash": f"h{seq}", "config": cfg,
            "config_hash": f"k{cfg}", "status": "ok", **extra}


def test_rows_round_trip_through_parquet_with_a_csv_beside(tmp_path):
    table = ResultsTable(tmp_path)
    table.put(_row("a", metric=True, frames=3, scale_error=0.5, ate_se3_mm=math.nan))
    table.put(_row("b", status="failed", error="ValueError: x"))
    table.save()
    rows = read_rows(tmp_path)
    assert [r["sequence"] for r in rows] == ["a", "b"]
    assert rows[0]["scale_error"] == 0.5 and rows[0]["ate_se3_mm"] is None and rows[0]["frames"] == 3
    assert rows[1]["error"] == "ValueError: x" and rows[1]["metric"] is None
    csv = (tmp_path / CSV_NAME).read_text().splitlines()
    assert csv[0].startswith('"sequence","sequence_path"') and len(csv) == 3
    again = ResultsTable(tmp_path)
    again.put(_row("a", status="never_initialised"), replaces=[("hb", "kc")])  # same key replaced, b dropped
    again.save()
    assert [(r["sequence"], r["status"]) for r in read_rows(tmp_path)] == [("a", "never_initialised")]
    assert sorted(p.name for p in tmp_path.iterdir()) == [CSV_NAME, PARQUET_NAME]  # no temporary left


def test_bad_rows_and_foreign_tables_are_refused(tmp_path):
    table = ResultsTable(tmp_path)
    with pytest.raises(ValueError, match="unknown result column"):
        table.put(_row(speed=1.0))
    with pytest.raises(ValueError, match="frames must be int64"):
        table.put(_row(frames=True))
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"x": [1]}), tmp_path / PARQUET_NAME)
    with pytest.raises(DataFormatError, match="use a new results folder"):
        ResultsTable(tmp_path)
    (tmp_path / PARQUET_NAME).write_text("not parquet")
    with pytest.raises(DataFormatError, match="unreadable results table"):
        read_rows(tmp_path)


def test_content_hash_follows_content_and_caches_digests(tmp_path, monkeypatch):
    seq = tmp_path / "seq"
    (seq / "rgb").mkdir(parents=True)
    (seq / "rgb" / "1.png").write_bytes(b"\x00" * 10)
    (seq / "rgb.txt").write_text("1 rgb/1.png\n")
    cache = tmp_path / "cache.json"
    first = ContentHasher(cache)
    h = first.hash(seq)
    first.save()
    (seq / ".DS_Store").write_text("noise")  # hidden: not content
    reads = []
    real = hashing._file_digest
    monkeypatch.setattr(hashing, "_file_digest", lambda p: reads.append(p.name) or real(p))
    assert ContentHasher(cache).hash(seq) == h and reads == []  # every digest from the cache
    (seq / "rgb" / "1.png").write_bytes(b"\x01" * 10)
    assert ContentHasher(cache).hash(seq) != h and reads == ["1.png"]
    assert ContentHasher().hash(seq / "rgb.txt") != ContentHasher().hash(seq)
    with pytest.raises(DataFormatError, match="no such file"):
        ContentHasher().hash(tmp_path / "missing")


def test_config_hash_is_the_configuration():
    assert config_hash(ToyConfig()) == config_hash(ToyConfig())
    assert config_hash(ToyConfig(level=2)) != config_hash(ToyConfig())
    assert len(config_hash(ToyConfig())) == 64


def test_one_run_at_a_time_and_report_paths(tmp_path):
    out = tmp_path / "res"
    with claim_results_folder(out):
        with pytest.raises(InvalidInputError, match="another slamscale batch is writing"):
            with claim_results_folder(out):
                pass
    with claim_results_folder(out):  # released
        pass
    assert existing_results_folder(out) == out
    with pytest.raises(InvalidInputError, match="not a slamscale batch results folder"):
        existing_results_folder(tmp_path)
    path = report_path("V101/mav0", "ab" * 32, "default[mapping=batch]", "cd" * 32)
    assert str(path) == "reports/default_mapping=batch-cdcdcdcd/V101_mav0-abababab"
