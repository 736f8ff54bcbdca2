"""A mapper that falls behind, reproduced deterministically: does the tracker keep its map?

    python -m benchmarks.mapper_stall [--session DIR | --duration 300] [--period 60] [--length 20]
                                      [--frames N] [--out ...]

A live parallel mapper stops answering while it optimises (the iSAM2 rebuild after freezing old keyframes took
0.7 s on the rendered 300 s session played in real time, ``slamscale run --real-time``): the points of the
keyframes the tracker sends meanwhile come late, and at a fast motion into new ground the tracker runs out of
points. In the real-time runs this lost the map 3-4 times in 300 s. Here the mapper is the deterministic one and
its updates are held back from the tracker for ``--length`` frames every ``--period`` frames (``StalledMapping``):
the same stall at the same frames in every run, so that the tracker's ways back can be compared:

- ``follow``: the default (``TrackingConfig.follow_tracks_when_lost``: a lost tracker follows its tracks on and
  resumes from them once the late points arrive; the recent keyframes keep their candidate tracks);
- ``no-follow``: the same without following the tracks (re-localisation against the recent keyframes and the
  keyframe index only).

Per run: losses, lost frames, re-initialisations (maps set aside), how each loss ended, and the Sim(3) ATE of the
final map's trajectory. Writes benchmarks/results/mapper_stall.json.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.long_session import DEFAULT_SESSIONS, ensure_session, machine
from slamscale.evaluation import evaluate
from slamscale.geometry import invert_rigid
from slamscale.io_utils import write_json_atomic
from slamscale.sequences import read_session
from slamscale.trajectory import Trajectory
from tracker.local_mapping import LocalMappingConfig
from tracker.mapping_worker import MappingSpec, SynchronousMapping
from tracker.messages import MapUpdate
from tracker.tracker import Tracker, TrackerConfig, TrackerState

OUT = Path(__file__).resolve().parent / "results" / "mapper_stall.json"


class StalledMapping(SynchronousMapping):
    """The deterministic mapper, whose updates reach the tracker only outside the stalls: frames
    [k period, k period + length) for k >= 1 (``frame`` is set by the caller before each frame)."""

    def __init__(self, spec: MappingSpec, period: int, length: int) -> None:
        super().__init__(spec)
        self.period, self.length, self.frame = int(period), int(length), 0

    def stalled(self) -> bool:
        return self.frame >= self.period and self.frame % self.period < self.length

    def poll(self) -> list[MapUpdate]:
        return [] if self.stalled() else super().poll()

    def wait(self, timeout_s: float) -> list[MapUpdate]:
        return self.poll()


def run(seq, period: int, length: int, follow: bool, max_frames: int | None = None) -> dict:
    camera = seq.camera.without_distortion()
    config = TrackerConfig()
    config = replace(config, tracking=replace(config.tracking, follow_tracks_when_lost=follow))
    mapping = StalledMapping(MappingSpec(camera, LocalMappingConfig()), period, length)
    tracker = Tracker(camera, config, mapping)
    n = len(seq) if max_frames is None else min(len(seq), max_frames)
    states, ends = [], []
    t0 = time.perf_counter()
    for i in range(n):
        mapping.frame = i
        r = tracker.process(seq.image(i), float(seq.timestamps_s[i]))
        if states and states[-1] is TrackerState.LOST and r.state is not TrackerState.LOST:
            ends.append({"frame": i, "how": r.reason})
        states.append(r.state)
    tracker.finish()
    wall = time.perf_counter() - t0
    lost = np.array([s is TrackerState.LOST for s in states])
    losses = int(np.sum(lost[1:] & ~lost[:-1]) + lost[0])
    ts, cam_from_world = tracker.trajectory()
    ate = None
    if seq.groundtruth is not None and len(ts) > 2:
        ev = evaluate(seq.groundtruth, Trajectory.from_matrices(ts, invert_rigid(cam_from_world)), align="sim3")
        ate = float(ev.ate_m.rmse * 1e3)
    return {"follow": follow, "frames": n, "stalls": max(0, (n - 1) // period), "losses": losses,
            "lost_frames": int(lost.sum()), "reinitialisations": len(tracker.earlier_maps),
            "loss_ends": ends, "ate_sim3_mm_final_map": ate, "final_map_frames": int(len(ts)), "wall_s": wall}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=None, help="a rendered session (default: long{duration})")
    ap.add_argument("--duration", type=int, default=300)
    ap.add_argument("--sessions-dir", type=Path, default=DEFAULT_SESSIONS)
    ap.add_argument("--period", type=int, default=60, help="frames from one stall to the next")
    ap.add_argument("--length", type=int, default=20, help="frames of each stall")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    session = args.session or ensure_session(args.sessions_dir, args.duration)
    seq = read_session(session)
    runs = []
    for follow in (True, False):
        row = run(seq, args.period, args.length, follow, args.frames)
        runs.append(row)
        print(f"{'follow' if follow else 'no-follow':9s}: {row['stalls']} stalls of {args.length} frames, "
              f"{row['losses']} losses, {row['lost_frames']} lost frames, {row['reinitialisations']} "
              f"re-initialisations, final map ATE {row['ate_sim3_mm_final_map']} mm ({row['wall_s']:.0f} s)",
              flush=True)
    result = {"benchmark": "mapper_stall", "machine": machine(), "session": str(session), "period_frames": args.period,
              "length_frames": args.length, "runs": runs}
    write_json_atomic(args.out, result)
    return result


if __name__ == "__main__":
    main()
