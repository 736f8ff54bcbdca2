"""The plug-in API: what an AR host with its own SLAM calls to get a metric scale from the autofocus.

Three entry points, from the least to the most integrated:

* :func:`estimate_metric_scale` - a host gives, per focused keyframe, its pose, the map points it sees and the
  FocusReading of its camera API; it gets a :class:`~slamscale.scale.ScaleEstimate` (metres per map unit, sigma,
  the points used, status and reason). No GTSAM needed.
* :func:`dff_factors` - a host with a GTSAM graph gets the factors to add (one depth factor per focused point).
* :func:`metric_reconstruction` - a pycolmap Reconstruction (up to scale) plus focus readings per image name gives a
  metric copy of the reconstruction.

Conventions: cam_from_world (4, 4) maps world points into the camera (x right, y down, z forward); points_world maps
point id -> (3,) in map units; roi_px is the autofocus window (x, y, w, h) in undistorted pixels; distances in mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.camera_api import FocusReading, reading_to_distance
from slamscale.errors import InvalidInputError
from slamscale.focused_plane import FocusedPlaneSelection, select_focused_points
from slamscale.lens import ThinLens
from slamscale.scale import ScaleConfig, ScaleEstimate, ScaleStatus, estimate_scale


@dataclass(frozen=True, eq=False)
class FocusedKeyframe:
    """One keyframe of the host's map at which the camera reported a focus reading."""

    keyframe_id: int
    cam_from_world: np.ndarray  # (4, 4)
    points_world: Mapping[int, np.ndarray]  # point_id -> (3,), the map points this keyframe observes
    reading: FocusReading


def select_for_keyframe(keyframe: FocusedKeyframe, *, camera: PinholeCamera, lens: ThinLens, roi_px,
                        model=None, coc_mm: float | None = None, position_sigma: float | None = None,
                        min_points: int = 3) -> FocusedPlaneSelection:
    """The map points of ``keyframe`` on its focused plane (inside the AF window, within the depth of field)."""
    distance_mm, sigma_mm = reading_to_distance(keyframe.reading, model, position_sigma=position_sigma)
    if not math.isfinite(distance_mm):
        raise InvalidInputError(f"keyframe {keyframe.keyframe_id}: the focus reading is at infinity; it carries no "
                                "distance to scale with")
    coc = coc_mm if coc_mm is not None else 2.0 * lens.focal_length_mm / camera.fx_px
    dof = lens.depth_of_field_mm(distance_mm, coc)
    return select_focused_points(keyframe_id=keyframe.keyframe_id, cam_from_world=keyframe.cam_from_world,
                                 points_world=keyframe.points_world, camera=camera, roi_px=roi_px,
                                 distance_mm=distance_mm, sigma_mm=sigma_mm, depth_of_field_mm=dof,
                                 min_points=min_points)


def estimate_metric_scale(keyframes: Sequence[FocusedKeyframe], *, camera: PinholeCamera, lens: ThinLens, roi_px,
                          model=None, coc_mm: float | None = None, position_sigma: float | None = None,
                          min_points: int = 3, config: ScaleConfig = ScaleConfig()) -> ScaleEstimate:
    """Metres per map unit from one or more focused keyframes, robust to a wrong reading, with its sigma.

    ``model`` converts unit-less readings (motor counts, Apple's 0..1, uncalibrated dioptres): a
    slamscale.calibration model. ``coc_mm`` (circle of confusion for the depth of field) defaults to two pixels.
    Keyframes whose focused plane has too few points are reported in ``rejection_reasons``.
    """
    observations, reasons = [], {}
    for kf in keyframes:
        sel = select_for_keyframe(kf, camera=camera, lens=lens, roi_px=roi_px, model=model, coc_mm=coc_mm,
                                  position_sigma=position_sigma, min_points=min_points)
        if sel.observation is None:
            reasons[kf.keyframe_id] = f"{sel.status.value}: {sel.reason}"
        else:
            observations.append(sel.to_scale_observation())
    if not observations:
        status = ScaleStatus.NO_OBSERVATIONS if not keyframes else ScaleStatus.TOO_FEW_POINTS
        why = "no focused keyframes given" if not keyframes else "; ".join(f"{k}: {v}" for k, v in reasons.items())
        return ScaleEstimate(status, why, observations_rejected=tuple(reasons), rejection_reasons=reasons)
    estimate = estimate_scale(observations, config)
    if reasons:
        merged = dict(estimate.rejection_reasons)
        merged.update(reasons)
        from dataclasses import replace

        estimate = replace(estimate, observations_rejected=tuple(estimate.observations_rejected) + tuple(reasons),
                           rejection_reasons=merged)
    return estimate


def dff_factors(keyframe: FocusedKeyframe, *, camera: PinholeCamera, lens: ThinLens, roi_px,
                pose_key: Callable[[int], int], point_key: Callable[[int], int], model=None,
                coc_mm: float | None = None, position_sigma: float | None = None, min_points: int = 3,
                robust: bool = True) -> list:
    """GTSAM factors for one focused keyframe: the depth of each focused point in that keyframe's camera equals the
    DFF distance (metres), robust (Huber). ``pose_key(keyframe_id)`` / ``point_key(point_id)`` give the host's
    gtsam keys of the Pose3 (world_from_cam) and Point3 variables. Empty when too few points are on the plane."""
    from slamscale.factors import factors_for_observation

    sel = select_for_keyframe(keyframe, camera=camera, lens=lens, roi_px=roi_px, model=model, coc_mm=coc_mm,
                              position_sigma=position_sigma, min_points=min_points)
    if sel.observation is None:
        return []
    return factors_for_observation(sel.observation, pose_key, point_key, robust=robust)


def _camera_of(rec, camera_id: int) -> PinholeCamera:
    cam = rec.cameras[camera_id]
    model = str(cam.model.name if hasattr(cam.model, "name") else cam.model)
    p = np.asarray(cam.params, dtype=float)
    if model == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    elif model == "PINHOLE":
        fx, fy, cx, cy = p[:4]
    else:
        raise InvalidInputError(f"camera {camera_id} has model {model}: undistort the images first "
                                "(pycolmap.undistort_images) so the reconstruction uses PINHOLE cameras")
    return PinholeCamera(int(cam.width), int(cam.height), float(fx), float(fy), float(cx), float(cy))


def metric_reconstruction(reconstruction, readings: Mapping[str, FocusReading], *, lens: ThinLens, model=None,
                          roi_fraction: float = 0.25, coc_mm: float | None = None,
                          position_sigma: float | None = None, min_points: int = 3):
    """A metric copy of a pycolmap Reconstruction from focus readings keyed by image name.

    The AF window is the centre ``roi_fraction`` of each image. Returns (metric_reconstruction, ScaleEstimate);
    when the estimate is not OK the copy is not scaled and the estimate says why.
    """
    import pycolmap

    focused: list[FocusedKeyframe] = []
    cameras: dict[int, PinholeCamera] = {}
    for name, reading in readings.items():
        image = reconstruction.find_image_with_name(name)
        if image is None or not image.has_pose:
            raise InvalidInputError(f"image {name!r} is not a registered image of the reconstruction")
        cam = cameras.setdefault(image.camera_id, _camera_of(reconstruction, image.camera_id))
        T = np.eye(4)
        T[:3, :] = image.cam_from_world().matrix() if callable(image.cam_from_world) else image.cam_from_world.matrix()
        pts = {int(p.point3D_id): np.asarray(reconstruction.points3D[p.point3D_id].xyz, dtype=float)
               for p in image.points2D if p.has_point3D()}
        focused.append(FocusedKeyframe(int(image.image_id), T, pts, reading))
    if not focused:
        return pycolmap.Reconstruction(reconstruction), ScaleEstimate(ScaleStatus.NO_OBSERVATIONS, "no readings")
    cam = next(iter(cameras.values()))
    w, h = cam.width_px * roi_fraction, cam.height_px * roi_fraction
    roi = ((cam.width_px - w) / 2.0, (cam.height_px - h) / 2.0, w, h)
    estimate = estimate_metric_scale(focused, camera=cam, lens=lens, roi_px=roi, model=model, coc_mm=coc_mm,
                                     position_sigma=position_sigma, min_points=min_points)
    metric = pycolmap.Reconstruction(reconstruction)
    if estimate.status is ScaleStatus.OK:
        metric.transform(pycolmap.Sim3d(float(estimate.scale), pycolmap.Rotation3d(), np.zeros(3)))
    return metric, estimate
