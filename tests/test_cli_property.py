"""Property: `slamscale` answers any command line with a result, its help, or one error line, never a traceback.

The long work (simulation, tracking, the study) is replaced by a sentinel: an argv that reaches it has passed every
check, which is all this test is about. Paths are confined to a temporary folder. FUZZ_EXAMPLES=2000 searches
deeper.
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from slamscale.cli import main

COMMANDS = ["demo", "study", "calibrate", "dff", "eval", "simulate", "run", "measure"]
OPTIONS = ["--out", "--seed", "--duration-s", "--mapping", "--keep-session", "--no-progress", "--full", "--model",
           "--focal-length-mm", "--position-sigma", "--near-mm", "--far-mm", "--reference-mm", "--calibration",
           "--roi", "--method", "--align", "--max-difference-s", "--json", "--strict-timestamps", "--trajectory",
           "--module", "--dff-method", "--synthetic-focus", "--max-frames", "--frame", "--points", "--follow", "-v",
           "--help", "-h", "--bogus"]
VALUES = ["-1", "0", "1", "1e9", "nan", "inf", "-inf", "1e-320", "", " ", "x", "hyperbolic", "two-point", "n900",
          "sim3", "batch", "af-lock", "1,2,3,4", "1,2,3", "a,b,c,d", "=", "--", "-", "true", "\x00", "\u0663",
          "missing.txt", "garbage.txt", "folder", "folder/inner", "garbage.txt/x", "slamscale-report", "orbit"]
SAFE_TEXT = st.text(alphabet="abcXYZ019-_.,= ", max_size=8).filter(lambda t: ".." not in t)
TOKEN = st.one_of(st.sampled_from(COMMANDS), st.sampled_from(OPTIONS), st.sampled_from(VALUES), SAFE_TEXT,
                  st.builds(lambda o, v: f"{o}={v}", st.sampled_from(OPTIONS), st.sampled_from(VALUES)))


class WorkReached(Exception):
    """The command passed every check and began its real work."""


def _reached(*_a, **_k):
    raise WorkReached


@settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", 150)), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(argv=st.one_of(st.lists(TOKEN, max_size=8),
                      st.builds(lambda c, rest: [c] + rest, st.sampled_from(COMMANDS), st.lists(TOKEN, max_size=7))))
def test_any_command_line(tmp_path, monkeypatch, capsys, argv):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "garbage.txt").write_bytes(b"\x00\xff not a trajectory, a CSV or a calibration\n1 2 3\n")
    (tmp_path / "folder").mkdir(exist_ok=True)
    for target in ("slamscale.session_sim.simulate_session", "tracker.pipeline.run_pipeline",
                   "slamscale.dff_experiment.run_dff_experiment"):
        monkeypatch.setattr(target, _reached)
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        code = exc.code
    except WorkReached:
        code = None
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    if code not in (0, None):
        lines = [line for line in err.splitlines() if line.strip()]
        if not lines:  # `slamscale` without a command prints its help
            assert "usage: slamscale" in out
            return
        assert len(lines) == 1, err
        assert lines[0].startswith("slamscale"), lines[0]
