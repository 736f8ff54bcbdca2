"""The plug-in API: what an AR host with its own SLAM calls to get a metric scale from the autofocus.

Three entry points, from the least to the most integrated:

* :func:`estimate_metric_scale` - a host gives, per focused keyframe, its pose, the map points it sees and the
  FocusReading of its camera API; it gets a :class:`~slamscale.scale.ScaleEstimate` (metres per map unit, sigma,
  the points used, status and reason). No GTSAM needed.
* :func:`dff_factors` - a host with a GTSAM graph gets the factors to add (one depth factor per focused point).
* :func:`metric_reconstruction` - a pycolmap Reconstruction (up to scale) plus focus readings per image name gives a
  metric copy of the reconstruction.

Failures: an expected failure is a status with a reason, never an exception. One bad keyframe (a reading at infinity,
outside the calibrated range or not beyond the focal length, too few points on its focused plane, focus beyond the
hyperfocal distance) is a rejected keyframe: :func:`select_for_keyframe` says why (a
:class:`~slamscale.focused_plane.FocusedPlaneSelection` with its :class:`~slamscale.focused_plane.FocusedPlaneStatus`)
and :func:`estimate_metric_scale` lists it in ``observations_rejected`` / ``rejection_reasons`` ("status: reason")
while it uses the good ones; :func:`dff_factors` gives no factor for it. Exceptions (slamscale.errors) are for caller
errors: a unit-less reading without a calibration model (CalibrationError), malformed poses, points or ROI
(InvalidInputError), an image that is not in the reconstruction.

Distances: a reading becomes a distance on the one path :func:`slamscale.dff.observation_from_reading`, with the one
sigma policy :class:`slamscale.camera_api.SigmaPolicy` unless ``position_sigma`` is given.

Conventions: cam_from_world (4, 4) maps world points into the camera (x right, y down, z forward); points_world maps
point id -> (3,) in map units; roi_px is the autofocus window, a :class:`slamscale.focus.Roi` in undistorted pixels
(a point is in it when it projects onto one of its pixels); distances in mm.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Mapping, Sequence

import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.camera_api import DEFAULT_SIGMA_POLICY, FocusModel, FocusReading, SigmaPolicy
from slamscale.dff import observation_from_reading
from slamscale.errors import InvalidInputError
from slamscale.focus import Roi, check_roi
from slamscale.focused_plane import FocusedPlaneSelection, FocusedPlaneStatus, select_focused_points
from slamscale.lens import ThinLens
from slamscale.scale import ScaleConfig, ScaleEstimate, ScaleStatus, estimate_scale


@dataclass(frozen=True, eq=False)
class FocusedKeyframe:
    """One keyframe of the host's map at which the camera reported a focus reading.

    camera / roi_px: this keyframe's own camera and AF window when they differ from the call's (several cameras in
    one map); None: the call's."""

    keyframe_id: int
    cam_from_world: np.ndarray  # (4, 4)
    points_world: Mapping[int, np.ndarray]  # point_id -> (3,), the map points this keyframe observes
    reading: FocusReading
    camera: PinholeCamera | None = None
    roi_px: Roi | None = None


def select_for_keyframe(keyframe: FocusedKeyframe, *, camera: PinholeCamera | None, lens: ThinLens,
                        roi_px: Roi | None, model: FocusModel | None = None, coc_mm: float | None = None,
                        position_sigma: float | None = None, sigma_policy: SigmaPolicy = DEFAULT_SIGMA_POLICY,
                        min_points: int = 3) -> FocusedPlaneSelection:
    """The map points of ``keyframe`` on its focused plane (inside the AF window, within the depth of field).

    Status READING_REJECTED when the reading gives no distance (at infinity, outside the calibrated range, not beyond
    the focal length), NO_POINTS_IN_ROI / TOO_FEW_POINTS / BEYOND_HYPERFOCAL from the selection, each with a reason.
    ``camera`` / ``roi_px``: used when the keyframe carries none. ``coc_mm`` (circle of confusion for the depth of
    field) defaults to two pixels."""
    camera = keyframe.camera or camera
    roi = keyframe.roi_px or roi_px
    if not isinstance(camera, PinholeCamera):
        raise InvalidInputError(f"keyframe {keyframe.keyframe_id}: no camera (pass camera= or FocusedKeyframe.camera)")
    roi = check_roi(f"keyframe {keyframe.keyframe_id}: roi_px", roi)
    obs = observation_from_reading(keyframe.reading, model, position_sigma=position_sigma, sigma_policy=sigma_policy,
                                   roi=roi, focal_length_mm=lens.focal_length_mm)
    if not obs.ok:
        return FocusedPlaneSelection(FocusedPlaneStatus.READING_REJECTED, obs.reason)
    coc = coc_mm if coc_mm is not None else 2.0 * lens.focal_length_mm / camera.fx_px
    dof = lens.depth_of_field_mm(obs.distance_mm, coc)
    return select_focused_points(keyframe_id=keyframe.keyframe_id, cam_from_world=keyframe.cam_from_world,
                                 points_world=keyframe.points_world, camera=camera, roi_px=roi,
                                 distance_mm=obs.distance_mm, sigma_mm=obs.sigma_mm, depth_of_field_mm=dof,
                                 min_points=min_points)


def estimate_metric_scale(keyframes: Sequence[FocusedKeyframe], *, camera: PinholeCamera | None, lens: ThinLens,
                          roi_px: Roi | None, model: FocusModel | None = None, coc_mm: float | None = None,
                          position_sigma: float | None = None, sigma_policy: SigmaPolicy = DEFAULT_SIGMA_POLICY,
                          min_points: int = 3, config: ScaleConfig = ScaleConfig()) -> ScaleEstimate:
    """Metres per map unit from one or more focused keyframes, robust to a wrong reading, with its sigma.

    ``model`` converts unit-less readings (motor counts, Apple's 0..1, uncalibrated dioptres): a
    slamscale.calibration model; physical dioptres (Camera2 CALIBRATED / APPROXIMATE) need none. A keyframe that
    cannot be used (:func:`select_for_keyframe`'s statuses) is reported in ``observations_rejected`` and
    ``rejection_reasons`` (keyframe id -> "status: reason") and the estimate uses the others; with none usable the
    status is NO_OBSERVATIONS (nothing given, or every reading rejected) or TOO_FEW_POINTS.
    """
    observations, reasons, statuses = [], {}, []
    for kf in keyframes:
        sel = select_for_keyframe(kf, camera=camera, lens=lens, roi_px=roi_px, model=model, coc_mm=coc_mm,
                                  position_sigma=position_sigma, sigma_policy=sigma_policy, min_points=min_points)
        if sel.observation is None:
            reasons[kf.keyframe_id] = f"{sel.status.value}: {sel.reason}"
            statuses.append(sel.status)
        else:
            observations.append(sel.to_scale_observation())
    if not observations:
        if not keyframes:
            return ScaleEstimate(ScaleStatus.NO_OBSERVATIONS, "no focused keyframes given")
        no_distance = all(s is FocusedPlaneStatus.READING_REJECTED for s in statuses)
        why = "; ".join(f"keyframe {k}: {v}" for k, v in reasons.items())
        return ScaleEstimate(ScaleStatus.NO_OBSERVATIONS if no_distance else ScaleStatus.TOO_FEW_POINTS, why,
                             observations_rejected=tuple(reasons), rejection_reasons=reasons)
    estimate = estimate_scale(observations, config)
    if reasons:
        estimate = replace(estimate, observations_rejected=tuple(reasons) + tuple(estimate.observations_rejected),
                           rejection_reasons={**reasons, **estimate.rejection_reasons})
    return estimate


def dff_factors(keyframe: FocusedKeyframe, *, camera: PinholeCamera | None, lens: ThinLens, roi_px: Roi | None,
                pose_key: Callable[[int], int], point_key: Callable[[int], int], model: FocusModel | None = None,
                coc_mm: float | None = None, position_sigma: float | None = None,
                sigma_policy: SigmaPolicy = DEFAULT_SIGMA_POLICY, min_points: int = 3, robust: bool = True) -> list:
    """GTSAM factors for one focused keyframe: the depth of each focused point in that keyframe's camera equals the
    DFF distance (metres), robust (Huber). ``pose_key(keyframe_id)`` / ``point_key(point_id)`` give the host's
    gtsam keys of the Pose3 (world_from_cam) and Point3 variables. Empty when the keyframe is rejected (its reading
    gives no distance or too few points are on the plane): :func:`select_for_keyframe` says why."""
    from slamscale.factors import factors_for_observation

    sel = select_for_keyframe(keyframe, camera=camera, lens=lens, roi_px=roi_px, model=model, coc_mm=coc_mm,
                              position_sigma=position_sigma, sigma_policy=sigma_policy, min_points=min_points)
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


def metric_reconstruction(reconstruction, readings: Mapping[str, FocusReading], *, lens: ThinLens,
                          model: FocusModel | None = None, roi_fraction: float = 0.25, coc_mm: float | None = None,
                          position_sigma: float | None = None, sigma_policy: SigmaPolicy = DEFAULT_SIGMA_POLICY,
                          min_points: int = 3):
    """A metric copy of a pycolmap Reconstruction from focus readings keyed by image name.

    Each image is read with its own camera; its AF window is the centre ``roi_fraction`` of its image
    (:meth:`slamscale.focus.Roi.centered`). Returns (metric_reconstruction, ScaleEstimate); when the estimate is not
    OK the copy is not scaled and the estimate says why (an image whose reading is rejected is listed by image id).
    A name that is not a registered image is a caller error (InvalidInputError).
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
        roi = Roi.centered((cam.height_px, cam.width_px), roi_fraction)
        focused.append(FocusedKeyframe(int(image.image_id), T, pts, reading, camera=cam, roi_px=roi))
    if not focused:
        return pycolmap.Reconstruction(reconstruction), ScaleEstimate(ScaleStatus.NO_OBSERVATIONS, "no readings")
    estimate = estimate_metric_scale(focused, camera=None, lens=lens, roi_px=None, model=model, coc_mm=coc_mm,
                                     position_sigma=position_sigma, sigma_policy=sigma_policy, min_points=min_points)
    metric = pycolmap.Reconstruction(reconstruction)
    if estimate.status is ScaleStatus.OK:
        metric.transform(pycolmap.Sim3d(float(estimate.scale), pycolmap.Rotation3d(), np.zeros(3)))
    return metric, estimate
