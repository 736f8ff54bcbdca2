"""The batch engine (slamscale.batch on Dask distributed): speed-up on benchmarks.scale_drift and per-task overhead.

    python -m benchmarks.batch_engine [--full | --sessions N] [--repeat R] [--workers 2]
                                      # writes benchmarks/results/batch_engine.json

1. The sessions of ``benchmarks.scale_drift`` (default: its quick mode, 2 sessions of 20 s; ``--full``: its 20
   sessions; ``--sessions N``: the first N of them), one after another in this process, then as tasks on a local
   Dask cluster of ``--workers`` processes, ``--repeat`` times alternately (so that a change of the machine's load
   hits both): wall times, speed-ups, and whether the results are identical (timing fields removed).
2. The engine's overhead: the local cluster's start-up, and the wall time per no-op task (after a warm-up) on the
   cluster and serially.

The machine is shared: other processes, some not visible from here, may run at the same time. So the 1-minute
load average is recorded with each timed part, and before each serial / dask pair a probe measures how many cores
this process actually gets: a fixed CPU-bound loop run alone, then once per worker in parallel processes
(``cores_available`` = workers x alone / parallel wall time; 2.0 on an idle 2-core machine). A speed-up cannot
exceed the cores available.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import time
from pathlib import Path

import numpy as np

from slamscale.batch import run_tasks, task_map
from slamscale.batch.engine import default_workers
from slamscale.io_utils import write_json_atomic

from benchmarks import scale_drift

OUT = Path(__file__).resolve().parent / "results" / "batch_engine.json"
TIMING_KEYS = {"wall_time_s", "update_time_s_at_timing_keyframe", "seconds"}


def noop(x):
    return x


def spin(n: int = 20_000_000) -> float:
    """A fixed amount of pure-Python work; returns its wall time."""
    start = time.perf_counter()
    total = 0
    for i in range(n):
        total += i & 7
    return time.perf_counter() - start


def cores_available(workers: int) -> dict:
    import multiprocessing

    alone = spin()
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        pool.map(spin, [1] * workers)  # start the processes first
        start = time.perf_counter()
        pool.map(spin, [20_000_000] * workers)
        parallel = time.perf_counter() - start
    return {"alone_s": alone, "parallel_wall_s": parallel, "cores_available": workers * alone / parallel}


def without_timings(value):
    """``value`` with every timing field removed (they differ from run to run; nothing else may)."""
    if isinstance(value, dict):
        return {k: without_timings(v) for k, v in value.items() if k not in TIMING_KEYS}
    if isinstance(value, list):
        return [without_timings(v) for v in value]
    return value


def _timed(fn):
    load = os.getloadavg()[0]
    start = time.perf_counter()
    value = fn()
    return value, {"wall_s": time.perf_counter() - start, "load_1min_before": load,
                   "load_1min_after": os.getloadavg()[0]}


def speedup(mode: str, workers: int, repeat: int) -> dict:
    if mode == "quick":
        sessions, label = scale_drift.default_sessions(quick=True), "quick (scale_drift --quick: 2 sessions of 20 s)"
    else:
        sessions = scale_drift.default_sessions()
        label = "full (the 20 sessions)" if mode == "full" else f"the first {mode} of the 20 full sessions"
        sessions = sessions if mode == "full" else sessions[:int(mode)]
    runs, identical = [], True
    for k in range(repeat):
        probe = cores_available(workers)
        print(f"cores available: {probe['cores_available']:.2f}", flush=True)
        serial, serial_t = _timed(lambda: [scale_drift.run_session(c) for c in sessions])
        print(f"serial: {len(sessions)} sessions in {serial_t['wall_s']:.1f} s", flush=True)
        parallel, dask_t = _timed(lambda: run_tasks(scale_drift.run_session, sessions, "dask", workers))
        print(f"dask, {workers} workers: {dask_t['wall_s']:.1f} s (cluster start-up included)", flush=True)
        identical &= json.dumps(without_timings(serial)) == json.dumps(without_timings(parallel))
        runs.append({"cores_available_before": probe, "serial": serial_t, "dask": dask_t,
                     "speedup": serial_t["wall_s"] / dask_t["wall_s"]})
    per_session = [round(sum(v["wall_time_s"] for v in s["variants"].values()), 2) for s in serial]
    return {"mode": label, "sessions": len(sessions), "workers": workers, "runs": runs,
            "speedup": float(np.median([r["speedup"] for r in runs])), "identical_results": identical,
            "serial_session_wall_s": per_session,
            "ideal_speedup": sum(per_session) / max(max(per_session), sum(per_session) / workers),
            "note": "speedup: the median over the alternating runs; ideal_speedup: the best a scheduler could do with "
                    "these session lengths on this many workers; the dask time includes starting the cluster"}


def overhead(workers: int, n_tasks: int) -> dict:
    start = time.perf_counter()
    with task_map("dask", workers) as map_tasks:
        startup_s = time.perf_counter() - start
        map_tasks(noop, range(2 * workers))  # warm-up: the workers import the function's module
        _, dask_t = _timed(lambda: map_tasks(noop, range(n_tasks)))
    _, serial_t = _timed(lambda: run_tasks(noop, range(n_tasks)))
    return {"no_op_tasks": n_tasks, "workers": workers, "cluster_startup_s": startup_s,
            "dask_ms_per_task": 1e3 * dask_t["wall_s"] / n_tasks, "serial_ms_per_task": 1e3 * serial_t["wall_s"] / n_tasks,
            "dask": dask_t,
            "note": "the engine keeps as many tasks in flight as the cluster has threads (a worker holds only the task "
                    "it runs), so each task pays a round trip client -> scheduler -> worker -> client"}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--full", action="store_true", help="the 20 scale_drift sessions instead of its quick mode")
    which.add_argument("--sessions", type=int, default=None, help="the first N of the 20 full sessions")
    ap.add_argument("--repeat", type=int, default=1, help="alternating serial / dask runs")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-op-tasks", type=int, default=300)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    import distributed  # noqa: F401 - sets up its logger on import; quietened next

    logging.getLogger("distributed").setLevel(logging.ERROR)
    doc = {"benchmark": "batch_engine",
           "machine": {"platform": platform.platform(), "python": platform.python_version(),
                       "cpus_usable": default_workers(),
                       "note": "a shared machine: other sessions may have used the cores during the timings "
                               "(see the load averages)"},
           "scale_drift": speedup("full" if args.full else str(args.sessions) if args.sessions else "quick",
                                  args.workers, args.repeat),
           "overhead": overhead(args.workers, args.no_op_tasks)}
    write_json_atomic(OUT, doc)
    s, o = doc["scale_drift"], doc["overhead"]
    for r in s["runs"]:
        print(f"scale_drift ({s['mode']}): serial {r['serial']['wall_s']:.1f} s, dask {s['workers']} workers "
              f"{r['dask']['wall_s']:.1f} s: speed-up {r['speedup']:.2f} "
              f"(cores available before: {r['cores_available_before']['cores_available']:.2f})")
    print(f"median speed-up {s['speedup']:.2f} (ideal {s['ideal_speedup']:.2f}), identical results: "
          f"{s['identical_results']}")
    print(f"overhead: cluster start-up {o['cluster_startup_s']:.1f} s, {o['dask_ms_per_task']:.1f} ms per no-op task "
          f"on Dask ({o['serial_ms_per_task']:.4f} ms serially); wrote {OUT}")
    return doc


if __name__ == "__main__":
    main()
