"""The rolling-shutter correction (``TrackerConfig.rolling_shutter_readout_s``) on the 37 real TUM fr1/xyz frames
(a Kinect v1: a CMOS colour camera with a rolling shutter, hand-held at ~0.36 m/s, 3-9 px of image motion per frame).

    python -m benchmarks.rolling_shutter [--readouts-ms 0 5 10 15 20 25 30 35 40] [--refind] [--out ...]

For each readout time, iSAM2 in deterministic mode: the median and RMS of the graph's reprojection errors at the end
(``reprojection_errors_px``: no ground truth) and the Sim(3) ATE against the ground truth; at the readout with the
smallest median reprojection error (the self-calibrated readout, chosen without ground truth), and at 0, batch and no
optimisation too. The readout chosen this way comes from the frames it is then evaluated on: an in-sample
calibration of one camera parameter, as a camera's intrinsics are calibrated, not a check on independent data.
``--refind``: with the mapper's re-find (``tracker.refind``; iSAM2 and batch, no run without optimisation). Writes benchmarks/results/rolling_shutter.json.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from benchmarks.long_session import machine
from benchmarks.tracking_speed import DATA, ate_sim3, load_frames
from slamscale.focus import Roi
from slamscale.io_utils import write_json_atomic
from tracker.local_mapping import BackendKind, DffContext, LocalMappingConfig
from tracker.mapping_worker import MappingMode, MappingSpec, open_mapping
from tracker.refind import RefindConfig
from tracker.tracker import Tracker, TrackerConfig
from tracker.two_view import InitStatus

OUT = Path(__file__).resolve().parent / "results" / "rolling_shutter.json"


def run_once(readout_s: float, backend: BackendKind, folder: Path = DATA, refind: bool = False) -> dict:
    cam, frames, gt = load_frames(folder)
    cv2.setRNGSeed(0)
    config = LocalMappingConfig(backend=backend, refind=RefindConfig(enabled=refind))
    mapping = open_mapping(MappingMode.DETERMINISTIC, MappingSpec(cam, config, DffContext(cam, Roi(240, 180, 160, 120))))
    tracker = Tracker(cam, replace(TrackerConfig(), rolling_shutter_readout_s=readout_s), mapping=mapping)
    try:
        results = [tracker.process(img, t) for t, img in frames]
        tracker.finish()
        errors = mapping.core.backend.reprojection_errors_px()
    finally:
        tracker.close()
    ts, poses = tracker.trajectory()
    rmse, _, n = ate_sim3(gt, ts, poses)
    init = [r.frame_index for r in results if r.init_status is InitStatus.OK]
    finite = errors[np.isfinite(errors)]
    return {"readout_ms": 1e3 * readout_s, "backend": backend.value, "refind": refind, "ate_sim3_mm": 1e3 * rmse,
            "poses_evaluated": n,
            "init_frame": init[0] if init else None, "observations": int(len(errors)),
            "reprojection_median_px": float(np.median(finite)) if len(finite) else None,
            "reprojection_rms_px": float(np.sqrt(np.mean(finite ** 2))) if len(finite) else None}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readouts-ms", type=float, nargs="+", default=[0, 5, 10, 15, 20, 25, 30, 35, 40])
    ap.add_argument("--refind", action="store_true", help="with the mapper's re-find (tracker.refind)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    rows = []
    for ms in args.readouts_ms:
        rows.append(run_once(ms / 1e3, BackendKind.INCREMENTAL, refind=args.refind))
        print(f"readout {ms:5.1f} ms  iSAM2  reprojection median {rows[-1]['reprojection_median_px']:.3f} px, rms "
              f"{rows[-1]['reprojection_rms_px']:.3f} px  ATE {rows[-1]['ate_sim3_mm']:.2f} mm "
              f"({rows[-1]['poses_evaluated']} poses, initialised at frame {rows[-1]['init_frame']})", flush=True)
    chosen = min(rows, key=lambda r: r["reprojection_median_px"])["readout_ms"]
    for ms in sorted({0.0, chosen}):
        for backend in (BackendKind.BATCH,) + (() if args.refind else (BackendKind.NONE,)):
            rows.append(run_once(ms / 1e3, backend, refind=args.refind))
            print(f"readout {ms:5.1f} ms  {backend.value:5s}  ATE {rows[-1]['ate_sim3_mm']:.2f} mm", flush=True)
    result = {"benchmark": "rolling_shutter", "machine": machine(), "data": str(DATA.name), "refind": args.refind,
              "self_calibrated_readout_ms": chosen,
              "runs": rows}
    write_json_atomic(args.out, result)
    print(f"self-calibrated readout (smallest median reprojection error): {chosen:.1f} ms")
    return result


if __name__ == "__main__":
    main()
