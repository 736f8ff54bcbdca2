"""Where the map search puts the points it finds, against where they really are: the rendered depth and the true
poses of a rendered session, for the ORB matcher and the warped-patch matcher (``tracker.map_search``,
``tracker.patch_search``).

    python -m benchmarks.map_search_accuracy [--session DIR] [--frames 900] [--out ...]

A point's true pixel in a frame: its pixel in the keyframe its descriptor / patch comes from, lifted by that frame's
rendered depth and moved by the true poses (points on a depth edge, where the depth at the pixel is ambiguous, are
left out). A find is a point matched to a live track or to a new feature; its error is the distance from that
feature's pixel to the point's true pixel. The same measure on the points KLT tracks (the control) says how exact
the measure is. iSAM2, deterministic, one DFF reading. Writes benchmarks/results/map_search_accuracy.json.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from unittest import mock

import numpy as np

import tracker.tracker as tracker_module
from benchmarks.long_session import DEFAULT_SESSIONS, machine
from slamscale.io_utils import write_json_atomic
from slamscale.sequences import read_session
from tracker.keyframe_index import KeyframeIndex
from tracker.local_mapping import LocalMappingConfig
from tracker.map_search import SearchMatcher
from tracker.mapping_worker import MappingSpec, SynchronousMapping
from tracker.tracker import Tracker, TrackerConfig

OUT = Path(__file__).resolve().parent / "results" / "map_search_accuracy.json"
PATCH = dict(matcher=SearchMatcher.PATCH, max_view_angle_deg=60.0, max_depth_ratio=2.0)


def true_world_from_cam(seq) -> np.ndarray:
    """(len(seq), 4, 4): each frame's true world_from_cam (the ground-truth pose at or after its timestamp)."""
    gt = seq.groundtruth
    return np.asarray(gt.world_from_cam())[
        np.clip(np.searchsorted(gt.timestamps_s, seq.timestamps_s - 1e-6), 0, len(gt.timestamps_s) - 1)]


def lifted(depth_m: np.ndarray, world_from_cam: np.ndarray, K: np.ndarray, px) -> np.ndarray | None:
    """The world point (3,) a frame sees at pixel ``px`` by its rendered depth and true pose; None off the image,
    without a depth, or on a depth edge (the 3 x 3 depths around it differ by more than 2 %: ambiguous)."""
    h, w = depth_m.shape[:2]
    iu, iv = int(round(float(px[0]))), int(round(float(px[1])))
    if not (0 <= iu < w and 0 <= iv < h):
        return None
    z = float(depth_m[iv, iu])
    if not np.isfinite(z) or z <= 0 or np.ptp(depth_m[max(iv - 1, 0):iv + 2, max(iu - 1, 0):iu + 2]) > 0.02 * z:
        return None
    return (world_from_cam @ np.r_[np.linalg.solve(K, np.r_[px[0], px[1], 1.0]) * z, 1.0])[:3]


def find_errors(seq, search: dict, max_frames: int | None = None,
                tracked_per_search: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """(errors of the finds (px), errors of up to ``tracked_per_search`` tracked map points at each search, the
    control) of the tracker with the map search on (``MapSearchConfig`` fields ``search``) and iSAM2 mapping over
    ``seq`` (a rendered session: depth maps and ground truth)."""
    world_from_cam = true_world_from_cam(seq)
    K = seq.camera.K
    centre: dict[int, np.ndarray] = {}
    finds: list[float] = []
    tracked: list[float] = []
    add, search_map, classify = KeyframeIndex.add, Tracker._search_map, tracker_module.classify_matches
    seen: dict = {}

    def indexed(self, kf, image, ids, px):
        add(self, kf, image, ids, px)
        ids = np.asarray(ids)
        got = self.point_descriptors(ids)[1] == kf
        centre.update(zip(ids[got].tolist(), np.asarray(px).reshape(-1, 2)[got]))

    def classified(point_ids, projected_px, rows, cols, track_ids, *args):
        seen["matches"] = (np.asarray(point_ids)[rows], np.asarray(cols), len(track_ids))
        return classify(point_ids, projected_px, rows, cols, track_ids, *args)

    def true_error(tracker, pid: int, px) -> float:
        if pid not in centre:
            return np.nan
        kf = int(tracker._index.point_descriptors(np.array([pid]))[1][0])
        frame_k = tracker.map.keyframe_time(kf)[0]
        X = lifted(seq.depth_m(frame_k), world_from_cam[frame_k], K, centre[pid])
        if X is None:
            return np.nan
        pc = (np.linalg.inv(world_from_cam[tracker._frame_index]) @ np.r_[X, 1.0])[:3]
        return float(np.hypot(*((K @ pc)[:2] / pc[2] - np.asarray(px))))

    def searched(self, img, pose, band):
        seen.pop("matches", None)
        before = self._tracks
        search_map(self, img, pose, band)
        if "matches" not in seen:
            return
        ids, cols, n_tracks = seen["matches"]
        for pid, col in zip(ids.tolist(), cols.tolist()):
            if col < n_tracks:
                finds.append(true_error(self, pid, before.px[col]))
        for pid, px in zip(self._tracks.track_id[n_tracks:].tolist(), self._tracks.px[n_tracks:]):
            finds.append(true_error(self, pid, px))  # the new features, as the tracks they became
        mapped = np.flatnonzero(self.map.is_point(before.track_id))[:tracked_per_search]
        tracked.extend(true_error(self, int(before.track_id[q]), before.px[q]) for q in mapped)

    config = TrackerConfig()
    config = replace(config, map_search=replace(config.map_search, enabled=True, **search))
    camera = seq.camera.without_distortion()
    with mock.patch.object(KeyframeIndex, "add", indexed), mock.patch.object(Tracker, "_search_map", searched), \
            mock.patch.object(tracker_module, "classify_matches", classified):
        tracker = Tracker(camera, config, SynchronousMapping(MappingSpec(camera, LocalMappingConfig())))
        for i in range(len(seq) if max_frames is None else min(len(seq), max_frames)):
            tracker.process(seq.image(i), float(seq.timestamps_s[i]))
        tracker.finish()
    finds_a, tracked_a = np.asarray(finds), np.asarray(tracked)
    return finds_a[np.isfinite(finds_a)], tracked_a[np.isfinite(tracked_a)]


def _summary(errors: np.ndarray) -> dict:
    return {"n": int(len(errors)), "median_px": float(np.median(errors)),
            "p90_px": float(np.percentile(errors, 90)), "within_1_5_px": float(np.mean(errors <= 1.5)),
            "within_3_px": float(np.mean(errors <= 3.0))}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=DEFAULT_SESSIONS / "long60")
    ap.add_argument("--frames", type=int, default=900)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    seq = read_session(args.session)
    result = {"benchmark": "map_search_accuracy", "machine": machine(), "session": args.session.name,
              "frames": args.frames}
    for name, search in (("orb", {}), ("patch", PATCH)):
        finds, tracked = find_errors(seq, search, args.frames)
        result[name] = {"finds": _summary(finds), "tracked_control": _summary(tracked)}
        f, t = result[name]["finds"], result[name]["tracked_control"]
        print(f"{name:5s}  {f['n']:6d} finds: median {f['median_px']:.2f} px, p90 {f['p90_px']:.2f}, within 1.5 px "
              f"{100 * f['within_1_5_px']:.0f} %, within 3 px {100 * f['within_3_px']:.0f} %   (tracked points: "
              f"median {t['median_px']:.2f} px, within 1.5 px {100 * t['within_1_5_px']:.0f} %)", flush=True)
    write_json_atomic(args.out, result)
    return result


if __name__ == "__main__":
    main()
