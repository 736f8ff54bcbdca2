"""Metre: the metric distance between two image points, after scale initialisation (the paper's demo app).

Each clicked pixel is lifted to 3D on the metric map: the map points whose projections fall within ``radius_px`` of
it give a local depth (their median); the pixel is back-projected at that depth. The distance between the two lifted
points is the measurement. Its sigma combines the map's relative scale sigma (it scales every distance) with the
spread of the local depths (each point's depth sigma from the neighbours' median absolute deviation).
As the paper's app does, the pair can then be followed with pyramidal Lucas-Kanade over the next frames and the
distance re-measured in each, which should stay constant: :func:`measure_along` is that workflow on a recording whose
metric trajectory and map a SLAM computed (the ``slamscale measure`` command runs the reference pipeline, then only
calls it). Its expected failures are statuses (:class:`MetreStatus`), each with a reason.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, Iterable

import cv2
import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from slamscale.geometry import invert_rigid, transform_points
from slamscale.sequences.base import nearest_indices
from slamscale.stats import MAD_TO_STD
from slamscale.trajectory import Trajectory
from slamscale.validate import finite_array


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
    pc = transform_points(cam_from_world, points_world)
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


# --- the Metre workflow on a recording ----------------------------------------------------------------------------
class MetreStatus(enum.Enum):
    OK = "ok"
    NO_POSE = "no_pose"  # the first frame has no tracked pose
    NOT_MEASURABLE = "not_measurable"  # the first frame's measurement failed (see its Measurement)


@dataclass(frozen=True)
class FrameMeasurement:
    """The pair at one frame (its pixels where LK followed it) and the measurement there."""

    frame_index: int
    pixel_a: tuple[float, float]
    pixel_b: tuple[float, float]
    measurement: Measurement

    def to_dict(self) -> dict[str, Any]:
        m = self.measurement
        ok = m.status is MeasureStatus.OK
        return {"frame": self.frame_index, "point_a_px": list(self.pixel_a), "point_b_px": list(self.pixel_b),
                "status": m.status.value, "distance_mm": m.distance_mm if ok else None,
                "sigma_mm": m.sigma_mm if ok else None, **({} if ok else {"reason": m.reason})}


@dataclass(frozen=True)
class MetreResult:
    """The measurement at the first frame and along the followed frames (``frames[0]`` is the first frame when
    OK); stopped: why following ended before ``follow_requested`` frames (None when it did not)."""

    status: MetreStatus
    reason: str
    frames: tuple[FrameMeasurement, ...]
    scale_relative_sigma: float
    follow_requested: int
    stopped: str | None = None

    @property
    def followed_frames(self) -> int:
        return max(len(self.frames) - 1, 0)

    def distances_mm(self) -> np.ndarray:
        """The distances of the frames that measured one."""
        return np.array([f.measurement.distance_mm for f in self.frames
                         if f.measurement.status is MeasureStatus.OK])

    def to_dict(self) -> dict[str, Any]:
        return {"measurements": [f.to_dict() for f in self.frames], "scale_relative_sigma": self.scale_relative_sigma,
                "follow_requested": self.follow_requested, "followed_frames": self.followed_frames,
                "follow_stopped": self.stopped}


def map_scale_relative_sigma(relative_sigmas: Iterable[float]) -> float:
    """The relative sigma of a metric map's scale from those of the DFF observations it rests on: the best one's
    (a conservative bound: the map is at least as sure of its scale as of its most precise observation)."""
    values = [float(v) for v in relative_sigmas if math.isfinite(v)]
    if not values:
        raise InvalidInputError("no DFF observation with a finite relative sigma: the map has no metric scale")
    return min(values)


def measure_along(sequence, trajectory: Trajectory, points_world: np.ndarray, camera: PinholeCamera, *,
                  frame_index: int, pixel_a, pixel_b, follow: int = 30, scale_relative_sigma: float = 0.0,
                  radius_px: float = 25.0, min_support: int = 3, max_time_difference_s: float = 1e-6) -> MetreResult:
    """Measure the distance between two pixels of frame ``frame_index`` of ``sequence`` and follow the pair with
    pyramidal LK over the next ``follow`` frames, re-measuring in each.

    trajectory: the metric world_from_cam poses a SLAM tracked on the sequence (frames are matched to poses by frame
    time, within ``max_time_difference_s``); points_world: (N, 3) its metric map; camera: the undistorted camera of
    the images (``sequence.image(i, undistort=True)``). Following stops where the tracker lost the camera, LK lost
    the pair or the sequence ends (``stopped``). Status NO_POSE / NOT_MEASURABLE when the first frame cannot be
    measured. A frame outside the sequence is a caller error (InvalidInputError).
    """
    n = len(sequence)
    if isinstance(frame_index, bool) or not isinstance(frame_index, (int, np.integer)) or not 0 <= frame_index < n:
        raise InvalidInputError(f"frame_index {frame_index!r} is outside the sequence's {n} frames")
    if isinstance(follow, bool) or not isinstance(follow, (int, np.integer)) or follow < 0:
        raise InvalidInputError(f"follow must be an integer >= 0, got {follow!r}")
    pa = finite_array("pixel_a", pixel_a, (2,))
    pb = finite_array("pixel_b", pixel_b, (2,))
    last = min(n, int(frame_index) + 1 + int(follow))
    frames = list(range(int(frame_index), last))
    poses = _cam_from_world_at(trajectory, np.asarray(sequence.timestamps_s)[frames], max_time_difference_s)
    if poses[0] is None:
        return MetreResult(MetreStatus.NO_POSE, f"frame {frame_index} has no tracked pose", (), scale_relative_sigma,
                           int(follow))
    tracks = follow_pair([sequence.image(i, grey=True, undistort=True) for i in frames], pa, pb)
    out: list[FrameMeasurement] = []
    stopped = None
    for k, i in enumerate(frames):
        if poses[k] is None or not np.all(np.isfinite(tracks[k])):
            stopped = (f"the tracker lost the camera at frame {i}" if poses[k] is None else
                       f"pyramidal LK lost the pair at frame {i}")
            break
        m = measure_distance(camera, poses[k], points_world, tracks[k, 0], tracks[k, 1],
                             scale_relative_sigma=scale_relative_sigma, radius_px=radius_px, min_support=min_support)
        if k == 0 and m.status is not MeasureStatus.OK:
            return MetreResult(MetreStatus.NOT_MEASURABLE, f"cannot measure at frame {i}: {m.reason}",
                               (FrameMeasurement(i, tuple(tracks[k, 0]), tuple(tracks[k, 1]), m),),
                               scale_relative_sigma, int(follow))
        out.append(FrameMeasurement(i, (float(tracks[k, 0, 0]), float(tracks[k, 0, 1])),
                                    (float(tracks[k, 1, 0]), float(tracks[k, 1, 1])), m))
    if stopped is None and last < int(frame_index) + 1 + int(follow):
        stopped = f"the sequence ends at frame {n - 1}"
    return MetreResult(MetreStatus.OK, "", tuple(out), scale_relative_sigma, int(follow), stopped)


def _cam_from_world_at(trajectory: Trajectory, times_s: np.ndarray, tolerance_s: float) -> list[np.ndarray | None]:
    """The cam_from_world (4, 4) of the trajectory pose at each time (None where none lies within tolerance)."""
    if trajectory is None or len(trajectory) == 0:
        return [None] * len(times_s)
    k = nearest_indices(trajectory.timestamps_s, times_s)
    poses, where = np.unique(k, return_inverse=True)
    cam_from_world = invert_rigid(trajectory.take(poses).world_from_cam())[where]
    near = np.abs(trajectory.timestamps_s[k] - times_s) <= tolerance_s
    return [T if ok else None for T, ok in zip(cam_from_world, near)]
