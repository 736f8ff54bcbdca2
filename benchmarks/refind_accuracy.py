"""Where the mapper's re-find (``tracker.refind``) puts the points it finds, against where they really are, and what it
costs: the rendered depth and true poses of a rendered session.

    python -m benchmarks.refind_accuracy [--session DIR] [--frames N] [--out ...]

The tracker and mapper (iSAM2, deterministic, one DFF reading, the tracker's map search off) run over the session
with the re-find on. Each find's error is measured twice:

- against its *source*: the pixel it was looked for from (the point's earliest kept observation by the tracker),
  lifted by that frame's rendered depth and moved by the true poses into the keyframe it was found in: the search's
  own error (as ``benchmarks.map_search_accuracy`` measures the tracker's search);
- against the point's *first* observation (lifted the same way): where the point the map means is; the tracker's
  own later observations of the points, measured the same way, are the control (KLT drifts along a track).

Finds are *forward* (in a keyframe after the point's first observation) or *backward* (before it). Points on a depth
edge, where the rendered depth at the pixel is ambiguous, are left out. Also: the mapper's time in the re-find per
keyframe. Writes benchmarks/results/refind_accuracy.json.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path
from unittest import mock

import numpy as np

from benchmarks.long_session import DEFAULT_SESSIONS, machine
from benchmarks.map_search_accuracy import lifted, true_world_from_cam
from slamscale.io_utils import write_json_atomic
from slamscale.sequences import read_session
from tracker.local_mapping import LocalMapping, LocalMappingConfig
from tracker.mapping_worker import MappingSpec, SynchronousMapping
from tracker.refind import RefindConfig
from tracker.tracker import Tracker, TrackerConfig

OUT = Path(__file__).resolve().parent / "results" / "refind_accuracy.json"


def run(seq, max_frames: int | None = None, refind: RefindConfig = RefindConfig(enabled=True)) -> dict:
    """The tracker over ``seq`` with the re-find; returns its finds, the tracker's observations and the times."""
    finds: list[tuple[int, int, int, np.ndarray, np.ndarray]] = []  # (target kf, source kf, point, source px, px)
    first: dict[int, tuple[int, np.ndarray]] = {}  # track id -> (keyframe, pixel) of its first observation
    tracked: list[tuple[int, int, np.ndarray]] = []  # (keyframe, id, pixel) of the tracker's later observations
    frames: dict[int, int] = {}
    seconds = {"refind": 0.0}
    find, ingest = LocalMapping._find, LocalMapping._ingest
    forward, backward = LocalMapping._refind_forward, LocalMapping._refind_backward

    def recorded(self, ids, X, target, source, source_px):
        rows, px = find(self, ids, X, target, source, source_px)
        finds.extend(zip(np.asarray(target)[rows].tolist(), np.asarray(source)[rows].tolist(),
                         np.asarray(ids)[rows].tolist(), np.asarray(source_px)[rows], px))
        return rows, px

    def taken_in(self, msg, *args):
        kf = int(msg.keyframe_id)
        frames[kf] = int(msg.frame_index)
        for i, p in zip(np.asarray(msg.track_ids).tolist(), np.asarray(msg.points_px)):
            if i not in first:
                first[i] = (kf, p.copy())
            else:
                tracked.append((kf, i, p.copy()))
        return ingest(self, msg, *args)

    def timed(method):
        def wrapped(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                seconds["refind"] += time.perf_counter() - t0
        return wrapped

    camera = seq.camera.without_distortion()
    mapping = SynchronousMapping(MappingSpec(camera, LocalMappingConfig(refind=refind)))
    with mock.patch.object(LocalMapping, "_find", recorded), \
            mock.patch.object(LocalMapping, "_ingest", taken_in), \
            mock.patch.object(LocalMapping, "_refind_forward", timed(forward)), \
            mock.patch.object(LocalMapping, "_refind_backward", timed(backward)):
        tracker = Tracker(camera, TrackerConfig(), mapping)
        t0 = time.perf_counter()
        n = len(seq) if max_frames is None else min(len(seq), max_frames)
        for i in range(n):
            tracker.process(seq.image(i), float(seq.timestamps_s[i]))
        tracker.finish()
        wall = time.perf_counter() - t0
    return {"finds": finds, "first": first, "tracked": tracked, "frames": frames, "refind_s": seconds["refind"],
            "wall_s": wall, "stats": tracker.mapping_stats}


def _errors(seq, recorded: dict) -> dict[str, np.ndarray]:
    world_from_cam = true_world_from_cam(seq)
    K = seq.camera.K
    frames, first = recorded["frames"], recorded["first"]
    depth: dict[int, np.ndarray] = {}
    lifted_first: dict[int, np.ndarray | None] = {}

    def true_px(X, kf):
        cam_from_world = np.linalg.inv(world_from_cam[frames[kf]])
        pc = cam_from_world[:3, :3] @ X + cam_from_world[:3, 3]
        return (K @ pc)[:2] / pc[2]

    def lift(kf, px):
        f = frames[kf]
        if f not in depth:
            depth[f] = seq.depth_m(f)
        return lifted(depth[f], world_from_cam[f], K, np.asarray(px))

    def from_first(pid):
        if pid not in lifted_first:
            lifted_first[pid] = lift(*first[pid]) if pid in first else None
        return lifted_first[pid]

    out: dict[str, list[float]] = {k: [] for k in ("forward_vs_source", "backward_vs_source", "forward_vs_first",
                                                   "backward_vs_first", "tracker_vs_first")}
    for target, source, pid, source_px, px in recorded["finds"]:
        where = "forward" if pid in first and target > first[pid][0] else "backward"
        X = lift(source, source_px)
        if X is not None:
            out[f"{where}_vs_source"].append(float(np.hypot(*(true_px(X, target) - px))))
        X = from_first(pid)
        if X is not None:
            out[f"{where}_vs_first"].append(float(np.hypot(*(true_px(X, target) - px))))
    for kf, pid, px in recorded["tracked"][::5]:  # one in five: the control
        X = from_first(pid)
        if X is not None:
            out["tracker_vs_first"].append(float(np.hypot(*(true_px(X, kf) - px))))
    return {k: np.asarray(v) for k, v in out.items()}


def _describe(e: np.ndarray) -> dict:
    if len(e) == 0:
        return {"n": 0}
    return {"n": int(len(e)), "median_px": float(np.median(e)), "p90_px": float(np.percentile(e, 90)),
            "within_1_5_px": float(np.mean(e <= 1.5)), "within_3_px": float(np.mean(e <= 3.0)),
            "over_5_px": float(np.mean(e > 5.0))}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=DEFAULT_SESSIONS / "long60")
    ap.add_argument("--frames", type=int, default=None, help="the first N frames (default: all)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    seq = read_session(args.session)
    recorded = run(seq, args.frames)
    errors = _errors(seq, recorded)
    stats = recorded["stats"]
    keyframes = len(recorded["frames"])
    result = {"benchmark": "refind_accuracy", "machine": machine(), "session": args.session.name,
              "frames": args.frames, "config": asdict(RefindConfig(enabled=True)),
              "keyframes": keyframes, "finds": len(recorded["finds"]), "points_made": stats.points_made,
              "observations_per_point": stats.observations_per_point, "wall_s": recorded["wall_s"],
              "refind_s": recorded["refind_s"], "refind_ms_per_keyframe": 1000 * recorded["refind_s"] / max(keyframes, 1),
              "errors": {k: _describe(v) for k, v in errors.items()}}
    write_json_atomic(args.out, result)
    print(f"{keyframes} keyframes, {len(recorded['finds'])} finds, {stats.points_made} points, "
          f"{stats.observations_per_point:.2f} views per point; re-find {result['refind_ms_per_keyframe']:.0f} ms "
          f"per keyframe")
    for name, d in result["errors"].items():
        if d["n"]:
            print(f"  {name:19s} {d['n']:6d}: median {d['median_px']:.2f} px, p90 {d['p90_px']:.2f}, "
                  f"{100 * d['within_1_5_px']:.1f} % within 1.5 px, {100 * d['within_3_px']:.1f} % within 3 px")
    return result


if __name__ == "__main__":
    main()
