"""GTSAM factors that put a DFF observation into any factor graph.

Conventions: a ``gtsam.Pose3`` in a graph is world_from_cam (camera frame x right, y down, z forward); OpenCV,
pycolmap and ``tracker.interfaces`` use cam_from_world (4, 4). Convert at the boundary with
``pose3_from_cam_from_world`` / ``cam_from_world_from_pose3``. Depth is z in the camera frame. Distances in the graph
are metres; DFF distances arrive in mm and go through ``slamscale.scale.metres_from_mm``.

Jacobians follow GTSAM's Pose3 tangent convention: xi = (omega, v), retract(xi) = pose * Exp(xi), so a camera-frame
point q = R^T (p - t) moves by dq = [q]x omega - v; d(R^T (p - t))/dp = R^T.

Two forms of the paper's constraint:
- ``focused_depth_factor``: the depth of a map point in the focused keyframe equals the DFF distance u.
- ``two_point_distance_factor``: the distance between two focused-plane points equals s * pixel distance, with
  s = u / f_px the scale unit of eq. (2) (s = h / h' with h = u tan(fov / 2), h' = half the image size in px).
"""

from __future__ import annotations

import enum
import math
from typing import Callable, Sequence

import gtsam
import numpy as np

from slamscale.validate import finite_array, positive_float
from slamscale.errors import InvalidInputError
from slamscale.focused_plane import DffMetricObservation
from slamscale.scale import metres_from_mm
from slamscale.stats import HUBER_K

__all__ = [
    "DffMetricObservation",
    "cam_from_world_from_pose3",
    "factors_for_observation",
    "focused_depth_error",
    "focused_depth_factor",
    "metres_from_mm",
    "metric_distance_between_pixels_m",
    "pose3_from_cam_from_world",
    "reading_depth_factor",
    "robust_noise",
    "two_point_distance_error",
    "two_point_distance_factor",
    "two_point_factors_for_observation",
]


def pose3_from_cam_from_world(cam_from_world: np.ndarray) -> gtsam.Pose3:
    """cam_from_world (4, 4) (OpenCV) -> gtsam.Pose3 world_from_cam (graph convention)."""
    t = finite_array("cam_from_world", cam_from_world, (4, 4))
    if not np.allclose(t[3], [0, 0, 0, 1]) or not np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-6):
        raise InvalidInputError("cam_from_world must be a rigid (4, 4) transform with an orthonormal rotation")
    r = t[:3, :3]
    return gtsam.Pose3(gtsam.Rot3(r.T), -r.T @ t[:3, 3])


def cam_from_world_from_pose3(world_from_cam: gtsam.Pose3) -> np.ndarray:
    """gtsam.Pose3 world_from_cam -> cam_from_world (4, 4) float64."""
    return np.asarray(world_from_cam.inverse().matrix(), dtype=np.float64)


class RobustKernel(enum.Enum):
    """The m-estimator of a robust factor: Huber bounds an outlier's influence; Cauchy (redescending) also shrinks
    it."""

    HUBER = "huber"
    CAUCHY = "cauchy"


_KERNELS = {RobustKernel.HUBER: gtsam.noiseModel.mEstimator.Huber,
            RobustKernel.CAUCHY: gtsam.noiseModel.mEstimator.Cauchy}


def robust_noise(sigma: float, dim: int = 1, robust: bool = True, robust_k: float = HUBER_K,
                 kernel: RobustKernel = RobustKernel.HUBER) -> gtsam.noiseModel.Base:
    """Isotropic Gaussian noise of ``sigma`` (same unit as the error), optionally wrapped in an m-estimator
    (``kernel``, ``robust_k`` in sigmas) so that one wrong reading is down-weighted instead of wrecking the map."""
    base = gtsam.noiseModel.Isotropic.Sigma(dim, positive_float("sigma", sigma))
    if not robust:
        return base
    if kernel not in _KERNELS:
        raise InvalidInputError(f"kernel must be a RobustKernel ({', '.join(k.name for k in RobustKernel)}), "
                                f"got {kernel!r}")
    return gtsam.noiseModel.Robust.Create(_KERNELS[kernel].Create(positive_float("robust_k", robust_k)), base)


def focused_depth_error(world_from_cam: gtsam.Pose3, point_world: np.ndarray, depth_m: float,
                        jacobians: list | None = None) -> np.ndarray:
    """Error z_cam - depth_m (1,); fills ``jacobians`` = [d/dpose (1, 6), d/dpoint (1, 3)] when given."""
    r = world_from_cam.rotation().matrix()
    t = world_from_cam.translation()
    q = r.T @ (np.asarray(point_world, dtype=np.float64) - t)
    if jacobians is not None:
        jacobians[0] = np.array([[-q[1], q[0], 0.0, 0.0, 0.0, -1.0]])
        jacobians[1] = r[:, 2].reshape(1, 3).copy()
    return np.array([q[2] - depth_m])


def focused_depth_factor(pose_key: int, point_key: int, depth_m: float, sigma_m: float, robust: bool = True,
                         robust_k: float = HUBER_K, kernel: RobustKernel = RobustKernel.HUBER) -> gtsam.CustomFactor:
    """Factor: the depth (camera z) of the Point3 at ``point_key`` seen from the Pose3 (world_from_cam) at
    ``pose_key`` equals ``depth_m`` with 1-sigma ``sigma_m``."""
    depth = positive_float("depth_m", depth_m)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(this.keys()[0])
        point = values.atPoint3(this.keys()[1])
        return focused_depth_error(pose, point, depth, jacobians)

    return gtsam.CustomFactor(robust_noise(sigma_m, 1, robust, robust_k, kernel), [pose_key, point_key], error)


def two_point_distance_error(point_a: np.ndarray, point_b: np.ndarray, distance_m: float,
                             jacobians: list | None = None) -> np.ndarray:
    """Error |a - b| - distance_m (1,); fills ``jacobians`` = [d/da (1, 3), d/db (1, 3)] when given."""
    diff = np.asarray(point_a, dtype=np.float64) - np.asarray(point_b, dtype=np.float64)
    norm = float(np.linalg.norm(diff))
    if jacobians is not None:
        unit = diff / norm if norm > 1e-12 else np.zeros(3)
        jacobians[0] = unit.reshape(1, 3)
        jacobians[1] = -unit.reshape(1, 3)
    return np.array([norm - distance_m])


def two_point_distance_factor(point_key_a: int, point_key_b: int, distance_m: float, sigma_m: float,
                              robust: bool = True, robust_k: float = HUBER_K,
                              kernel: RobustKernel = RobustKernel.HUBER) -> gtsam.CustomFactor:
    """Factor: the distance between two map points (Point3) equals ``distance_m`` with 1-sigma ``sigma_m``."""
    distance = positive_float("distance_m", distance_m)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        a = values.atPoint3(this.keys()[0])
        b = values.atPoint3(this.keys()[1])
        return two_point_distance_error(a, b, distance, jacobians)

    return gtsam.CustomFactor(robust_noise(sigma_m, 1, robust, robust_k, kernel), [point_key_a, point_key_b], error)


def metric_distance_between_pixels_m(pixel_a: Sequence[float], pixel_b: Sequence[float], focus_distance_mm: float,
                                     focal_length_px: float | Sequence[float]) -> float:
    """Eq. (2): metric distance between two points on the fronto-parallel focused plane at ``focus_distance_mm``.

    The scale unit s = h[mm] / h'[px] = u tan(fov / 2) / (size_px / 2) = u / f_px (mm per pixel); the distance is
    s times the pixel distance (per axis when fx != fy). ``focal_length_px``: f or (fx, fy), the effective focal
    length at this focus (focus breathing).
    """
    a = finite_array("pixel_a", pixel_a, (2,))
    b = finite_array("pixel_b", pixel_b, (2,))
    u_m = metres_from_mm(positive_float("focus_distance_mm", focus_distance_mm))
    f = np.atleast_1d(finite_array("focal_length_px", focal_length_px))
    f = np.repeat(f, 2) if f.size == 1 else f
    if f.size != 2 or np.any(f <= 0):
        raise InvalidInputError(f"focal_length_px must be f or (fx, fy) > 0, got {focal_length_px!r}")
    return float(np.linalg.norm((a - b) * u_m / f))


def factors_for_observation(obs: DffMetricObservation, pose_key_fn: Callable[[int], int],
                            point_key_fn: Callable[[int], int], robust: bool = True,
                            robust_k: float = HUBER_K,
                            kernel: RobustKernel = RobustKernel.HUBER) -> list[gtsam.NonlinearFactor]:
    """One ``focused_depth_factor`` per point of ``obs``, each with sigma = ``obs.factor_sigma_mm`` in metres: the DFF
    sigma (shared by the points, hence times sqrt(N)) combined with the point's possible deviation within the depth
    of field."""
    if not isinstance(obs, DffMetricObservation):
        raise InvalidInputError(f"expected a DffMetricObservation, got {type(obs).__name__}")
    depth_m = metres_from_mm(obs.distance_mm)
    sigma_m = metres_from_mm(obs.factor_sigma_mm)
    pose_key = pose_key_fn(obs.keyframe_id)
    return [focused_depth_factor(pose_key, point_key_fn(pid), depth_m, sigma_m, robust, robust_k, kernel)
            for pid in obs.point_ids]


def two_point_factors_for_observation(obs: DffMetricObservation, point_key_fn: Callable[[int], int],
                                      pixel_sigma_px: float = 1.0, robust: bool = True,
                                      robust_k: float = HUBER_K,
                            kernel: RobustKernel = RobustKernel.HUBER) -> list[gtsam.NonlinearFactor]:
    """The paper's two-point form: one ``two_point_distance_factor`` per consecutive pair of points of ``obs``.

    Needs ``obs.pixels_px`` and ``obs.focal_length_px``. Sigma of each distance d: hypot(d * sigma_u / u,
    u / f * sqrt(2) * pixel_sigma_px), with sigma_u the per-point sigma (DFF and depth of field).
    """
    if obs.pixels_px is None or obs.focal_length_px is None:
        raise InvalidInputError("two-point factors need obs.pixels_px and obs.focal_length_px")
    positive_float("pixel_sigma_px", pixel_sigma_px)
    u_m = metres_from_mm(obs.distance_mm)
    rel = obs.point_sigma_mm / obs.distance_mm
    f_mean = math.sqrt(obs.focal_length_px[0] * obs.focal_length_px[1])
    out: list[gtsam.NonlinearFactor] = []
    for i in range(len(obs.point_ids) - 1):
        d = metric_distance_between_pixels_m(obs.pixels_px[i], obs.pixels_px[i + 1], obs.distance_mm,
                                             obs.focal_length_px)
        if d <= 0:
            continue
        sigma = math.hypot(d * rel, u_m / f_mean * math.sqrt(2.0) * pixel_sigma_px)
        out.append(two_point_distance_factor(point_key_fn(obs.point_ids[i]), point_key_fn(obs.point_ids[i + 1]),
                                             d, sigma, robust, robust_k, kernel))
    return out


def _sqrt_loss(e: np.ndarray, kernel: RobustKernel | None, k: float) -> tuple[np.ndarray, np.ndarray]:
    """(sign(e) sqrt(2 rho(e)), its derivative) per component of the whitened error e: least squares on this
    vector minimises sum rho(e_i), the m-estimator cost (kernel None: rho = e^2 / 2, plain least squares)."""
    if kernel is None:
        return e, np.ones_like(e)
    a = np.abs(e)
    if kernel is RobustKernel.HUBER:
        rho = np.where(a <= k, 0.5 * e * e, k * a - 0.5 * k * k)
        drho_abs = np.where(a <= k, a, k)  # sign(e) rho'(e)
    else:  # cauchy
        rho = 0.5 * k * k * np.log1p((e / k) ** 2)
        drho_abs = a / (1.0 + (e / k) ** 2)
    s = np.sqrt(2.0 * rho)
    with np.errstate(divide="ignore", invalid="ignore"):
        deriv = np.where(s > 1e-12, drho_abs / s, 1.0)
    return np.sign(e) * s, deriv


def reading_depth_factor(pose_key: int, point_keys: list[int], depth_m: float, sigma_m: float,
                         kernel: RobustKernel | None = RobustKernel.HUBER,
                         robust_k: float = HUBER_K) -> gtsam.CustomFactor:
    """One factor for all points of a DFF reading: the depth of each Point3 in the Pose3 (world_from_cam) equals
    ``depth_m`` with 1-sigma ``sigma_m``, each point with its own m-estimator (``kernel``, None for none) in
    square-root-loss form, so the cost is the same as one ``slamscale.factors.focused_depth_factor`` per point.

    Why: GTSAM's optimisers hand every Python CustomFactor a copy of the whole Values, so N per-point factors cost
    O(N * variables) per iteration; one factor per reading divides that by the number of points."""
    if not (math.isfinite(depth_m) and depth_m > 0 and math.isfinite(sigma_m) and sigma_m > 0):
        raise InvalidInputError(f"depth_m and sigma_m must be finite and > 0, got {depth_m}, {sigma_m}")
    if kernel is not None and not isinstance(kernel, RobustKernel):
        raise InvalidInputError(f"kernel must be a RobustKernel or None, got {kernel!r}")
    keys = [pose_key] + list(point_keys)
    n = len(point_keys)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(keys[0])
        raw = np.empty(n)
        jac_pose = np.empty((n, 6)) if jacobians is not None else None
        jac_points = []
        for i, key in enumerate(keys[1:]):
            jac = [None, None] if jacobians is not None else None
            raw[i] = focused_depth_error(pose, values.atPoint3(key), depth_m, jac)[0]
            if jac is not None:
                jac_pose[i] = jac[0][0]
                jac_points.append(jac[1][0])
        out, deriv = _sqrt_loss(raw / sigma_m, kernel, robust_k)
        if jacobians is not None:
            scale = deriv / sigma_m
            jacobians[0] = jac_pose * scale[:, None]
            for i in range(n):
                block = np.zeros((n, 3))
                block[i] = jac_points[i] * scale[i]
                jacobians[i + 1] = block
        return out

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(n), keys, error)
