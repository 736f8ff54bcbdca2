"""Time every focus-measure operator single-threaded on a 640x480 grey uint8 frame and on a 640x480 ROI of a
2576x1936 full-resolution frame; write benchmarks/results/focus_speed.json.

Run from the repository root: ``python -m benchmarks.focus_speed [--runs 200]``. The machine may be shared:
the 1-minute load average before and after the run is recorded beside the numbers.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import time
from pathlib import Path

import cv2
import numpy as np

from slamscale.focus import DEFAULT_FOCUS_MEASURE, FOCUS_MEASURES, Roi
from slamscale.io_utils import write_json_atomic

logger = logging.getLogger("benchmarks.focus_speed")
RESULT_PATH = Path(__file__).resolve().parent / "results" / "focus_speed.json"
BUDGET_MS = 1.0


def textured_frame(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A seeded band-limited random texture, grey uint8 (H, W)."""
    rng = np.random.default_rng(seed)
    small = (rng.random((height // 3, width // 3)) * 255).astype(np.float32)
    big = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    return np.clip(big, 0, 255).astype(np.uint8)


def time_ms(func, image, roi, runs: int, warmup: int = 10) -> dict[str, float]:
    for _ in range(warmup):
        func(image, roi)
    samples = np.empty(runs)
    for i in range(runs):
        start = time.perf_counter()
        func(image, roi)
        samples[i] = time.perf_counter() - start
    samples *= 1e3
    return {"median_ms": round(float(np.median(samples)), 4), "p95_ms": round(float(np.percentile(samples, 95)), 4)}


def main(runs: int = 200, out_path: Path = RESULT_PATH) -> dict:
    cv2.setNumThreads(1)
    load_before = os.getloadavg()[0]
    vga = textured_frame(640, 480)
    full = textured_frame(2576, 1936, seed=1)
    full_roi = Roi((2576 - 640) // 2, (1936 - 480) // 2, 640, 480)  # a centred AF window
    cases = {
        "vga_640x480": (vga, None),
        "fullres_2576x1936_roi_640x480": (full, full_roi),
    }
    results: dict[str, dict] = {}
    for case, (image, roi) in cases.items():
        results[case] = {}
        for name, func in FOCUS_MEASURES.items():
            results[case][name] = time_ms(func, image, roi, runs)
            logger.info("%s %-24s median %.3f ms  p95 %.3f ms", case, name,
                        results[case][name]["median_ms"], results[case][name]["p95_ms"])
    default_ms = results["vga_640x480"][DEFAULT_FOCUS_MEASURE]["median_ms"]
    report = {
        "operators": results["vga_640x480"],
        "fullres_roi": results["fullres_2576x1936_roi_640x480"],
        "default": DEFAULT_FOCUS_MEASURE,
        "default_median_ms": default_ms,
        "budget_ms": BUDGET_MS,
        "default_meets_budget": bool(default_ms <= BUDGET_MS),
        "runs": runs,
        "threads": 1,
        "load_average_1min": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)},
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
    }
    write_json_atomic(out_path, report)
    logger.info("default %s: %.3f ms median (budget %.1f ms) -> %s", DEFAULT_FOCUS_MEASURE, default_ms, BUDGET_MS,
                "meets" if report["default_meets_budget"] else "MISSES")
    return report


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200, help="timed runs per operator (median, p95)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    main(args.runs)
