"""Camera trajectories for the scene simulator: real hand-held ones placed over the table, and generated ones.

All poses are ``world_from_cam`` in the scene's world frame (:mod:`slamscale.sim.scene`: metres, z up, table top at
z = 0 centred on the origin); camera frame x right, y down, z forward.

Placing a real trajectory (:func:`place_trajectory`) is a similarity transform, documented and returned:

    p_world = target_m + scale * R_place (p_source - q_source),    R_world_from_cam = R_place R_source_from_cam

where ``q_source`` is the point the source camera looked at (least-squares intersection of the optical axes,
regularised towards ``source_scene_distance_m`` ahead of the mean camera), ``R_place`` turns the mean viewing
direction onto the nominal direction (``view_elevation_deg`` down from horizontal, ``view_azimuth_deg`` about z;
azimuth 0 looks along +y) and the mean camera "up" (-y) onto the world z side, and ``scale`` (None: automatic)
makes the mean camera-to-target distance ``view_distance_m``. Rotations are unchanged in shape, so the hand-held
rotational motion is real; translations are scaled, so the parallax relative to the scene depth is kept.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from slamscale.validate import finite_array, positive_float
from slamscale.errors import InvalidInputError
from slamscale.trajectory import Trajectory

__all__ = [
    "PlacementConfig", "PlacedTrajectory", "OrbitConfig", "look_at_world_from_cam", "resample", "place_trajectory",
    "orbit_trajectory", "rotation_trajectory", "planar_trajectory", "long_session_trajectory",
    "GENERATED_TRAJECTORIES", "make_trajectory",
]

log = logging.getLogger(__name__)


def look_at_world_from_cam(eye_m: np.ndarray, target_m: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) world_from_cam of a camera at ``eye_m`` looking at ``target_m``, image "up" towards ``up``."""
    eye = finite_array("eye_m", eye_m, (3,))
    z = finite_array("target_m", target_m, (3,)) - eye
    if np.linalg.norm(z) < 1e-12:
        raise InvalidInputError("eye_m and target_m must differ")
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    if np.linalg.norm(x) < 1e-9:
        raise InvalidInputError("viewing direction is parallel to 'up'; pass another up vector")
    x /= np.linalg.norm(x)
    out = np.eye(4)
    out[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    out[:3, 3] = eye
    return out


def _from_matrices(times_s: np.ndarray, world_from_cam: np.ndarray) -> Trajectory:
    return Trajectory(times_s, world_from_cam[:, :3, 3], Rotation.from_matrix(world_from_cam[:, :3, :3]).as_quat())


def resample(trajectory: Trajectory, fps: float = 30.0, duration_s: float | None = None,
             start_s: float = 0.0) -> Trajectory:
    """Poses at ``fps`` frames/s: positions linearly interpolated, rotations slerped.

    Timestamps are re-based so the result starts at 0 s; ``start_s`` skips that many seconds of the source and
    ``duration_s`` (None: all) limits the length. A source shorter than requested is truncated (logged).
    """
    fps = positive_float("fps", fps)
    if len(trajectory) < 2:
        raise InvalidInputError(f"need at least 2 poses to resample, got {len(trajectory)}")
    t_src = trajectory.timestamps_s - trajectory.timestamps_s[0]
    available = float(t_src[-1]) - start_s
    if available <= 0:
        raise InvalidInputError(f"start_s = {start_s} is beyond the trajectory's {t_src[-1]:.3f} s")
    length = available if duration_s is None else positive_float("duration_s", duration_s)
    if length > available + 1e-9:
        log.warning("trajectory has only %.2f s after start_s; truncating from %.2f s", available, length)
        length = available
    t_new = np.arange(int(math.floor(length * fps + 1e-9)) + 1) / fps
    t_query = np.clip(t_new + start_s, 0.0, t_src[-1])
    pos = np.column_stack([np.interp(t_query, t_src, trajectory.positions_m[:, i]) for i in range(3)])
    rot = Slerp(t_src, Rotation.from_quat(trajectory.quaternions_xyzw))(t_query)
    return Trajectory(t_new, pos, rot.as_quat())


@dataclass(frozen=True)
class PlacementConfig:
    """Where a real trajectory is placed over the table (see the module docstring)."""

    target_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    view_distance_m: float = 0.22
    view_elevation_deg: float = 55.0
    view_azimuth_deg: float = 0.0
    scale: float | None = None
    source_scene_distance_m: float = 1.0

    def __post_init__(self) -> None:
        positive_float("view_distance_m", self.view_distance_m)
        positive_float("source_scene_distance_m", self.source_scene_distance_m)
        if self.scale is not None:
            positive_float("scale", self.scale)
        if not 0.0 < self.view_elevation_deg <= 90.0:
            raise InvalidInputError(f"view_elevation_deg must be in (0, 90], got {self.view_elevation_deg!r}")


@dataclass(frozen=True, eq=False)
class PlacedTrajectory:
    """A placed trajectory and the similarity that placed it: p_world = target + scale R (p_source - q)."""

    trajectory: Trajectory
    scale: float
    rotation_world_from_source: np.ndarray  # (3, 3)
    source_focus_point_m: np.ndarray         # (3,) q_source
    target_m: np.ndarray                     # (3,)


def _nominal_direction(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), -math.sin(el)])


def _frame(forward: np.ndarray, up_hint: np.ndarray) -> np.ndarray:
    """Orthonormal columns (right, down, forward) of a camera looking along ``forward`` with up near up_hint."""
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, up_hint)
    if np.linalg.norm(x) < 1e-6:  # straight down/up: any right vector
        x = np.cross(z, [0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def place_trajectory(trajectory: Trajectory, config: PlacementConfig | None = None) -> PlacedTrajectory:
    """Place a real (e.g. TUM ground-truth) trajectory so its camera looks at the table (module docstring)."""
    config = config or PlacementConfig()
    if len(trajectory) < 2:
        raise InvalidInputError(f"need at least 2 poses to place a trajectory, got {len(trajectory)}")
    rots = trajectory.rotations_world_from_cam()
    pos = trajectory.positions_m
    axes = rots[:, :, 2]
    mean_dir = axes.mean(axis=0)
    if np.linalg.norm(mean_dir) < 0.2:
        raise InvalidInputError("the trajectory looks in all directions (mean optical axis ~ 0); cannot place it")
    mean_dir /= np.linalg.norm(mean_dir)
    mean_up = -rots[:, :, 1].mean(axis=0)
    # least-squares point closest to all optical axes, regularised towards the prior point
    prior = pos.mean(axis=0) + config.source_scene_distance_m * mean_dir
    projectors = np.eye(3)[None] - np.einsum("ni,nj->nij", axes, axes)
    lam = 0.05 * len(pos)
    a = projectors.sum(axis=0) + lam * np.eye(3)
    b = np.einsum("nij,nj->i", projectors, pos) + lam * prior
    q = np.linalg.solve(a, b)
    nominal = _nominal_direction(config.view_elevation_deg, config.view_azimuth_deg)
    r_place = _frame(nominal, np.array([0.0, 0.0, 1.0])) @ _frame(mean_dir, mean_up).T
    scale = config.scale
    if scale is None:
        scale = config.view_distance_m / float(np.linalg.norm(pos - q, axis=1).mean())
    target = np.asarray(config.target_m, dtype=float)
    new_pos = target + scale * (pos - q) @ r_place.T
    new_rot = Rotation.from_matrix(np.einsum("ij,njk->nik", r_place, rots))
    placed = Trajectory(trajectory.timestamps_s, new_pos, new_rot.as_quat())
    return PlacedTrajectory(placed, float(scale), r_place, q, target)


def _smooth_noise(t: np.ndarray, rng: np.random.Generator, f_lo_hz: float, f_hi_hz: float, n: int = 6) -> np.ndarray:
    """Zero-mean band-limited noise of unit standard deviation: a sum of ``n`` random sinusoids."""
    freqs = np.exp(rng.uniform(math.log(f_lo_hz), math.log(f_hi_hz), n))
    phases = rng.uniform(0, 2 * math.pi, n)
    amps = 1.0 / np.sqrt(freqs)
    out = (amps[:, None] * np.sin(2 * math.pi * freqs[:, None] * t[None, :] + phases[:, None])).sum(axis=0)
    return out / math.sqrt(float((amps**2).sum()) / 2.0)


@dataclass(frozen=True)
class OrbitConfig:
    """A hand-held orbit around ``target_m``: slow sway in azimuth/elevation/distance plus hand tremor."""

    target_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    distance_m: float = 0.22
    distance_sway: float = 0.15        # relative 1-sigma of the distance
    elevation_deg: float = 55.0
    elevation_sway_deg: float = 6.0
    azimuth_sway_deg: float = 15.0
    aim_sway_m: float = 0.02           # the look-at point wanders over the table
    sway_band_hz: tuple[float, float] = (0.05, 0.4)
    tremor_m: float = 0.0015           # hand tremor of the camera centre, 1-sigma
    tremor_band_hz: tuple[float, float] = (1.0, 6.0)
    min_distance_m: float = 0.08

    def __post_init__(self) -> None:
        positive_float("distance_m", self.distance_m)
        positive_float("min_distance_m", self.min_distance_m)
        for band in (self.sway_band_hz, self.tremor_band_hz):
            if not 0 < band[0] < band[1]:
                raise InvalidInputError(f"a frequency band must be 0 < low < high, got {band!r}")

    @classmethod
    def long_session(cls) -> "OrbitConfig":
        """Minutes-long use: wider, slower sway, distance 0.1-0.4 m, the aim visiting the boxes."""
        return cls(distance_m=0.24, distance_sway=0.3, azimuth_sway_deg=35.0, aim_sway_m=0.15,
                   sway_band_hz=(0.01, 0.15))


def _times(duration_s: float, fps: float) -> np.ndarray:
    duration_s, fps = positive_float("duration_s", duration_s), positive_float("fps", fps)
    return np.arange(int(math.floor(duration_s * fps + 1e-9)) + 1) / fps


def orbit_trajectory(duration_s: float, fps: float = 30.0, seed: int = 0,
                     config: OrbitConfig | None = None) -> Trajectory:
    """A smooth, seeded hand-held-like orbit/sway around the table target (world_from_cam, fps frames/s)."""
    config = config or OrbitConfig()
    t = _times(duration_s, fps)
    rng = np.random.default_rng(seed)
    lo, hi = config.sway_band_hz
    dist = np.maximum(config.distance_m * (1 + config.distance_sway * _smooth_noise(t, rng, lo, hi)),
                      config.min_distance_m)
    el = np.radians(np.clip(config.elevation_deg + config.elevation_sway_deg * _smooth_noise(t, rng, lo, hi), 5, 89))
    az = np.radians(config.azimuth_sway_deg * _smooth_noise(t, rng, lo, hi))
    aim = np.asarray(config.target_m, float) + config.aim_sway_m * np.column_stack(
        [_smooth_noise(t, rng, lo, hi), _smooth_noise(t, rng, lo, hi), np.zeros_like(t)])
    view = np.column_stack([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), -np.sin(el)])
    eyes = aim - dist[:, None] * view
    eyes += config.tremor_m * np.column_stack([_smooth_noise(t, rng, *config.tremor_band_hz) for _ in range(3)])
    mats = np.stack([look_at_world_from_cam(e, a) for e, a in zip(eyes, aim)])
    return _from_matrices(t, mats)


def long_session_trajectory(duration_s: float = 300.0, fps: float = 30.0, seed: int = 0) -> Trajectory:
    """A several-minute session (:meth:`OrbitConfig.long_session`)."""
    return orbit_trajectory(duration_s, fps, seed, OrbitConfig.long_session())


def rotation_trajectory(duration_s: float, fps: float = 30.0, seed: int = 0, *,
                        eye_m: tuple[float, float, float] = (0.0, -0.13, 0.18),
                        target_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
                        amplitude_deg: float = 8.0) -> Trajectory:
    """Pure rotation about a fixed camera centre ``eye_m``: the aim sways by ~``amplitude_deg``, with some roll."""
    t = _times(duration_s, fps)
    rng = np.random.default_rng(seed)
    base = look_at_world_from_cam(np.asarray(eye_m, float), np.asarray(target_m, float))[:3, :3]
    amp = math.radians(positive_float("amplitude_deg", amplitude_deg))
    rotvec_cam = amp * np.column_stack([_smooth_noise(t, rng, 0.1, 0.8), _smooth_noise(t, rng, 0.1, 0.8),
                                        0.3 * _smooth_noise(t, rng, 0.1, 0.8)])
    mats = np.tile(np.eye(4), (len(t), 1, 1))
    mats[:, :3, :3] = np.einsum("ij,njk->nik", base, Rotation.from_rotvec(rotvec_cam).as_matrix())
    mats[:, :3, 3] = eye_m
    return _from_matrices(t, mats)


def planar_trajectory(duration_s: float, fps: float = 30.0, seed: int = 0, *, height_m: float = 0.2,
                      extent_m: float = 0.05, tilt_deg: float = 5.0) -> Trajectory:
    """Camera looking (nearly) straight down at the free centre of the table: only the table plane is in view
    (box-free within +-0.15 x 0.10 m; at 0.2 m the view covers ~0.21 x 0.16 m). Translation within ``extent_m``."""
    t = _times(duration_s, fps)
    rng = np.random.default_rng(seed)
    h = positive_float("height_m", height_m)
    xy = extent_m * np.column_stack([_smooth_noise(t, rng, 0.05, 0.5), 0.7 * _smooth_noise(t, rng, 0.05, 0.5)])
    xy = np.clip(xy, -extent_m * 2, extent_m * 2)
    tilt = math.radians(tilt_deg)
    mats = np.tile(np.eye(4), (len(t), 1, 1))
    down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # x right = +x, y down = -y, z = -z
    sway = Rotation.from_rotvec(tilt * np.column_stack([_smooth_noise(t, rng, 0.05, 0.5),
                                                         _smooth_noise(t, rng, 0.05, 0.5), np.zeros_like(t)]))
    mats[:, :3, :3] = np.einsum("ij,njk->nik", down, sway.as_matrix())
    mats[:, :3, 3] = np.column_stack([xy, np.full(len(t), h)])
    return _from_matrices(t, mats)


GENERATED_TRAJECTORIES = ("orbit", "rotation", "planar", "long")


def make_trajectory(spec: Trajectory | str | Path | None, duration_s: float | None, fps: float = 30.0,
                    seed: int = 0, placement: PlacementConfig | None = None) -> Trajectory:
    """A session trajectory at ``fps``: a generated one by name (``GENERATED_TRAJECTORIES``; None = "orbit"),
    a TUM file path (placed over the table, then resampled), or a Trajectory already in scene coordinates
    (resampled only). ``duration_s`` None: the whole file / 10 s (300 s for "long")."""
    if spec is None:
        spec = "orbit"
    if isinstance(spec, Trajectory):
        return resample(spec, fps, duration_s)
    if isinstance(spec, str) and spec in GENERATED_TRAJECTORIES:
        if spec == "long":
            return long_session_trajectory(300.0 if duration_s is None else duration_s, fps, seed)
        make = {"orbit": orbit_trajectory, "rotation": rotation_trajectory, "planar": planar_trajectory}[spec]
        return make(10.0 if duration_s is None else duration_s, fps, seed)
    path = Path(spec)
    if not path.is_file():
        raise InvalidInputError(f"trajectory {str(spec)!r} is neither a TUM file nor one of {GENERATED_TRAJECTORIES}")
    placed = place_trajectory(Trajectory.read_tum(path), placement)  # a repeated timestamp keeps its first pose
    return resample(placed.trajectory, fps, duration_s)

