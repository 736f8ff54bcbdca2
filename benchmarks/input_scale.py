"""Large inputs: `slamscale calibrate` on 2e5 and 1e6 sample rows, `slamscale eval` on 1e5 and 1e6 poses at 33 kHz.

Run from the repository root: ``python -m benchmarks.input_scale [--skip-1e6]``. Each command runs in its own
process under ``/usr/bin/time -v`` (wall time and peak resident memory); writes benchmarks/results/input_scale.json.

Issue 10 measured before: calibrate 12 s on 2e5 rows and 339 s on 1e6 (monotonicity O(rows x distances)), eval 9.2 GB
on 1e5 poses at 33 kHz and OOM on 1e6 (every candidate pair listed). Targets: calibrate O(N log N); eval 1e6 x 1e6
poses under 1 GB.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from slamscale.io_utils import write_json_atomic

OUT = Path(__file__).resolve().parent / "results" / "input_scale.json"


def _timed(argv: list[str]) -> dict:
    """Wall time (s) and peak RSS (MB) of one `slamscale` run in a fresh process."""
    cmd = ["/usr/bin/time", "-v", sys.executable, "-c",
           "import sys; from slamscale.cli import main; sys.exit(main(sys.argv[1:]))", *argv]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = re.search(r"Elapsed \(wall clock\) time .*: (?:(\d+):)?(\d+):([\d.]+)", proc.stderr)
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr)
    h, m, s = (float(x) if x else 0.0 for x in wall.groups())
    return {"exit_code": proc.returncode, "wall_s": round(3600 * h + 60 * m + s, 2),
            "peak_rss_mb": round(int(rss.group(1)) / 1024, 1),
            "stderr_tail": [line for line in proc.stderr.splitlines() if not line.startswith("\t")][-2:]}


def _samples_csv(path: Path, n: int, rng) -> None:
    u = rng.uniform(60.0, 2000.0, n)  # continuous distances: n distinct ones, the old check's worst case
    m = 31746.0 / u + 227.0 + rng.normal(0.0, 0.5, n)
    np.savetxt(path, np.column_stack([u, m]), delimiter=",", header="distance_mm,lens_position", comments="",
               fmt="%.6f")


def _trajectory_pair(folder: Path, n: int, rng) -> tuple[Path, Path]:
    t = 1000.0 + np.arange(n) / 33000.0
    p = np.cumsum(rng.normal(0.0, 1e-4, (n, 3)), axis=0)
    q = Rotation.from_rotvec(np.cumsum(rng.normal(0.0, 1e-4, (n, 3)), axis=0)).as_quat()
    gt, est = folder / f"gt_{n}.txt", folder / f"est_{n}.txt"
    np.savetxt(gt, np.column_stack([t, p, q]), fmt="%.9f")
    np.savetxt(est, np.column_stack([t + 0.5 / 33000.0, 0.8 * p + rng.normal(0.0, 1e-4, (n, 3)), q]), fmt="%.9f")
    return gt, est


def main(sizes: tuple[int, ...]) -> dict:
    rng = np.random.default_rng(0)
    rows: dict = {"calibrate": [], "eval": []}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for n in (2 * sizes[0], sizes[-1]):
            csv = folder / f"samples_{n}.csv"
            _samples_csv(csv, n, rng)
            row = {"rows": n, **_timed(["calibrate", str(csv), "--model", "hyperbolic", "--position-sigma", "0.5",
                                        "--out", str(folder / f"cal_{n}.json")])}
            rows["calibrate"].append(row)
            print("calibrate", row)
        for n in sizes:
            gt, est = _trajectory_pair(folder, n, rng)
            row = {"poses": n, "rate_hz": 33000, **_timed(["eval", str(gt), str(est)])}
            rows["eval"].append(row)
            print("eval", row)
    write_json_atomic(OUT, rows)
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-1e6", action="store_true", help="only the 1e5-pose / 2e5-row sizes")
    args = parser.parse_args()
    main((100_000,) if args.skip_1e6 else (100_000, 1_000_000))
