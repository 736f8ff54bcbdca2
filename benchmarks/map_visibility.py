"""How many of a map's keyframes could see each map point, against how many it is observed in: the ceiling of
"observations per map point" on a rendered session (issue 14 asks for 2x the tracker's count without the map search).

    python -m benchmarks.map_visibility [--session DIR] [--frames N] [--out ...]

The tracker (iSAM2, deterministic, one DFF reading) runs over the session without the map search, with ORB and with
warped patches (``benchmarks.map_search_accuracy.PATCH``), and without the search but with the mapper's re-find
(``tracker.refind``); its keyframe messages say which points each keyframe observes (late observations of the
search's trace back included; the re-find's finds, and the pixels of the candidates it relabelled, added). A point's true position: its pixel in the first
keyframe that observes it, lifted by that frame's rendered depth with the true pose (points on a depth edge are left
out). A keyframe can see it when, with its true pose, the point projects at least ``BORDER_PX`` inside the image, in
front of the camera, and the rendered depth there is within 2 % of the point's (not occluded); "within the gates"
adds the map search's own limits: at most 60 degrees between the two viewing rays, depth ratio at most 2; "from its
first observation on" counts only the keyframes from the one that first observes it (the search does not add
observations to older keyframes; PTAM's mapper, and the re-find, do). The
control: the share of observations whose keyframe the test says can see the point (should be ~1). Writes
benchmarks/results/map_visibility.json.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from unittest import mock

import numpy as np

from benchmarks.long_session import DEFAULT_SESSIONS, machine
from benchmarks.map_search_accuracy import PATCH, lifted, true_world_from_cam
from slamscale.io_utils import write_json_atomic
from slamscale.sequences import read_session
from tracker.local_mapping import LocalMapping, LocalMappingConfig
from tracker.mapping_worker import MappingSpec, SynchronousMapping
from tracker.refind import RefindConfig
from tracker.tracker import Tracker, TrackerConfig

OUT = Path(__file__).resolve().parent / "results" / "map_visibility.json"
BORDER_PX = 10.0
DEPTH_TOLERANCE = 0.02
MAX_VIEW_ANGLE_DEG = 60.0
MAX_DEPTH_RATIO = 2.0


def keyframe_observations(seq, search: dict | None, max_frames: int | None = None,
                          refind: bool = False) -> tuple[dict, set]:
    """({keyframe id: (frame index, point ids (N,), pixels (N, 2))}, the ids that became map points) of the tracker
    over ``seq`` with the map search off (``search`` None) or on with ``MapSearchConfig`` fields ``search``; with
    ``refind``, the mapper's re-find on (``tracker.refind``), its finds and the pixels of the candidates it relabelled
    as old points added to the keyframes' observations."""
    observed: dict[int, list] = {}
    send = Tracker._send
    find, relabel = LocalMapping._find, LocalMapping._relabel_candidates

    def add(kf, ids, px):
        if kf in observed and len(ids):
            entry = observed[kf]
            new = ~np.isin(ids, entry[1])
            entry[1] = np.concatenate([entry[1], np.asarray(ids, np.int64)[new]])
            entry[2] = np.vstack([entry[2], np.asarray(px, float).reshape(-1, 2)[new]])

    def found(self, ids, X, target, source, source_px):
        rows, px = find(self, ids, X, target, source, source_px)
        for k in np.unique(np.asarray(target)[rows]).tolist():
            sel = np.asarray(target)[rows] == k
            add(k, np.asarray(ids)[rows][sel], px[sel])
        return rows, px

    def relabelled(self, kf, *args):
        before = {c: list(obs) for c, obs in self._candidates.items()}
        relabel(self, kf, *args)
        for c, obs in before.items():
            if c not in self._candidates and c in self._alias:
                for k, x, y in obs:
                    add(k, np.array([self._alias[c]]), np.array([[x, y]]))

    def sent(self, kf, frame_index, ts, ref, rel, track_ids, points_px, *args, late=None, **kwargs):
        observed[kf] = [frame_index, np.asarray(track_ids, np.int64).copy(), np.asarray(points_px, float).copy()]
        if late is not None and late[0] in observed:
            entry = observed[late[0]]
            entry[1] = np.concatenate([entry[1], np.asarray(late[1], np.int64)])
            entry[2] = np.vstack([entry[2], np.asarray(late[2], float).reshape(-1, 2)])
        return send(self, kf, frame_index, ts, ref, rel, track_ids, points_px, *args, late=late, **kwargs)

    config = TrackerConfig()
    if search is not None:
        config = replace(config, map_search=replace(config.map_search, enabled=True, **search))
    camera = seq.camera.without_distortion()
    mapping = LocalMappingConfig(refind=RefindConfig(enabled=refind))
    with mock.patch.object(Tracker, "_send", sent), mock.patch.object(LocalMapping, "_find", found), \
            mock.patch.object(LocalMapping, "_relabel_candidates", relabelled):
        tracker = Tracker(camera, config, SynchronousMapping(MappingSpec(camera, mapping)))
        for i in range(len(seq) if max_frames is None else min(len(seq), max_frames)):
            tracker.process(seq.image(i), float(seq.timestamps_s[i]))
        tracker.finish()
    ids = np.unique(np.concatenate([o[1] for o in observed.values()])) if observed else np.zeros(0, np.int64)
    return {kf: (int(f), i, p) for kf, (f, i, p) in observed.items()}, set(ids[tracker.map.was_point(ids)].tolist())


def visibility(seq, observed: dict, points: set) -> dict:
    """Per map point: keyframes observing it, keyframes that can see it (all, within the gates), and the control."""
    world_from_cam = true_world_from_cam(seq)
    K = seq.camera.K
    w, h = seq.camera.width_px, seq.camera.height_px
    kfs = sorted(observed)
    frames = np.array([observed[k][0] for k in kfs])
    depths = {int(f): seq.depth_m(int(f)) for f in frames}
    first: dict[int, tuple[int, np.ndarray]] = {}  # point -> (frame of its first observing keyframe, pixel)
    n_observed: dict[int, int] = {}
    for k in kfs:
        f, ids, px = observed[k]
        for pid, p in zip(ids.tolist(), px):
            if pid in points:
                first.setdefault(pid, (f, p))
                n_observed[pid] = n_observed.get(pid, 0) + 1
    pids, X, origin, first_frame = [], [], [], []
    for pid, (f, p) in first.items():
        x = lifted(depths[f], world_from_cam[f], K, p)
        if x is None:
            continue
        pids.append(pid)
        X.append(x)
        origin.append(world_from_cam[f][:3, 3])
        first_frame.append(f)
    pids_a, X_a, origin_a = np.array(pids), np.array(X).reshape(-1, 3), np.array(origin).reshape(-1, 3)
    first_depth = np.linalg.norm(X_a - origin_a, axis=1)
    first_frame_a = np.array(first_frame)
    can_see = np.zeros(len(pids_a), np.int64)
    can_see_later = np.zeros(len(pids_a), np.int64)  # from the keyframe that first observes the point on
    can_see_gated_later = np.zeros(len(pids_a), np.int64)
    can_see_gated = np.zeros(len(pids_a), np.int64)
    seen_ok, seen_all = 0, 0
    row = {pid: i for i, pid in enumerate(pids_a.tolist())}
    for k, f in zip(kfs, frames):
        cam_from_world = np.linalg.inv(world_from_cam[f])
        pc = X_a @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        z = pc[:, 2]
        uv = (pc @ K.T)[:, :2] / np.where(z > 0, z, np.nan)[:, None]
        inside = (z > 0) & (uv[:, 0] >= BORDER_PX) & (uv[:, 0] < w - BORDER_PX) & (uv[:, 1] >= BORDER_PX) & \
            (uv[:, 1] < h - BORDER_PX)
        vis = np.zeros(len(pids_a), bool)
        q = np.flatnonzero(inside)
        iu, iv = (np.round(uv[q, c]).astype(int).clip(0, n - 1) for c, n in ((0, w), (1, h)))
        d_at = depths[int(f)][iv, iu]
        vis[q] = np.abs(d_at - z[q]) <= DEPTH_TOLERANCE * z[q]
        centre = world_from_cam[f][:3, 3]
        ray_a, ray_b = X_a - origin_a, X_a - centre
        cos = np.einsum("ij,ij->i", ray_a, ray_b) / (np.linalg.norm(ray_a, axis=1) * np.linalg.norm(ray_b, axis=1))
        ratio = np.linalg.norm(ray_b, axis=1) / first_depth
        gated = vis & (cos >= np.cos(np.radians(MAX_VIEW_ANGLE_DEG))) & (ratio <= MAX_DEPTH_RATIO) & \
            (ratio >= 1.0 / MAX_DEPTH_RATIO)
        can_see += vis
        can_see_later += vis & (f >= first_frame_a)
        can_see_gated_later += gated & (f >= first_frame_a)
        can_see_gated += gated
        for pid in observed[k][1].tolist():
            if pid in row:
                seen_all += 1
                seen_ok += bool(vis[row[pid]])
    n_obs = np.array([n_observed[p] for p in pids_a.tolist()])
    return {"keyframes": len(kfs), "map_points": len(points), "points_evaluated": int(len(pids_a)),
            "observed_per_point": float(n_obs.mean()), "can_see_per_point": float(can_see.mean()),
            "can_see_within_gates_per_point": float(can_see_gated.mean()),
            "can_see_from_first_observation_per_point": float(can_see_later.mean()),
            "can_see_within_gates_from_first_observation_per_point": float(can_see_gated_later.mean()),
            "observed_share_of_visible": float(n_obs.sum() / max(can_see.sum(), 1)),
            "observed_share_of_visible_within_gates": float(n_obs.sum() / max(can_see_gated.sum(), 1)),
            "control_observations_visible": float(seen_ok / max(seen_all, 1))}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=DEFAULT_SESSIONS / "long60")
    ap.add_argument("--frames", type=int, default=None, help="the first N frames (default: all)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    seq = read_session(args.session)
    result = {"benchmark": "map_visibility", "machine": machine(), "session": args.session.name,
              "frames": args.frames, "border_px": BORDER_PX, "depth_tolerance": DEPTH_TOLERANCE,
              "max_view_angle_deg": MAX_VIEW_ANGLE_DEG, "max_depth_ratio": MAX_DEPTH_RATIO, "runs": {}}
    for name, search, refind in (("off", None, False), ("orb", {}, False), ("patch", PATCH, False),
                                 ("refind", None, True)):
        r = visibility(seq, *keyframe_observations(seq, search, args.frames, refind))
        result["runs"][name] = r
        print(f"{name:5s} {r['keyframes']} keyframes, {r['map_points']} points: observed in "
              f"{r['observed_per_point']:.2f} keyframes, could be seen in {r['can_see_per_point']:.2f} "
              f"({r['can_see_within_gates_per_point']:.2f} within the gates, "
              f"{r['can_see_from_first_observation_per_point']:.2f} from its first observation on, "
              f"{r['can_see_within_gates_from_first_observation_per_point']:.2f} both); observations whose "
              f"keyframe can see the point {100 * r['control_observations_visible']:.1f} %", flush=True)
        write_json_atomic(args.out, result)
    return result


if __name__ == "__main__":
    main()
