"""Make the small example data the README's "Try it" commands run on, from the simulator (nothing here is real data
and nothing is copied from ../shared):

- ``session/``: a 3 s simulated hand-held AR session (Nokia N900 camera model, 320x240, per-unit calibration with
  actuator compensation, ground truth), its frames stored as ``video.mp4`` (the session format's video option) to
  stay small;
- ``sweep_080 ... sweep_400/`` and ``sweeps.csv``: focus sweeps of a simulated manual-focus webcam
  (:class:`slamscale.sim.fake_uvc.FakeUvcCamera`, focus 0..255 step 15) at poster distances of 80, 120, 200 and
  400 mm, recorded by the same code as ``slamscale sweep``; ``sweep_150/``: one more at 150 mm to measure;
- ``samples.csv``: ``distance_mm,lens_position`` calibration samples (the sub-step peaks of such sweeps at eight
  distances).

    python docs/examples/data/generate.py      # rewrites the folder's data (deterministic seeds)
"""

from __future__ import annotations

import csv
import json
import shutil
import tempfile
from pathlib import Path

import cv2

from slamscale.sequences import read_session
from slamscale.sim.fake_uvc import FakeUvcCamera
from slamscale.session_sim import SessionSimConfig, simulate_session
from slamscale.sweep import analyse_sweep
from slamscale.sweep_capture import SweepCaptureConfig, capture_sweep
from slamscale.sweep_io import read_sweep_dir

HERE = Path(__file__).resolve().parent
SWEEP = SweepCaptureConfig(focus_min=0, focus_max=255, step=15, settle_s=0.1)
CAMERA = dict(size_px=(128, 96), lens_settle_s=0.1)
CALIBRATION_SWEEPS_MM = (80, 120, 200, 400)
SAMPLE_DISTANCES_MM = (70, 90, 110, 140, 180, 240, 320, 450)


def sweep(out: Path, distance_mm: float, seed: int) -> Path:
    camera = FakeUvcCamera(distance_mm, seed=seed, **CAMERA)
    with tempfile.TemporaryDirectory() as tmp:
        capture_sweep(camera, Path(tmp) / "s", SWEEP, clock=camera.clock)
        recording = read_sweep_dir(Path(tmp) / "s")
        out.mkdir()
        rows = ["image,lens_position"]
        for k, (frame, p) in enumerate(zip(recording.frames, recording.lens_positions)):
            cv2.imwrite(str(out / f"frame_{k:02d}.png"), frame)  # grey: the sweep reads grey anyway
            rows.append(f"frame_{k:02d}.png,{p:g}")
        (out / "sweep.csv").write_text("\n".join(rows) + "\n")
    return out


def session(out: Path) -> None:
    """Simulate, then store the frames as video.mp4 (session.json "video"; frames.csv "image" = frame number)."""
    with tempfile.TemporaryDirectory() as tmp:
        simulate_session(Path(tmp) / "s", duration_s=3.0, seed=0,
                         config=SessionSimConfig(image_width_px=320, save_depth=False))
        seq = read_session(Path(tmp) / "s")
        shutil.copytree(Path(tmp) / "s", out, ignore=shutil.ignore_patterns("images"))
        writer = cv2.VideoWriter(str(out / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, seq.camera.size)
        for i in range(len(seq)):
            writer.write(seq.image(i, grey=False, undistort=False))
        writer.release()
    with open(out / "frames.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    for row in rows[1:]:
        row[2] = row[0]
    with open(out / "frames.csv", "w", newline="") as fh:
        csv.writer(fh, lineterminator="\n").writerows(rows)
    meta = json.loads((out / "session.json").read_text())
    meta["video"] = "video.mp4"
    (out / "session.json").write_text(json.dumps(meta, indent=2) + "\n")


def main() -> None:
    for old in [HERE / "session", *HERE.glob("sweep_*"), HERE / "samples.csv", HERE / "sweeps.csv"]:
        if old.is_dir():
            shutil.rmtree(old)
        elif old.exists():
            old.unlink()
    session(HERE / "session")
    rows = ["distance_mm,sweep_dir"]
    for k, d in enumerate(CALIBRATION_SWEEPS_MM):
        sweep(HERE / f"sweep_{d:03d}", d, seed=10 + k)
        rows.append(f"{d},sweep_{d:03d}")
    (HERE / "sweeps.csv").write_text("\n".join(rows) + "\n")
    sweep(HERE / "sweep_150", 150, seed=20)
    samples = ["distance_mm,lens_position"]
    with tempfile.TemporaryDirectory() as tmp:
        for k, d in enumerate(SAMPLE_DISTANCES_MM):
            recording = read_sweep_dir(sweep(Path(tmp) / f"s{k}", d, seed=30 + k))
            peak = analyse_sweep(recording.frames, recording.lens_positions)
            if peak.ok:
                samples.append(f"{d},{peak.peak_position:.2f}")
    (HERE / "samples.csv").write_text("\n".join(samples) + "\n")


if __name__ == "__main__":
    main()
