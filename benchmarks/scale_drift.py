"""Scale drift of a monocular map with DFF: iSAM2 vs batch LM, one DFF reading at initialisation vs a new one at
every autofocus refocus, on simulated table-top sessions along real (TUM) and generated hand-held trajectories.

Run from the repository root: ``python -m benchmarks.scale_drift [--quick] [--engine dask --workers 2]`` (the
sessions as tasks on Dask: identical results). Writes
benchmarks/results/scale_drift.json and benchmarks/results/scale_drift_{time,distance,timing}.png.

Simulation (``run_session``): keyframe poses every ``keyframe_interval_s`` along a trajectory placed over a table
(``slamscale.sim.trajectories``), landmarks and noisy tracks from ``slamscale.sim.geometric.simulate_exploring_session``
(pixel noise, limited track length, no re-detection: the map explores). A minimal tracker front end gives the
mapper its initial values: the first two poses from a (noisy) two-view initialisation in map units, later poses by
PnP (OpenCV) on the current map, new points by DLT triangulation (OpenCV) from the current poses. Nothing injects a
drift: it comes from the noise and the short-baseline triangulations. DFF: the autofocus locks on the median true
depth of the landmarks in the central ROI; the reading is the N900 lens position (FCam map D = 0.0315 (ticks - 227))
with a Gaussian sweep-fit error of ``sigma_ticks``, i.e. sigma_u / u = u[m] * 0.0315 * sigma_ticks; the tracker
then picks the focused-plane points in its own map with ``slamscale.focused_plane.select_focused_points``.
Refocus (mode "refocus"): whenever the centre depth leaves the depth of field of the last focus.

Scale error at a keyframe: Sim(3) (Umeyama) scale truth <- estimate of the points seen in that keyframe, minus 1
(positive: the map is too small). Batch LM solves every ``batch_solve_every`` keyframes (plus once right after the
DFF initialisation and once at the end); its "update time" is that solve; iSAM2's is one update per keyframe.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.evaluation import scale_drift
from slamscale.focus import Roi
from slamscale.focused_plane import select_focused_points
from slamscale.geometry import invert_rigid, transform_points
from slamscale.batch import run_tasks
from slamscale.io_utils import write_json_atomic
from slamscale.sim.cameras import nokia_n900
from slamscale.sim.geometric import ExploringSceneConfig, ExploringSession, rotation_from_axis_angle, \
    simulate_exploring_session
from slamscale.sim.trajectories import PlacementConfig, long_session_trajectory, orbit_trajectory, \
    place_trajectory, resample
from slamscale.trajectory import Trajectory
from tracker.interfaces import KeyframeData, MapPointData
from tracker.mapping import BatchMapper, BatchMapperConfig, IncrementalMapper

from benchmarks.scale_drift_report import summarise, write_plots

logger = logging.getLogger(__name__)
REPO = Path(__file__).resolve().parent.parent
TRAJ_DIR = REPO.parent / "shared" / "data" / "trajectories"
TUM_FILES = {"fr1_xyz_pingpong": "freiburg1_xyz-groundtruth.txt", "fr2_desk": "fr2_desk_groundtruth.txt"}


@dataclass(frozen=True)
class SessionConfig:
    """One simulated session. trajectory: "fr1_xyz_pingpong" (30 s forth and back), "fr2_desk", "orbit", "long"."""

    name: str
    trajectory: str
    seed: int = 0
    start_s: float = 0.0
    duration_s: float = 60.0
    keyframe_interval_s: float = 0.4
    view_distance_m: float = 0.22
    sigma_ticks: float = 0.75
    roi_fraction: float = 0.4
    map_scale: float = 0.37
    mappers: tuple[str, ...] = ("isam2", "batch")  # iSAM2 always runs (it drives the front end)
    dff_modes: tuple[str, ...] = ("init", "refocus")
    batch_solve_every: int = 50
    batch_relative_error_tol: float = 1e-6  # LM stops when the error changes by less (mapper default 1e-9)
    min_parallax_deg: float = 1.0  # a new point is triangulated once its rays are this far apart
    init_parallax_deg: float = 4.0  # median parallax the two-view initialisation waits for
    min_focused_points: int = 12  # the tracker uses a reading once its map has this many focused-plane points
    timing_keyframe: int = 150
    scene: ExploringSceneConfig = field(default_factory=ExploringSceneConfig)
    trajectory_dir: str = str(TRAJ_DIR)


def n900_tracking_camera(width_px: int = 640, height_px: int = 480) -> PinholeCamera:
    """The N900 main camera (56 deg horizontal FOV) at tracking resolution, undistorted."""
    f = 0.5 * width_px / math.tan(math.radians(28.0))
    return PinholeCamera(width_px, height_px, f, f, (width_px - 1) / 2, (height_px - 1) / 2)


def session_trajectory(cfg: SessionConfig, fps: float = 30.0) -> Trajectory:
    """The session's world_from_cam trajectory at ``fps`` in table coordinates (metres)."""
    if cfg.trajectory in ("orbit", "long"):
        make = orbit_trajectory if cfg.trajectory == "orbit" else long_session_trajectory
        return make(cfg.duration_s, fps, cfg.seed)
    if cfg.trajectory not in TUM_FILES:
        raise ValueError(f"unknown trajectory {cfg.trajectory!r}; use one of {sorted(TUM_FILES) + ['orbit', 'long']}")
    source = Trajectory.read_tum(Path(cfg.trajectory_dir) / TUM_FILES[cfg.trajectory], duplicates="keep_first")
    placed = place_trajectory(source, PlacementConfig(view_distance_m=cfg.view_distance_m)).trajectory
    if cfg.trajectory == "fr2_desk":
        return resample(placed, fps, cfg.duration_s, cfg.start_s)
    once = resample(placed, fps)  # fr1/xyz is 30 s: forth, then back (the hand returns along its path)
    back = Trajectory(once.timestamps_s[-1] + once.timestamps_s[1:], once.positions_m[::-1][1:],
                      once.quaternions_xyzw[::-1][1:])
    both = Trajectory(np.concatenate([once.timestamps_s, back.timestamps_s]),
                      np.vstack([once.positions_m, back.positions_m]),
                      np.vstack([once.quaternions_xyzw, back.quaternions_xyzw]))
    return resample(both, fps, cfg.duration_s, cfg.start_s)


class _TrackingLost(Exception):
    """The simulated tracker has too few map points in view (a real tracker would relocalise)."""


class _FrontEnd:
    """The tracker's side: initial poses (two-view init, then PnP) and triangulated new points, in map units."""

    def __init__(self, session: ExploringSession, map_scale: float, rng: np.random.Generator,
                 min_parallax_deg: float) -> None:
        self.s, self.map_scale, self.rng = session, map_scale, rng
        self.k_mat = session.camera.K
        self.created: set[int] = set()
        self.first_seen: dict[int, int] = {}
        self.min_cos = math.cos(math.radians(min_parallax_deg))
        self.max_reprojection_px = 8.0 * max(session.pixel_sigma_px, 0.5)  # the poses are tracker estimates

    def pose(self, k: int, poses: dict[int, np.ndarray], points: dict[int, np.ndarray]) -> np.ndarray:
        truth = self.s.cam_from_world[k].copy()
        truth[:3, 3] *= self.map_scale
        if k == 0:
            return truth
        if len(poses) == 1:  # two-view initialisation: right up to a small error
            truth[:3, :3] = rotation_from_axis_angle(self.rng.normal(0, 0.003, 3)) @ truth[:3, :3]
            step = np.linalg.norm(truth[:3, 3] - poses[0][:3, 3])
            truth[:3, 3] += self.rng.normal(0, 0.02 * step + 1e-9, 3)
            return truth
        prev = poses[max(poses)]
        ids = [i for i in self.s.observations[k] if i in points]
        if len(ids) < 6:
            raise _TrackingLost(f"keyframe {k}: only {len(ids)} map points to track (PnP needs 6)")
        obj = np.array([points[i] for i in ids], dtype=np.float64)
        img = np.array([self.s.observations[k][i] for i in ids], dtype=np.float64)
        rvec, _ = cv2.Rodrigues(prev[:3, :3])
        ok, rvec, tvec = cv2.solvePnP(obj, img, self.k_mat, None, rvec, prev[:3, 3].reshape(3, 1).copy(),
                                      useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            return prev.copy()
        out = np.eye(4)
        out[:3, :3] = cv2.Rodrigues(rvec)[0]
        out[:3, 3] = tvec.ravel()
        return out

    def new_points(self, k: int, pose_k: np.ndarray, poses: dict[int, np.ndarray],
                   points: dict[int, np.ndarray]) -> list[MapPointData]:
        """Points seen in k and an earlier keyframe, not yet in the map: DLT from the first keyframe that saw them
        and k, once the rays' parallax reaches ``min_parallax_deg``."""
        obs_k = self.s.observations[k]
        for i in obs_k:
            self.first_seen.setdefault(i, k)
        cand = [i for i in obs_k if i not in self.created and self.first_seen[i] < k]
        if not cand:
            return []
        out = []
        for j in sorted({self.first_seen[i] for i in cand}):
            ids = [i for i in cand if self.first_seen[i] == j]
            ids = [i for i in ids if parallax_cos(self.s.camera, poses[j], pose_k, self.s.observations[j][i],
                                                  obs_k[i]) <= self.min_cos]
            if not ids:
                continue
            x1 = np.array([self.s.observations[j][i] for i in ids]).T
            x2 = np.array([obs_k[i] for i in ids]).T
            hom = cv2.triangulatePoints(self.k_mat @ poses[j][:3], self.k_mat @ pose_k[:3], x1, x2)
            xyz = (hom[:3] / hom[3]).T
            worst = np.zeros(len(ids))
            for pose, x in ((poses[j], x1), (pose_k, x2)):
                pc = transform_points(pose, xyz)
                with np.errstate(divide="ignore", invalid="ignore"):
                    px = (pc @ self.k_mat.T)[:, :2] / pc[:, 2:3]
                    err = np.where(pc[:, 2] > 0, np.linalg.norm(px - x.T, axis=1), np.inf)
                worst = np.maximum(worst, np.nan_to_num(err, nan=np.inf))
            for n, i in enumerate(ids):
                if worst[n] <= self.max_reprojection_px:  # else: wait for a later keyframe (or drop the track)
                    out.append(MapPointData(i, xyz[n]))
                    self.created.add(i)
        return out


def parallax_cos(camera: PinholeCamera, cam1_from_world: np.ndarray, cam2_from_world: np.ndarray,
                 px1: tuple[float, float], px2: tuple[float, float]) -> float:
    """Cosine of the angle between the world rays of pixel px1 in camera 1 and px2 in camera 2."""
    r1 = cam1_from_world[:3, :3].T @ camera.unproject(np.array([px1]))[0]
    r2 = cam2_from_world[:3, :3].T @ camera.unproject(np.array([px2]))[0]
    return float(r1 @ r2 / (np.linalg.norm(r1) * np.linalg.norm(r2)))


def init_keyframe(session: ExploringSession, init_parallax_deg: float, min_points: int = 20) -> int | None:
    """The first keyframe that forms a two-view initialisation with keyframe 0: at least ``min_points`` shared
    tracks whose median true parallax is >= ``init_parallax_deg`` (the tracker waits for it; with less, the
    two-view map is distorted along its weakly observed directions)."""
    obs0 = session.observations[0]
    for k in range(1, session.n_keyframes):
        shared = [i for i in session.observations[k] if i in obs0]
        if len(shared) < min_points:
            continue
        cos = [parallax_cos(session.camera, session.cam_from_world[0], session.cam_from_world[k], obs0[i],
                            session.observations[k][i]) for i in shared]
        if math.degrees(math.acos(min(1.0, float(np.median(cos))))) >= init_parallax_deg:
            return k
    return None


def _local_scale_error(session: ExploringSession, k: int, cam_from_world: np.ndarray,
                       points: dict[int, np.ndarray]) -> float:
    """The map's scale error as seen from keyframe k: median over its points of true depth / estimated depth,
    minus one (positive: the map is too small; NaN if < 6 points)."""
    ids = [i for i in session.observations[k] if i in points]
    if len(ids) < 6:
        return math.nan
    z = transform_points(cam_from_world, np.array([points[i] for i in ids]))[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = session.depths_in(k, ids) / z
    return float(np.median(ratio[z > 0])) - 1.0 if np.any(z > 0) else math.nan


def _af_target_mm(session: ExploringSession, k: int, roi: Roi) -> float:
    """What a contrast autofocus locks on (mm): the median true depth of the texture (landmarks) in the ROI,
    table and clutter alike (NaN with fewer than 3 in the ROI)."""
    obs = session.observations[k]
    ids = [i for i, inside in zip(obs, roi.contains(np.array(list(obs.values())).reshape(-1, 2))) if inside]
    return 1000.0 * float(np.median(session.depths_in(k, ids))) if len(ids) >= 3 else math.nan


def _dff_reading_mm(u_true_mm: float, sigma_ticks: float, rng: np.random.Generator) -> tuple[float, float]:
    """(measured distance, its sigma) in mm from an N900 lens-position error of sigma_ticks (FCam dioptre map)."""
    act = nokia_n900().actuator
    ticks = act.published_position(1000.0 / u_true_mm) + rng.normal(0.0, sigma_ticks)
    u_mm = 1000.0 / float(act.published_dioptres(ticks))
    return u_mm, u_mm * u_mm / 1000.0 * act.gain_dioptres_per_unit * sigma_ticks


def _roi(cfg: SessionConfig, cam: PinholeCamera) -> Roi:
    """The square AF window, ``roi_fraction`` of the image width, centred."""
    w = int(round(cfg.roi_fraction * cam.width_px))
    return Roi((cam.width_px - w) // 2, (cam.height_px - w) // 2, w, w)


def _run_online(cfg: SessionConfig, session: ExploringSession, dff_mode: str, times_s: np.ndarray
                ) -> tuple[dict, list, list[tuple[int, float]]]:
    """The tracker front end with iSAM2 as its mapper. Returns (partial result, the keyframe stream fed to the
    mapper (for the batch replay), the scale-error curve as (keyframe, error))."""
    rng = np.random.default_rng([cfg.seed, 7])  # the same front-end and DFF noise for both DFF modes
    cam, module, roi = session.camera, nokia_n900(), _roi(cfg, session.camera)
    mapper = IncrementalMapper(cam)
    front = _FrontEnd(session, cfg.map_scale, rng, cfg.min_parallax_deg)
    j = init_keyframe(session, cfg.init_parallax_deg)
    if j is None:
        raise RuntimeError(f"{cfg.name}: no keyframe gives a two-view initialisation with keyframe 0")
    poses: dict[int, np.ndarray] = {}
    points: dict[int, np.ndarray] = {}
    stream, curve, update_times, readings = [], [], [], []
    focus_mm, status = None, "ok"
    for n_added, k in enumerate([0] + list(range(j, session.n_keyframes)), start=1):
        try:
            pose_k = front.pose(k, poses, points)
        except _TrackingLost as exc:
            status = f"tracking lost: {exc}"
            break
        new = front.new_points(k, pose_k, poses, points)
        cur_points = dict(points)
        cur_points.update({p.point_id: p.position_world for p in new})
        metric = []
        af_mm = _af_target_mm(session, k, roi)
        dof = module.depth_of_field_mm(focus_mm) if focus_mm is not None else (math.inf, -math.inf)
        refocus = not dof[0] <= af_mm <= dof[1]
        if k >= 1 and math.isfinite(af_mm) and refocus and (dff_mode == "refocus" or focus_mm is None):
            u_mm, sigma_mm = _dff_reading_mm(af_mm, cfg.sigma_ticks, rng)
            sel = select_focused_points(keyframe_id=k, cam_from_world=pose_k, camera=cam, roi_px=roi,
                                        points_world={i: cur_points[i] for i in session.observations[k]
                                                      if i in cur_points},
                                        distance_mm=u_mm, sigma_mm=sigma_mm,
                                        depth_of_field_mm=module.depth_of_field_mm(u_mm),
                                        min_points=cfg.min_focused_points)
            readings.append(dict(keyframe=k, true_mm=af_mm, measured_mm=u_mm, ok=sel.ok,
                                 n_points=len(sel.observation.point_ids) if sel.ok else 0))
            if sel.ok:
                metric = [sel.observation]
                focus_mm = af_mm
        keyframe = KeyframeData(k, k, float(times_s[k]), pose_k, session.observations[k])
        try:
            state = mapper.add_keyframe(keyframe, new, metric)
        except RuntimeError as exc:  # gtsam: indeterminate system
            status = f"mapper failed at keyframe {k}: {str(exc).strip().splitlines()[0]}"
            break
        stream.append((keyframe, new, metric))
        update_times.append((n_added, state.update_time_s))
        poses, points = dict(state.cam_from_world), dict(state.points_world)
        if mapper.is_metric:
            curve.append((k, _local_scale_error(session, k, poses[k], points)))
    if status != "ok":
        logger.warning("%s isam2/%s: %s", cfg.name, dff_mode, status)
    near = [t for n, t in update_times if abs(n - cfg.timing_keyframe) <= 5]
    partial = dict(status=status, two_view_keyframe=j, readings=readings, n_readings=len(readings),
                   n_readings_ok=sum(r["ok"] for r in readings), n_readings_rejected=len(mapper.rejected_dff),
                   update_time_s_at_timing_keyframe=float(np.mean(near)) if near else math.nan,
                   timing_keyframe=cfg.timing_keyframe if near else 0, poses=poses, points=points,
                   update_times=update_times)
    return partial, stream, curve


def _run_batch(cfg: SessionConfig, session: ExploringSession, stream: list) -> tuple[dict, list[tuple[int, float]]]:
    """Batch LM on exactly the keyframe stream the online run produced (same initial values, points, DFF)."""
    mapper = BatchMapper(session.camera, BatchMapperConfig(local_window=0,  # every solve is a whole-graph LM
                                                           relative_error_tol=cfg.batch_relative_error_tol))
    curve, update_times, status, solved = [], [], "ok", False
    state = mapper.state()
    for n_added, (keyframe, new, metric) in enumerate(stream, start=1):
        was_metric = mapper.is_metric
        try:
            mapper.ingest(keyframe, new, metric)
            # solve every batch_solve_every keyframes, and right after the DFF initialisation
            solved = n_added % cfg.batch_solve_every == 0 or (mapper.is_metric and not was_metric)
            if solved:
                state = mapper.optimize()
        except RuntimeError as exc:
            status = f"mapper failed at keyframe {keyframe.keyframe_id}: {str(exc).strip().splitlines()[0]}"
            break
        if solved:
            update_times.append((n_added, state.update_time_s))
            if mapper.is_metric:
                k = keyframe.keyframe_id
                curve.append((k, _local_scale_error(session, k, state.cam_from_world[k], state.points_world)))
    if status == "ok" and stream and not solved:
        state = mapper.optimize()
    else:
        logger.warning("%s batch: %s", cfg.name, status)
    timing = min(update_times, key=lambda t: abs(t[0] - cfg.timing_keyframe)) if update_times else (0, math.nan)
    partial = dict(status=status, readings=[], n_readings=None, n_readings_ok=None,
                   n_readings_rejected=len(mapper.rejected_dff), update_time_s_at_timing_keyframe=float(timing[1]),
                   timing_keyframe=int(timing[0]), poses=dict(state.cam_from_world),
                   points=dict(state.points_world), update_times=update_times)
    return partial, curve


def _finish(cfg: SessionConfig, session: ExploringSession, mapper_name: str, dff_mode: str, partial: dict,
            curve: list[tuple[int, float]], distance_m: np.ndarray, times_s: np.ndarray) -> dict:
    """Scale-error metrics of a run from its final poses/points and its curve."""
    poses, points = partial.pop("poses"), partial.pop("points")
    used = sorted(poses)
    last = used[-1]
    ks = np.array([c[0] for c in curve], dtype=int)
    err = np.array([c[1] for c in curve])
    good = np.isfinite(err)
    slope = float(np.polyfit(distance_m[ks[good]], 100 * err[good], 1)[0]) if good.sum() >= 3 else math.nan
    init_k = int(ks[0]) if ks.size else None
    k2 = [e for k, e in curve if times_s[k] - times_s[init_k] >= 2.0 - 1e-9] if init_k is not None else []
    gt = Trajectory.from_matrices(times_s[used], invert_rigid(session.cam_from_world[used]))
    est = Trajectory.from_matrices(times_s[used], invert_rigid(np.array([poses[k] for k in used])))
    drift = scale_drift(gt, est, window=0.3)
    update_times = partial.pop("update_times")
    return dict(
        mapper=mapper_name, dff_mode=dff_mode, n_keyframes=len(used), init_keyframe=init_k,
        init_time_s=float(times_s[init_k]) if init_k is not None else math.nan,
        init_scale_error=float(err[0]) if err.size else math.nan,
        scale_error_2s=float(k2[0]) if k2 else math.nan,
        final_scale_error=_local_scale_error(session, last, poses[last], points),
        online_drift_percent_per_m=slope, final_map_drift_percent_per_m=drift.drift_percent_per_m,
        distance_m=float(distance_m[last]), duration_s=float(times_s[last] - times_s[0]), n_points=len(points),
        curve=[dict(keyframe=int(k), time_s=float(times_s[k]), distance_m=float(distance_m[k]), scale_error=float(e))
               for k, e in curve],
        update_times=[dict(n_keyframes=n, seconds=t) for n, t in update_times],
        **partial,
    )


def run_session(cfg: SessionConfig) -> dict:
    """Simulate one session and run every DFF mode of ``cfg`` online (front end + iSAM2), then batch LM on the
    same keyframe stream if "batch" is in ``cfg.mappers``. JSON-able dict with one entry per "mapper/mode"."""
    fine = session_trajectory(cfg)
    step = max(1, int(round(cfg.keyframe_interval_s * 30.0)))
    idx = np.arange(0, len(fine), step)
    kf = fine.take(idx)
    distance = fine.cumulative_distance_m()[idx]
    times = kf.timestamps_s
    session = simulate_exploring_session(np.random.default_rng(cfg.seed), kf.cam_from_world(), n900_tracking_camera(),
                                         cfg.scene)
    n_obs = sum(len(o) for o in session.observations)
    out = dict(config=asdict(cfg), n_keyframes=session.n_keyframes, n_landmarks=len(session.landmarks_world),
               mean_track_length=n_obs / max(1, len(session.landmarks_world)),
               mean_tracked_per_keyframe=n_obs / session.n_keyframes, variants={})
    for mode in cfg.dff_modes:
        start = time.perf_counter()
        partial, stream, curve = _run_online(cfg, session, mode, times)
        out["variants"][f"isam2/{mode}"] = _finish(cfg, session, "isam2", mode, partial, curve, distance, times)
        out["variants"][f"isam2/{mode}"]["wall_time_s"] = time.perf_counter() - start
        if "batch" in cfg.mappers:
            start = time.perf_counter()
            partial, curve = _run_batch(cfg, session, stream)
            out["variants"][f"batch/{mode}"] = _finish(cfg, session, "batch", mode, partial, curve, distance, times)
            out["variants"][f"batch/{mode}"]["wall_time_s"] = time.perf_counter() - start
        logger.info("%s %s: %s", cfg.name, mode, ", ".join(f"{k} {v['wall_time_s']:.1f} s"
                                                          for k, v in out["variants"].items() if k.endswith(mode)))
    return out


def default_sessions(quick: bool = False) -> list[SessionConfig]:
    """The benchmark's 20 sessions (>= 60 s each): fr1/xyz forth and back (keyframes every 0.25 s: its motion is
    the fastest, at 0.3 s the simulated tracker loses 2 of 4 sessions),
    fr2/desk windows and the whole 99 s, generated orbits (60 s) and long sessions (90 s)."""
    if quick:
        return [SessionConfig("orbit_q", "orbit", seed=1, duration_s=20.0),
                SessionConfig("fr2_desk_q", "fr2_desk", seed=2, duration_s=20.0)]
    out = [SessionConfig(f"fr1_xyz_pingpong_{i}", "fr1_xyz_pingpong", seed=100 + i, keyframe_interval_s=0.25)
           for i in range(4)]
    out += [SessionConfig(f"fr2_desk_{int(s)}s", "fr2_desk", seed=200 + i, start_s=s)
            for i, s in enumerate((0.0, 10.0, 20.0, 30.0, 39.0))]
    out.append(SessionConfig("fr2_desk_full", "fr2_desk", seed=210, duration_s=99.0))
    out += [SessionConfig(f"orbit_{i}", "orbit", seed=300 + i) for i in range(5)]
    out += [SessionConfig(f"long_{i}", "long", seed=400 + i, duration_s=90.0) for i in range(5)]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 short sessions (smoke run)")
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results"))
    parser.add_argument("--engine", choices=("serial", "dask"), default="serial")
    parser.add_argument("--workers", type=int, default=None, help="Dask local workers (default: the CPUs)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("tracker.mapping").setLevel(logging.ERROR)
    cv2.setNumThreads(1)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    results = run_tasks(run_session, default_sessions(args.quick), args.engine, args.workers)
    summary = summarise(results)
    doc = dict(benchmark="scale_drift", wall_time_s=time.perf_counter() - start, summary=summary,
               method=dict(batch=f"LM (relative tolerance {SessionConfig.batch_relative_error_tol:g}) on the same "
                           f"keyframe stream as iSAM2, solved every {SessionConfig.batch_solve_every} keyframes, once "
                           "right after the DFF initialisation and at the end; its update time is the solve at 150 "
                           "keyframes",
                           isam2="one update per keyframe; update time = mean over keyframes 145-155",
                           scale_error="median over the points seen in a keyframe of true depth / estimated depth - 1",
                           drift="online: slope of the scale error (%) against distance travelled (linear fit); "
                                 "final map: slamscale.evaluation.scale_drift over 0.3 m windows of keyframe centres"),
               sessions=results)
    name = "scale_drift_quick.json" if args.quick else "scale_drift.json"
    write_json_atomic(out_dir / name, doc)
    if not args.quick:
        write_plots(results, out_dir)
    for key, t in summary["targets"].items():
        logger.info("%-45s measured %.4g target %.4g %s", key, t["measured"], t["target"], "MET" if t["met"] else
                    "MISSED")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
