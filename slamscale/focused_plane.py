"""Which map points lie on the focused plane of a keyframe (the paper's "at least two map points on the plane").

A point is on the focused plane when its projection falls inside the autofocus ROI (undistorted pixels) and its
depth lies in the depth of field. On a map whose scale is still unknown the test is relative: with u the DFF distance
and (near, far) the depth of field, a point of depth z (map units) is kept when near/u <= z / median(z) <= far/u, so
the ROI's median point is taken to be on the focused plane. Once the map is metric (``metres_per_map_unit`` given)
the map's scale says which depth cluster of the ROI the lens focused on: the points whose metric depth is within
``scale_tolerance`` (relative, default 25 %: what the map's scale may still be off by) of u; the relative test is
then made about their median. So a lens that focused on the background behind a nearer object in the ROI is tied
to the background points, not to the ROI's median (which would give those nearer points the background's
distance), and the reading can still correct the map's scale by up to that tolerance instead of only confirming
it (a test of absolute depths against the depth of field would keep only points that agree with the current map).

The result carries a ``DffMetricObservation`` (the input of ``slamscale.factors`` and of the mappers) and, for
each excluded point, why it was excluded.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from slamscale.validate import finite_array, positive_float
from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from slamscale.focus import Roi, check_roi
from slamscale.geometry import transform_points
from slamscale.scale import ScaleObservation, metres_from_mm

_UNIFORM_STD = 1.0 / math.sqrt(12.0)


@dataclass(frozen=True)
class DffMetricObservation:
    """A DFF reading tied to map points: the points ``point_ids`` lie on the plane at ``distance_mm`` in keyframe
    ``keyframe_id``.

    depth_of_field_mm: (near, far) of the focused plane; a point may lie anywhere inside, so each point's depth
        sigma is hypot(sigma_mm, (far - near) / sqrt(12)).
    pixels_px: optional (N,) undistorted pixel positions of the points in that keyframe (for the two-point form).
    focal_length_px: optional effective focal length (fx, fy) at this focus (focus breathing), for the two-point form.
    """

    keyframe_id: int
    point_ids: tuple[int, ...]
    distance_mm: float
    sigma_mm: float
    depth_of_field_mm: tuple[float, float] | None = None
    pixels_px: tuple[tuple[float, float], ...] | None = None
    focal_length_px: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        ids = tuple(int(p) for p in self.point_ids)
        if not ids:
            raise InvalidInputError("DffMetricObservation needs at least one point id")
        if len(set(ids)) != len(ids):
            raise InvalidInputError(f"point_ids must be unique, got {ids}")
        object.__setattr__(self, "point_ids", ids)
        object.__setattr__(self, "keyframe_id", int(self.keyframe_id))
        u = positive_float("distance_mm", self.distance_mm)
        positive_float("sigma_mm", self.sigma_mm)
        if self.depth_of_field_mm is not None:
            near, far = (float(v) for v in self.depth_of_field_mm)
            if not (0.0 < near <= u <= far) or not math.isfinite(far):
                raise InvalidInputError(
                    f"depth_of_field_mm must satisfy 0 < near <= distance_mm <= far < inf, got ({near}, {far}) with "
                    f"distance_mm={u} (focused beyond the hyperfocal distance gives no usable depth)"
                )
            object.__setattr__(self, "depth_of_field_mm", (near, far))
        if self.pixels_px is not None:
            px = finite_array("pixels_px", self.pixels_px, (len(ids), 2))
            object.__setattr__(self, "pixels_px", tuple((float(x), float(y)) for x, y in px))
        if self.focal_length_px is not None:
            f = np.atleast_1d(finite_array("focal_length_px", self.focal_length_px))
            f = np.repeat(f, 2) if f.size == 1 else f
            if f.size != 2 or np.any(f <= 0):
                raise InvalidInputError(f"focal_length_px must be (fx, fy) > 0, got {self.focal_length_px!r}")
            object.__setattr__(self, "focal_length_px", (float(f[0]), float(f[1])))

    @property
    def dof_spread_mm(self) -> float:
        """Std of a point's depth if uniform within the depth of field (0 when no depth of field is given)."""
        if self.depth_of_field_mm is None:
            return 0.0
        near, far = self.depth_of_field_mm
        return (far - near) * _UNIFORM_STD

    @property
    def point_sigma_mm(self) -> float:
        """Depth sigma of one point: the DFF sigma combined with the point's possible deviation within the DoF."""
        return math.hypot(self.sigma_mm, self.dof_spread_mm)

    @property
    def factor_sigma_mm(self) -> float:
        """Sigma of each of the N per-point depth factors: hypot(sqrt(N) sigma_mm, dof_spread_mm). The DFF error is
        shared by all points of the observation, so N independent factors must carry sqrt(N) times its sigma for
        their mean to have the DFF sigma (the DoF deviation is per point and averages down as it should)."""
        return math.hypot(math.sqrt(len(self.point_ids)) * self.sigma_mm, self.dof_spread_mm)


class FocusedPlaneStatus(enum.Enum):
    OK = "ok"
    NO_POINTS_IN_ROI = "no_points_in_roi"
    TOO_FEW_POINTS = "too_few_points"
    BEYOND_HYPERFOCAL = "beyond_hyperfocal"  # focused so far that the depth of field reaches infinity
    READING_REJECTED = "reading_rejected"  # the focus reading gives no distance (slamscale.api: at infinity, ...)


class ExclusionReason(enum.Enum):
    OUTSIDE_ROI = "outside_roi"
    BEHIND_CAMERA = "behind_camera"
    DEPTH_INCONSISTENT = "depth_inconsistent"


@dataclass(frozen=True)
class FocusedPlaneSelection:
    """The points found on the focused plane. ``observation`` is None unless status is OK."""

    status: FocusedPlaneStatus
    reason: str
    observation: DffMetricObservation | None = None
    depths_map: tuple[float, ...] = ()  # depths of observation.point_ids, same order
    median_depth_map: float = math.nan
    excluded: Mapping[int, ExclusionReason] = field(default_factory=dict)
    excluded_depths_map: tuple[float, ...] = ()  # depths of the points in the ROI but off the focused plane

    @property
    def ok(self) -> bool:
        return self.status is FocusedPlaneStatus.OK

    def to_scale_observation(self) -> ScaleObservation:
        """The closed-form (slamscale.scale) view of this selection; only valid when ``ok``."""
        if self.observation is None:
            raise InvalidInputError(f"selection has no observation (status {self.status.value}: {self.reason})")
        o = self.observation
        return ScaleObservation(
            observation_id=o.keyframe_id, point_ids=o.point_ids, depths_map=self.depths_map,
            distance_m=metres_from_mm(o.distance_mm), sigma_m=metres_from_mm(o.sigma_mm),  # depth spread: see scale.py
        )


def select_focused_points(
    *,
    keyframe_id: int,
    cam_from_world: np.ndarray,
    points_world: Mapping[int, np.ndarray],
    camera: PinholeCamera,
    roi_px: Roi,
    distance_mm: float,
    sigma_mm: float,
    depth_of_field_mm: tuple[float, float],
    min_points: int = 2,
    metres_per_map_unit: float | None = None,
    scale_tolerance: float = 0.25,
) -> FocusedPlaneSelection:
    """Select the map points on the focused plane of one keyframe.

    cam_from_world: (4, 4) float64; points_world: point_id -> (3,) in map units; roi_px: the AF window in undistorted
    pixels of ``camera`` (a :class:`slamscale.focus.Roi`: a point is in it when it projects onto one of its pixels);
    depth_of_field_mm: (near, far) from ``slamscale.lens.ThinLens.depth_of_field_mm``; metres_per_map_unit: the
    map's scale when it is known (a metric map: 1.0), to choose the ROI's depth cluster (module docstring);
    scale_tolerance: the relative scale error of such a map allowed for in that choice.
    A reading at or beyond the hyperfocal distance (far = inf) comes back with status BEYOND_HYPERFOCAL.
    """
    t = finite_array("cam_from_world", cam_from_world, (4, 4))
    roi = check_roi("roi_px", roi_px)
    u = positive_float("distance_mm", distance_mm)
    positive_float("sigma_mm", sigma_mm)
    near, far = (float(v) for v in depth_of_field_mm)
    if not (0.0 < near <= u <= far) or math.isnan(far):
        raise InvalidInputError(
            f"depth_of_field_mm must satisfy 0 < near <= distance_mm <= far, got ({near}, {far}) with "
            f"distance_mm={u}"
        )
    if math.isinf(far):  # an expected outcome of a far reading, not a caller error: one rejected reading
        return FocusedPlaneSelection(
            FocusedPlaneStatus.BEYOND_HYPERFOCAL,
            f"focused at {u:.0f} mm, at or beyond the hyperfocal distance: the depth of field reaches from "
            f"{near:.0f} mm to infinity, so the reading says nothing about the depth of the points in focus")
    if int(min_points) < 1:
        raise InvalidInputError(f"min_points must be >= 1, got {min_points}")
    ids = [int(k) for k in points_world]
    excluded: dict[int, ExclusionReason] = {}
    if not ids:
        return FocusedPlaneSelection(FocusedPlaneStatus.NO_POINTS_IN_ROI, "the map has no points")
    pts = finite_array("points_world", np.array([points_world[k] for k in points_world], dtype=np.float64), (None, 3))
    pc = transform_points(t, pts)
    front = pc[:, 2] > 0
    px = np.full((len(ids), 2), np.nan)
    px[front] = camera.project(pc[front])
    in_roi = front & roi.contains(px)
    for i, pid in enumerate(ids):
        if not front[i]:
            excluded[pid] = ExclusionReason.BEHIND_CAMERA
        elif not in_roi[i]:
            excluded[pid] = ExclusionReason.OUTSIDE_ROI
    cand = np.flatnonzero(in_roi)
    if cand.size == 0:
        return FocusedPlaneSelection(
            FocusedPlaneStatus.NO_POINTS_IN_ROI, f"no map point projects into the ROI {roi.as_tuple()} (x, y, width, height)", excluded=excluded
        )
    z = pc[cand, 2]
    reference = z
    if metres_per_map_unit is not None:
        tol = positive_float("scale_tolerance", scale_tolerance)
        z_mm = z * positive_float("metres_per_map_unit", metres_per_map_unit) * 1000.0
        reference = z[(z_mm >= u / (1.0 + tol)) & (z_mm <= u * (1.0 + tol))]
    if reference.size == 0:
        consistent = np.zeros(len(z), dtype=bool)
    else:
        ratio = z / float(np.median(reference))
        consistent = (ratio >= near / u) & (ratio <= far / u)
    for i in cand[~consistent]:
        excluded[ids[i]] = ExclusionReason.DEPTH_INCONSISTENT
    keep = cand[consistent]
    if keep.size < min_points:
        return FocusedPlaneSelection(
            FocusedPlaneStatus.TOO_FEW_POINTS,
            f"{keep.size} point(s) on the focused plane (of {cand.size} in the ROI), need at least {min_points}",
            excluded=excluded,
        )
    keep_median = float(np.median(pc[keep, 2]))
    obs = DffMetricObservation(
        keyframe_id=keyframe_id, point_ids=tuple(ids[i] for i in keep), distance_mm=u, sigma_mm=float(sigma_mm),
        depth_of_field_mm=(near, far), pixels_px=tuple((float(a), float(b)) for a, b in px[keep]),
        focal_length_px=(camera.fx_px, camera.fy_px),
    )
    return FocusedPlaneSelection(
        FocusedPlaneStatus.OK, f"{keep.size} point(s) on the focused plane", observation=obs,
        depths_map=tuple(float(z) for z in pc[keep, 2]), median_depth_map=keep_median, excluded=excluded,
        excluded_depths_map=tuple(float(z) for z in pc[cand[~consistent], 2]),
    )
