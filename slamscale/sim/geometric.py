"""A tiny geometric session simulator: metric landmarks, a keyframe trajectory, noisy pixel projections.

Used by the mapping and scale tests and the scale-drift benchmark. Everything metric is in metres; poses are
cam_from_world (4, 4) (OpenCV convention). The scene is a close-range desk: a fronto-parallel textured plane at
``plane_depth_m`` (what the autofocus locks on) plus clutter at other depths, seen by a camera translating sideways
and slightly forward while looking at the scene centre. ``simulate_exploring_session`` is the long-session variant:
a table top (z = 0, z up) with clutter above it, explored along given keyframe poses with limited, non-resuming
feature tracks (the scale-drift benchmark).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from slamscale.geometry import camera_centre, transform_points


def rotation_from_axis_angle(rotvec: np.ndarray) -> np.ndarray:
    """(3,) axis * angle (rad) -> (3, 3) rotation (Rodrigues)."""
    r = np.asarray(rotvec, dtype=np.float64)
    theta = float(np.linalg.norm(r))
    if theta < 1e-15:
        return np.eye(3)
    k = r / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def look_at_cam_from_world(centre_world: np.ndarray, target_world: np.ndarray) -> np.ndarray:
    """cam_from_world (4, 4) of a camera at ``centre_world`` whose z axis points at ``target_world`` (y down ~ +y)."""
    c = np.asarray(centre_world, dtype=np.float64)
    z = np.asarray(target_world, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.vstack([x, y, z])  # rows: camera axes in world -> cam_from_world rotation
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = -r @ c
    return out


@dataclass(frozen=True)
class GeometricSession:
    """Ground truth of a simulated session (metres) and its noisy observations.

    landmarks_world: (N, 3); cam_from_world: (K, 4, 4); observations[k]: point_id -> (x_px, y_px) noisy undistorted
    pixels; plane_point_ids: ids of the landmarks on the focused plane.
    """

    camera: PinholeCamera
    landmarks_world: np.ndarray
    cam_from_world: np.ndarray
    observations: tuple[dict[int, tuple[float, float]], ...]
    plane_point_ids: tuple[int, ...]
    plane_depth_m: float
    pixel_sigma_px: float

    @property
    def n_keyframes(self) -> int:
        return int(self.cam_from_world.shape[0])

    def depths_in(self, keyframe_index: int, point_ids) -> np.ndarray:
        """(M,) true depths (m) of ``point_ids`` in keyframe ``keyframe_index``."""
        t = self.cam_from_world[keyframe_index]
        p = self.landmarks_world[list(point_ids)]
        return transform_points(t, p)[:, 2]


def simulate_session(
    rng: np.random.Generator,
    *,
    n_keyframes: int = 8,
    n_plane_points: int = 120,
    n_clutter_points: int = 40,
    plane_depth_m: float = 0.25,
    baseline_m: float = 0.12,
    pixel_sigma_px: float = 0.5,
    clutter_depth_range: tuple[float, float] = (0.6, 1.8),
    camera: PinholeCamera | None = None,
) -> GeometricSession:
    """Simulate a session. The first camera sits at the world origin looking down +z at the plane.
    ``clutter_depth_range``: depths of the clutter points relative to ``plane_depth_m`` (keep it outside the depth
    of field to have no clutter on the focused plane)."""
    if n_keyframes < 2:
        raise InvalidInputError(f"n_keyframes must be >= 2, got {n_keyframes}")
    cam = camera or PinholeCamera(640, 480, 500.0, 500.0, 319.5, 239.5)
    half_w = plane_depth_m * 0.5 * cam.width_px / cam.fx_px * 0.8
    half_h = plane_depth_m * 0.5 * cam.height_px / cam.fy_px * 0.8
    plane = np.column_stack([
        rng.uniform(-half_w, half_w, n_plane_points), rng.uniform(-half_h, half_h, n_plane_points),
        np.full(n_plane_points, plane_depth_m),
    ])
    clutter_z = rng.uniform(clutter_depth_range[0] * plane_depth_m, clutter_depth_range[1] * plane_depth_m,
                            n_clutter_points)
    clutter = np.column_stack([
        rng.uniform(-0.7, 0.7, n_clutter_points) * clutter_z * 0.5 * cam.width_px / cam.fx_px,
        rng.uniform(-0.7, 0.7, n_clutter_points) * clutter_z * 0.5 * cam.height_px / cam.fy_px,
        clutter_z,
    ])
    landmarks = np.vstack([plane, clutter])
    target = np.array([0.0, 0.0, plane_depth_m])
    poses = []
    for k in range(n_keyframes):
        a = k / (n_keyframes - 1)
        centre = np.array([baseline_m * a, 0.02 * np.sin(np.pi * a), 0.04 * a])
        t = look_at_cam_from_world(centre, target) if k else np.eye(4)
        if k:
            t[:3, :3] = rotation_from_axis_angle(rng.normal(0, 0.01, 3)) @ t[:3, :3]
            t[:3, 3] = -t[:3, :3] @ centre
        poses.append(t)
    poses_arr = np.array(poses)
    observations = []
    for t in poses_arr:
        pc = transform_points(t, landmarks)
        obs: dict[int, tuple[float, float]] = {}
        front = pc[:, 2] > 1e-3
        px = np.full((len(landmarks), 2), np.nan)
        px[front] = cam.project(pc[front])
        noisy = px + rng.normal(0.0, pixel_sigma_px, px.shape) if pixel_sigma_px > 0 else px
        inside = front & cam.contains(np.nan_to_num(px, nan=-1e9), margin_px=2.0)
        for i in np.flatnonzero(inside):
            obs[int(i)] = (float(noisy[i, 0]), float(noisy[i, 1]))
        observations.append(obs)
    return GeometricSession(cam, landmarks, poses_arr, tuple(observations), tuple(range(n_plane_points)),
                            float(plane_depth_m), float(pixel_sigma_px))


def initial_map_estimate(
    session: GeometricSession,
    rng: np.random.Generator,
    *,
    map_scale: float = 0.37,
    rotation_noise_rad: float = 0.01,
    translation_noise: float = 0.01,
    point_noise: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """A tracker-like initial map in map units = ``map_scale`` * metres, perturbed. Returns (cam_from_world
    (K, 4, 4), points (N, 3)); noises are relative to the scene size (plane depth). The first pose stays exact."""
    size = session.plane_depth_m * map_scale
    poses = session.cam_from_world.copy()
    poses[:, :3, 3] *= map_scale
    for k in range(1, poses.shape[0]):
        poses[k, :3, :3] = rotation_from_axis_angle(rng.normal(0, rotation_noise_rad, 3)) @ poses[k, :3, :3]
        poses[k, :3, 3] += rng.normal(0, translation_noise * size, 3)
    points = session.landmarks_world * map_scale + rng.normal(0, point_noise * size, session.landmarks_world.shape)
    return poses, points


@dataclass(frozen=True)
class ExploringSceneConfig:
    """A table-top scene explored by a moving camera (world: metres, z up, table top at z = 0).

    Landmarks are created where the camera looks: each keyframe tops its tracked points up to
    ``target_tracked_points`` (at most ``max_new_points_per_keyframe`` after the first) at random pixels, on the table (ray hits
    z = 0) or, with probability ``clutter_fraction``, on an object above it (ray hits z = h, h uniform in
    ``clutter_height_m``). A track lasts a random ``track_length_keyframes`` (inclusive range) and ends for good when
    the point leaves the image (no re-detection, no loop closure), so the map explores and new points keep being
    triangulated from short baselines: the realistic source of monocular scale drift.
    """

    pixel_sigma_px: float = 0.7
    target_tracked_points: int = 150
    max_new_points_per_keyframe: int = 80
    track_length_keyframes: tuple[int, int] = (4, 15)
    clutter_fraction: float = 0.25
    clutter_height_m: tuple[float, float] = (0.01, 0.08)
    margin_px: float = 4.0

    def __post_init__(self) -> None:
        lo, hi = self.track_length_keyframes
        if not 2 <= int(lo) <= int(hi):
            raise InvalidInputError(f"track_length_keyframes must be 2 <= low <= high, got {self.track_length_keyframes}")
        if not 0.0 <= self.clutter_fraction <= 1.0:
            raise InvalidInputError(f"clutter_fraction must be in [0, 1], got {self.clutter_fraction}")
        if self.pixel_sigma_px < 0 or int(self.target_tracked_points) < 8:
            raise InvalidInputError("pixel_sigma_px must be >= 0 and target_tracked_points >= 8")


@dataclass(frozen=True)
class ExploringSession:
    """landmarks_world: (N, 3) m; cam_from_world: (K, 4, 4); observations[k]: point_id -> noisy (x_px, y_px);
    first_keyframe: (N,) keyframe index where each landmark was created; is_clutter: (N,) bool."""

    camera: PinholeCamera
    landmarks_world: np.ndarray
    cam_from_world: np.ndarray
    observations: tuple[dict[int, tuple[float, float]], ...]
    first_keyframe: np.ndarray
    is_clutter: np.ndarray
    pixel_sigma_px: float

    @property
    def n_keyframes(self) -> int:
        return int(self.cam_from_world.shape[0])

    def depths_in(self, keyframe_index: int, point_ids) -> np.ndarray:
        """(M,) true depths (m) of ``point_ids`` in keyframe ``keyframe_index``."""
        t = self.cam_from_world[keyframe_index]
        return transform_points(t, self.landmarks_world[list(point_ids)])[:, 2]


def simulate_exploring_session(rng: np.random.Generator, cam_from_world: np.ndarray, camera: PinholeCamera,
                               config: ExploringSceneConfig = ExploringSceneConfig()) -> ExploringSession:
    """Simulate the landmarks and noisy tracks of a table-top session along keyframe poses ``cam_from_world``
    (K, 4, 4) (see :class:`ExploringSceneConfig`). Cameras must be above the table (z > clutter heights)."""
    poses = np.asarray(cam_from_world, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or poses.shape[0] < 2 or not np.all(np.isfinite(poses)):
        raise InvalidInputError(f"cam_from_world must be finite (K >= 2, 4, 4), got shape {poses.shape}")
    landmarks: list[np.ndarray] = []
    first: list[int] = []
    clutter: list[bool] = []
    ends: list[int] = []
    active: list[int] = []
    observations = []
    lo, hi = (int(v) for v in config.track_length_keyframes)
    for k, t in enumerate(poses):
        obs: dict[int, tuple[float, float]] = {}
        if active:
            pc = transform_points(t, np.array([landmarks[i] for i in active]))
            front = pc[:, 2] > 1e-3
            px = np.full((len(active), 2), -1e9)
            px[front] = camera.project(pc[front])
            ok = front & camera.contains(px, margin_px=config.margin_px)
            keep = []
            for i, visible, p in zip(active, ok, px):
                if visible and k <= ends[i]:
                    keep.append(i)
                    obs[i] = tuple(p + rng.normal(0.0, config.pixel_sigma_px, 2)) if config.pixel_sigma_px else tuple(p)
            active = keep
        cap = int(config.max_new_points_per_keyframe) if k else int(config.target_tracked_points)
        n_new = min(cap, max(0, int(config.target_tracked_points) - len(active)))
        world_from_cam_r, centre = t[:3, :3].T, camera_centre(t)
        m = config.margin_px
        px_new = np.column_stack([rng.uniform(m, camera.width_px - 1 - m, n_new),
                                  rng.uniform(m, camera.height_px - 1 - m, n_new)])
        rays = world_from_cam_r @ camera.unproject(px_new, 1.0).T  # (3, n) world directions
        for j in range(n_new):
            is_obj = bool(rng.random() < config.clutter_fraction)
            height = float(rng.uniform(*config.clutter_height_m)) if is_obj else 0.0
            if rays[2, j] >= -1e-6 or centre[2] <= height:
                continue  # the ray does not go down to the table / object
            point = centre + rays[:, j] * (height - centre[2]) / rays[2, j]
            i = len(landmarks)
            landmarks.append(point)
            first.append(k)
            clutter.append(is_obj)
            ends.append(k + int(rng.integers(lo, hi + 1)) - 1)
            active.append(i)
            obs[i] = tuple(px_new[j] + rng.normal(0.0, config.pixel_sigma_px, 2)) if config.pixel_sigma_px else \
                tuple(px_new[j])
        observations.append({i: (float(x), float(y)) for i, (x, y) in obs.items()})
    return ExploringSession(camera, np.array(landmarks).reshape(-1, 3), poses, tuple(observations), np.array(first),
                            np.array(clutter, dtype=bool), float(config.pixel_sigma_px))

