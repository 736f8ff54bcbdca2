"""Metre: the metric distance between two image points, after scale initialisation (the paper's demo app).

Each clicked pixel is lifted to 3D on the metric map: the map points whose projections fall within ``radius_px`` of
it give a local depth (their median); the pixel is back-projected at that depth. The distance between the two lifted
points is the measurement. Its sigma combines the map's relative scale sigma (it scales every distance) with the
spread of the local depths (each point's depth sigma from the neighbours' median absolute deviation).
As the paper's app does, the pair can then be followed with pyramidal Lucas-Kanade over the next frames and the
distance re-measured in each, which should stay constant.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import cv2
import numpy as np

from slamscale._validate import finite_array
from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from slamscale.stats import MAD_TO_STD


class MeasureStatus(enum.Enum):
    OK = "ok"
    NO_MAP_POINTS_NEAR = "no_map_points_near"
    OUTSIDE_IMAGE = "outside_image"


@dataclass(frozen=True)
class Measurement:
    status: MeasureStatus
    reason: str
    distance_mm: float
    sigma_mm: float
    points_cam_m: np.ndarray | None = None  # (2, 3) the two lifted points in the camera frame
    n_support: tuple[int, int] = (0, 0)


def _lift(camera, cam_from_world, points_world, pixel, radius_px, min_support):
    pc = points_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    front = pc[:, 2] > 1e-9
    pc = pc[front]
    if len(pc) == 0:
        return None, 0, math.nan
    uv = camera.project(pc)
    d = np.linalg.norm(uv - pixel, axis=1)
    near = d <= radius_px
    if near.sum() < min_support:
        return None, int(near.sum()), math.nan
    depths = pc[near, 2]
    z = float(np.median(depths))
    mad = float(np.median(np.abs(depths - z))) * MAD_TO_STD
    z_sigma = mad / math.sqrt(near.sum())
    return camera.unproject(pixel.reshape(1, 2), z)[0], int(near.sum()), z_sigma


def measure_distance(camera: PinholeCamera, cam_from_world: np.ndarray, points_world: np.ndarray,
                     pixel_a, pixel_b, *, scale_relative_sigma: float = 0.0, radius_px: float = 25.0,
                     min_support: int = 3) -> Measurement:
    """Distance in mm between two undistorted pixels of a frame with pose ``cam_from_world`` (4, 4) on a metric map
    ``points_world`` (N, 3) in metres."""
    T = finite_array("cam_from_world", cam_from_world, (4, 4))
    pts = finite_array("points_world", points_world, (None, 3))
    pa = finite_array("pixel_a", pixel_a, (2,))
    pb = finite_array("pixel_b", pixel_b, (2,))
    if scale_relative_sigma < 0 or not math.isfinite(scale_relative_sigma):
        raise InvalidInputError(f"scale_relative_sigma must be finite and >= 0, got {scale_relative_sigma}")
    inside = camera.contains(np.stack([pa, pb]))
    if not inside.all():
        return Measurement(MeasureStatus.OUTSIDE_IMAGE, f"point(s) outside the {camera.width_px}x{camera.height_px} "
                           "image", math.nan, math.nan)
    a, na, sa = _lift(camera, T, pts, pa, radius_px, min_support)
    b, nb, sb = _lift(camera, T, pts, pb, radius_px, min_support)
    if a is None or b is None:
        return Measurement(MeasureStatus.NO_MAP_POINTS_NEAR, f"fewer than {min_support} map points within "
                           f"{radius_px:g} px of a point (support {na}, {nb})", math.nan, math.nan, n_support=(na, nb))
    distance_m = float(np.linalg.norm(a - b))
    # each lifted point moves along its ray by its depth sigma: propagate to the distance numerically
    unit = (a - b) / max(distance_m, 1e-12)
    da = abs(float(unit @ (a / a[2]))) * sa
    db = abs(float(unit @ (b / b[2]))) * sb
    sigma_m = math.sqrt((scale_relative_sigma * distance_m) ** 2 + da**2 + db**2)
    return Measurement(MeasureStatus.OK, "", 1000.0 * distance_m, 1000.0 * sigma_m, np.stack([a, b]), (na, nb))


def follow_pair(images, pixel_a, pixel_b, *, win_size: int = 21, max_level: int = 3) -> np.ndarray:
    """Track two pixels through ``images`` (grey uint8) with pyramidal LK. Returns (len(images), 2, 2) positions,
    NaN from the first frame where a point is lost (forward-backward error > 1 px)."""
    out = np.full((len(images), 2, 2), np.nan)
    pts = np.array([pixel_a, pixel_b], dtype=np.float32).reshape(-1, 1, 2)
    out[0] = pts.reshape(2, 2)
    lk = dict(winSize=(win_size, win_size), maxLevel=max_level,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    alive = np.array([True, True])
    for i in range(1, len(images)):
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(images[i - 1], images[i], pts, None, **lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(images[i], images[i - 1], nxt, None, **lk)
        fb = np.linalg.norm((back - pts).reshape(-1, 2), axis=1)
        alive &= (st.ravel() == 1) & (st2.ravel() == 1) & (fb < 1.0)
        pts = nxt
        cur = nxt.reshape(2, 2).astype(float)
        cur[~alive] = np.nan
        out[i] = cur
    return out
