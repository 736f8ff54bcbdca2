"""Tracker speed and accuracy on the 37 real TUM fr1/xyz frames, with its mapping (iSAM2) in a worker process,
in the deterministic mode and without optimisation, next to pycolmap's incremental SfM as a batch peer.

Run from the repository root: ``python -m benchmarks.tracking_speed [--repeats 3] [--no-colmap]``.
Writes benchmarks/results/tracking_speed.json. Single-threaded OpenCV (cv2.setNumThreads(1)); pycolmap is run with
num_threads=1 too. Frames are undistorted before timing (undistortion is not part of the tracker).
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from slamscale.io_utils import write_json_atomic
from slamscale.evaluation import align, matched
from slamscale.focus import Roi
from slamscale.geometry import invert_rigid
from slamscale.sequences import read_tum_rgbd
from slamscale.trajectory import Trajectory
from tracker.local_mapping import BackendKind, DffContext, LocalMappingConfig
from tracker.mapping_worker import MappingMode, MappingSpec, open_mapping
from tracker.tracker import Tracker, TrackerState
from tracker.two_view import InitStatus

logger = logging.getLogger(__name__)
REPO = Path(__file__).resolve().parent.parent
DATA = REPO.parent / "shared" / "data" / "tum_fr1_xyz_37"


def load_frames(folder: Path):
    """(undistorted camera, [(timestamp_s, undistorted grey frame)], ground truth Trajectory)."""
    seq = read_tum_rgbd(folder)
    frames = [(float(seq.timestamps_s[i]), seq.image(i, grey=True, undistort=True)) for i in range(len(seq))]
    return seq.camera.without_distortion(), frames, seq.groundtruth


def ate_sim3(gt: Trajectory, timestamps_s, cam_from_world) -> tuple[float, float, int]:
    """(ATE RMSE in metres after Sim(3) alignment, the scale, matched poses) within 10 ms."""
    est = Trajectory.from_matrices(np.asarray(timestamps_s), invert_rigid(np.asarray(cam_from_world)))
    gt_m, est_m = matched(gt, est, 0.01)
    a = align(gt_m, est_m, "sim3")
    err = a.apply(est_m).positions_m - gt_m.positions_m
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1)))), float(a.scale), len(gt_m)


def run_tracker(folder: Path, repeats: int, mode: MappingMode, backend: BackendKind = BackendKind.INCREMENTAL) -> dict:
    """The tracker with its mapping (``backend`` on the LocalMapping defaults) in ``mode``: per-frame latency of
    ``Tracker.process`` (deterministic: each keyframe mapped inside it; parallel: mapping in the worker process).
    ``BackendKind.NONE``: no optimisation (the tracker's own poses and the mapper's triangulations, as the first
    round measured it)."""
    cam, frames, gt = load_frames(folder)
    times, cpu, out = [], [], {}
    for rep in range(repeats):
        cv2.setRNGSeed(0)
        spec = MappingSpec(cam, LocalMappingConfig(backend=backend), DffContext(cam, Roi(240, 180, 160, 120)))
        tracker = Tracker(cam, mapping=open_mapping(mode, spec))
        results = []
        try:
            for t, img in frames:
                r = tracker.process(img, t)
                times.append(r.timing_ms)
                cpu.append(r.cpu_ms)
                results.append(r)
            tracker.finish()
        finally:
            tracker.close()
        if rep == 0:
            ts, poses = tracker.trajectory()
            rmse, scale, n_eval = ate_sim3(gt, ts, poses)
            init = [r.frame_index for r in results if r.init_status is InitStatus.OK]
            out = dict(
                init_frame=init[0] if init else None,
                frames_tracking_after_init=sum(r.state is TrackerState.TRACKING for r in results[init[0]:])
                if init else 0,
                frames_after_init=len(results) - init[0] if init else 0,
                n_poses_evaluated=n_eval, ate_rmse_m=rmse, sim3_scale_m_per_unit=scale,
                n_keyframes=len(tracker.map.keyframe_ids), n_points=tracker.map.n_points,
                per_frame_ms_run0=[round(r.timing_ms, 2) for r in results],
                per_frame_state_run0=[r.state.value for r in results],
                keyframe_frames_run0=[r.frame_index for r in results if r.keyframe_created],
            )
    a, c = np.array(times), np.array(cpu)
    out.update(mapping_mode=mode.value, backend=backend.value, repeats=repeats, median_ms=float(np.median(a)),
               p95_ms=float(np.percentile(a, 95)), max_ms=float(a.max()), mean_ms=float(a.mean()),
               cpu_median_ms=float(np.median(c)), cpu_p95_ms=float(np.percentile(c, 95)), target_median_ms=15.0)
    return out


def run_pycolmap(folder: Path) -> dict:
    import pycolmap

    cam, frames, gt = load_frames(folder)  # the same undistorted frames the tracker sees
    names = [f"{i:06d}.png" for i in range(len(frames))]
    ts_by_name = {name: t for name, (t, _) in zip(names, frames)}
    with tempfile.TemporaryDirectory() as tmp:
        image_dir = Path(tmp) / "images"
        image_dir.mkdir()
        for name, (_, img) in zip(names, frames):
            cv2.imwrite(str(image_dir / name), img)
        db = Path(tmp) / "database.db"
        # PINHOLE on undistorted frames: with FULL_OPENCV on the raw frames (k2 -0.95, k3 1.16) every initial pair
        # was discarded ("bad initial pair") and no model was built
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        reader.camera_params = ",".join(f"{v:.9g}" for v in (cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px))
        extract = pycolmap.FeatureExtractionOptions()
        extract.num_threads = 1
        match = pycolmap.FeatureMatchingOptions()
        match.num_threads = 1
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = 10
        mapping = pycolmap.IncrementalPipelineOptions()
        mapping.num_threads = 1
        mapping.ba_refine_focal_length = False
        mapping.ba_refine_principal_point = False
        mapping.ba_refine_extra_params = False
        # COLMAP's default 16 deg initial-pair angle is meant for wide-baseline photo collections; this 1.2 s clip
        # spans ~20 deg in total, so the default finds no initial pair at all. 4 deg is still 4x our tracker's.
        mapping.mapper.init_min_tri_angle = 4.0
        timing = {}
        t0 = time.perf_counter()
        pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=extract, device=pycolmap.Device.cpu)
        timing["extract_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        pycolmap.match_sequential(db, matching_options=match, pairing_options=pairing, device=pycolmap.Device.cpu)
        timing["match_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        recs = pycolmap.incremental_mapping(db, image_dir, Path(tmp) / "sparse", options=mapping)
        timing["mapping_s"] = time.perf_counter() - t0
    if not recs:
        return dict(timing, total_s=sum(timing.values()), status="no reconstruction")
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    ts, poses = [], []
    for img in rec.images.values():
        ts.append(ts_by_name[img.name])
        T = np.eye(4)
        T[:3, :] = img.cam_from_world().matrix()
        poses.append(T)
    order = np.argsort(ts)
    rmse, scale, n_eval = ate_sim3(gt, np.array(ts)[order], np.array(poses)[order])
    total = sum(timing.values())
    return dict(timing, total_s=total, per_frame_ms=total / len(names) * 1e3, n_registered=int(rec.num_reg_images()),
                n_points=int(rec.num_points3D()), n_models=len(recs), ate_rmse_m=rmse, sim3_scale=scale,
                pycolmap_version=pycolmap.__version__, num_threads=1, init_min_tri_angle_deg=4.0,
                timing_note="SIFT extraction + sequential matching + incremental mapping, CPU", status="ok")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-colmap", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    cv2.setNumThreads(1)
    result = dict(dataset=str(DATA.relative_to(REPO.parent)), image_size="640x480", opencv=cv2.__version__,
                  cv2_threads=1, tracker=run_tracker(DATA, args.repeats, MappingMode.PARALLEL),
                  tracker_deterministic=run_tracker(DATA, args.repeats, MappingMode.DETERMINISTIC),
                  tracker_without_optimisation=run_tracker(DATA, args.repeats, MappingMode.DETERMINISTIC,
                                                           BackendKind.NONE))
    if not args.no_colmap:
        result["pycolmap"] = run_pycolmap(DATA)
    out = REPO / "benchmarks" / "results" / "tracking_speed.json"
    write_json_atomic(out, result)
    t = result["tracker"]
    d = result["tracker_deterministic"]
    summary = (f"tracker with parallel mapping: median {t['median_ms']:.1f} ms, p95 {t['p95_ms']:.1f} ms, ATE "
               f"{t['ate_rmse_m'] * 1e3:.1f} mm, init at frame {t['init_frame']}; with deterministic mapping: median "
               f"{d['median_ms']:.1f} ms, p95 {d['p95_ms']:.1f} ms, ATE {d['ate_rmse_m'] * 1e3:.1f} mm; without "
               f"optimisation: ATE {result['tracker_without_optimisation']['ate_rmse_m'] * 1e3:.1f} mm")
    if "pycolmap" in result:
        c = result["pycolmap"]
        summary += f"; pycolmap: {c.get('total_s', 0):.1f} s total, ATE {c.get('ate_rmse_m', float('nan')) * 1e3:.1f} mm"
    logger.warning(summary)
    print(summary)  # noqa: T201 - a benchmark script's one line of output


if __name__ == "__main__":
    main()
