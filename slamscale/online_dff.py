"""Online DFF for any host SLAM: focus readings in, metric observations of map points out.

This is the host-agnostic part of live metric scale; the reference pipeline (``tracker.pipeline``) uses it exactly
as an external host would. Per frame and per keyframe a host does:

1. ``LockReadings.feed(frame, t, reading, fom, pitch)`` with every frame's focus reading. When an AF hunt ends in a
   lock it returns a :class:`DffReading`: PENDING (usable: make ``reading.frame_index`` a keyframe and remember the
   camera poses of ``reading.measured_frames``) or REJECTED with its reason (a flat focus curve, a position outside
   the calibrated range, focus at infinity...).
2. When the keyframe of a PENDING reading is in the map: :func:`attach_reading` with the keyframe's pose, the map
   points it sees and the hunt frames' poses. It refers the reading to the keyframe (motion correction), selects the
   points on the focused plane (:mod:`slamscale.focused_plane`) and returns the reading as USED with its
   :class:`slamscale.focused_plane.DffMetricObservation`, or as REJECTED with the reason (beyond the hyperfocal
   distance, too few points on the plane...). A reading whose keyframe never came is SKIPPED (:func:`skipped`).
3. Once the map is metric, :class:`slamscale.dff_gate.DffReadingGate` judges each reading against the map.
4. :func:`slamscale.factors.reading_depth_factor` is the GTSAM factor of one reading (one per-point m-estimator).

Frames and units: poses are cam_from_world (4, 4) in map units (one unit for all poses and points passed together);
distances in mm; the AF window ``roi_px`` is a :class:`slamscale.focus.Roi` in undistorted pixels (its edge convention:
a point is in it when it projects onto one of its pixels).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from slamscale.actuator_compensation import ActuatorCompensation
from slamscale.camera import PinholeCamera
from slamscale.camera_api import FocusReading
from slamscale.dff import DffObservation, DffSource, DffStatus
from slamscale.focus import Roi, check_roi
from slamscale.focus_events import (AfLockDetector, FocusLockEvent, LockObservationConfig, fine_run_indices,
                                    observation_from_lock_event)
from slamscale.focused_plane import DffMetricObservation, ExclusionReason, select_focused_points
from slamscale.geometry import transform_points
from slamscale.lens import ThinLens

__all__ = ["DffReading", "DffReadingStatus", "DffAttachment", "LockReadings", "attach_reading", "measured_frames",
           "motion_corrected", "skipped", "depth_of_field_for"]

_UNIFORM_STD = 1.0 / math.sqrt(12.0)


class DffReadingStatus(enum.Enum):
    PENDING = "pending"  # usable, waiting for its keyframe
    USED = "used"  # tied to map points, its factor is (or goes) in the graph
    REJECTED = "rejected"  # unusable, with a reason
    SKIPPED = "skipped"  # never had a pose in the map (the tracker was not tracking), with a reason


@dataclass(frozen=True)
class DffReading:
    """One DFF reading and what became of it.

    frame_index: the frame the AF locked at (the keyframe it must be tied to); observation: the distance and its
    sigma; how: how the distance was obtained (for the report); curve: (positions, foms) of the hunt;
    measured_frames: (first, reference, last) frames of the hunt samples the distance rests on (the reference is
    when it held); motion_correction: the distance factor applied for the camera's motion from the hunt to the
    keyframe; keyframe_id and n_points once attached.
    """

    frame_index: int
    observation: DffObservation
    how: str
    status: DffReadingStatus = DffReadingStatus.PENDING
    reason: str = ""
    keyframe_id: int | None = None
    n_points: int = 0
    curve: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    measured_frames: tuple[int, int, int] | None = None
    motion_correction: float = 1.0
    synthesized: bool = False  # synthesized by a simulated module (slamscale.sim.synthetic_focus), not a camera's

    def rejected(self, reason: str) -> "DffReading":
        return replace(self, status=DffReadingStatus.REJECTED, reason=reason)


@dataclass(frozen=True)
class DffAttachment:
    """The result of :func:`attach_reading`: the reading (USED or REJECTED) and, when used, its metric observation."""

    reading: DffReading
    observation: DffMetricObservation | None


def skipped(reading: DffReading, reason: str) -> DffReading:
    """The reading could not be tied to the map (its frame has no pose): SKIPPED with ``reason``."""
    return replace(reading, status=DffReadingStatus.SKIPPED, reason=reason)


def measured_frames(event: FocusLockEvent, obs: DffObservation) -> tuple[int, int, int] | None:
    """(first, reference, last) frames of the hunt samples behind ``obs``; the hunt ends at ``event.frame_index``.

    A sweep peak rests on the hunt's final fine run (reference: its middle); an AF-lock position on the best sample
    the hill climb saw (reference: that sample's frame), chosen by comparing the whole hunt."""
    n_hunt = len(event.hunt_positions)
    first_frame = event.frame_index - n_hunt + 1  # hunt sample k was measured at frame first_frame + k
    start, stop = fine_run_indices(event.hunt_positions)
    if obs.source is DffSource.SWEEP and stop - start >= 2:
        return first_frame + start, first_frame + (start + stop - 1) // 2, first_frame + stop - 1
    if n_hunt < 3:
        return None
    foms = event.hunt_foms
    at_lock = [k for k in range(n_hunt - 1) if event.hunt_positions[k] == event.lock_position]
    if foms is not None and at_lock:
        best = max(at_lock, key=lambda k: foms[k])
    elif at_lock:
        best = at_lock[-1]
    else:
        best = (n_hunt - 2) // 2
    return first_frame, first_frame + best, first_frame + n_hunt - 2


class LockReadings:
    """AF lock events in a stream of per-frame focus readings -> :class:`DffReading` (PENDING or REJECTED).

    calibration: the lens-position model of the camera unit; config: how a lock becomes an observation (sweep peak
    or AF-lock position, sigmas); calibration_sigma: the model's lens-position sigma in use (None: the config's),
    or a function of the lock position giving it (a camera API whose sigma depends on the reading, e.g.
    ``FocusSetup.position_sigma_for``); compensation: the unit's measured hysteresis and gravity sag (the model
    then reads compensated positions); synthesized: the readings are not a camera's but synthesized
    (``FocusSetup.synthesized``), and every DffReading says so.
    """

    def __init__(self, calibration, config: LockObservationConfig = LockObservationConfig(), *,
                 calibration_sigma: float | Callable[[float], float | None] | None = None,
                 compensation: ActuatorCompensation | None = None, synthesized: bool = False) -> None:
        self._calibration, self._config = calibration, config
        self._calibration_sigma, self._compensation = calibration_sigma, compensation
        self._synthesized = bool(synthesized)
        self._detector = AfLockDetector()

    def feed(self, frame_index: int, timestamp_s: float, reading: FocusReading | None, fom: float | None = None,
             pitch_deg: float | None = None) -> DffReading | None:
        event = self._detector.feed(frame_index, timestamp_s, reading, fom, pitch_deg)
        if event is None:
            return None
        sigma = self._calibration_sigma
        if callable(sigma):
            sigma = sigma(event.lock_position)
        obs, how = observation_from_lock_event(event, self._calibration, self._config,
                                               calibration_position_sigma=sigma, compensation=self._compensation)
        out = DffReading(int(frame_index), obs, how, curve=(event.hunt_positions, event.hunt_foms or ()),
                         measured_frames=measured_frames(event, obs), synthesized=self._synthesized)
        return out if obs.status is DffStatus.OK else out.rejected(obs.reason)


def motion_corrected(reading: DffReading, cam_from_world: np.ndarray, points_world: np.ndarray,
                     hunt_cam_from_world: Sequence[np.ndarray] | None, camera: PinholeCamera, roi_px: Roi,
                     min_points: int) -> DffReading:
    """Refer the reading to the keyframe: the hunt measured the focus a few frames before the keyframe while the
    camera moved, so the distance is scaled by the AF-window points' depth ratio keyframe / hunt reference frame
    (scale-free) and its sigma widened by the depth change across the hunt samples (uniform, / sqrt 12).

    points_world: (N, 3) the map points the keyframe sees; hunt_cam_from_world: the poses of
    ``reading.measured_frames`` (first, reference, last) in the same map unit, or None when they are not known (the
    reading then comes back uncorrected, ``how`` saying why)."""
    def uncorrected(why: str) -> DffReading:
        return replace(reading, how=f"{reading.how}; not motion-corrected: {why}")

    if reading.measured_frames is None:
        return uncorrected("the hunt frames are unknown")
    if hunt_cam_from_world is None:
        return uncorrected("the hunt frames have no poses (not tracked, or too old)")
    pc = transform_points(cam_from_world, points_world) if len(points_world) else np.zeros((0, 3))
    front = pc[:, 2] > 1e-9
    inside = check_roi("roi_px", roi_px).contains(camera.project(pc[front])) if np.any(front) else np.zeros(0, bool)
    X, z_key = points_world[front][inside], pc[front][inside, 2]
    if len(z_key) < min_points:
        return uncorrected(f"{len(z_key)} map points in the AF window, need {min_points}")
    z = [transform_points(T, X)[:, 2] for T in hunt_cam_from_world]
    if any(np.any(zi <= 1e-9) for zi in z):
        return uncorrected("an AF-window point is behind a hunt frame's camera")
    factor = float(np.median(z_key / z[1]))
    spread = abs(float(np.median(z[2] / z[0])) - 1.0) * _UNIFORM_STD
    obs = reading.observation
    corrected = replace(obs, distance_mm=obs.distance_mm * factor,
                        sigma_mm=math.hypot(obs.sigma_mm * factor, obs.distance_mm * factor * spread))
    return replace(reading, observation=corrected, motion_correction=factor,
                   how=f"{reading.how}; x{factor:.4f} for the camera motion since the hunt")


def depth_of_field_for(distance_mm: float, lens: ThinLens | None, coc_mm: float) -> tuple[float, float]:
    """(near, far) depth of field at ``distance_mm`` (far may be inf); +-10 % when the lens is unknown."""
    if lens is None:
        return (distance_mm * 0.9, distance_mm * 1.1)
    return lens.depth_of_field_mm(distance_mm, coc_mm)


def attach_reading(reading: DffReading, *, keyframe_id: int, cam_from_world: np.ndarray, point_ids: Sequence[int],
                   points_world: np.ndarray, camera: PinholeCamera, roi_px: Roi, lens: ThinLens | None, coc_mm: float,
                   min_points: int = 3, hunt_cam_from_world: Sequence[np.ndarray] | None = None,
                   map_is_metric: bool = False, scale_tolerance: float = 0.25) -> DffAttachment:
    """Tie a PENDING reading to keyframe ``keyframe_id``: motion correction, then the focused-plane selection among
    the ``point_ids`` / ``points_world`` (N, 3) the keyframe sees (by absolute depth once ``map_is_metric``: the map
    is in metres, its scale good to ``scale_tolerance``; :func:`slamscale.focused_plane.select_focused_points`).
    Never raises for an unusable reading: it comes back REJECTED with the reason (focus beyond the hyperfocal
    distance or not beyond the focal length, no or too few points on the plane)."""
    if reading.status is not DffReadingStatus.PENDING:
        return DffAttachment(reading, None)
    ids = np.asarray(point_ids, dtype=np.int64).reshape(-1)
    X = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    reading = replace(reading, keyframe_id=int(keyframe_id))
    reading = motion_corrected(reading, cam_from_world, X, hunt_cam_from_world, camera, roi_px, min_points)
    obs = reading.observation
    if lens is not None and not obs.distance_mm > lens.focal_length_mm:
        return DffAttachment(reading.rejected(
            f"{obs.distance_mm:.1f} mm is not beyond the focal length ({lens.focal_length_mm:g} mm): no lens focuses "
            "there, the calibration does not describe this camera"), None)
    near, far = depth_of_field_for(obs.distance_mm, lens, coc_mm)
    sel = select_focused_points(keyframe_id=int(keyframe_id), cam_from_world=cam_from_world,
                                points_world=dict(zip(ids.tolist(), X)), camera=camera, roi_px=roi_px,
                                distance_mm=obs.distance_mm, sigma_mm=obs.sigma_mm, depth_of_field_mm=(near, far),
                                min_points=min_points, metres_per_map_unit=1.0 if map_is_metric else None,
                                scale_tolerance=scale_tolerance)
    if sel.observation is None:
        return DffAttachment(reading.rejected(f"{sel.status.value}: {sel.reason}"), None)
    metric_obs = sel.observation
    blend_sigma = mixed_depth_sigma_mm(sel, obs.distance_mm)
    if blend_sigma > 0:
        sigma = math.hypot(obs.sigma_mm, blend_sigma)
        metric_obs = replace(metric_obs, sigma_mm=sigma)
        reading = replace(reading, observation=replace(obs, sigma_mm=sigma),
                          how=f"{reading.how}; sigma widened to {sigma:.1f} mm: content at other depths in the AF "
                              f"window ({100 * blend_sigma / obs.distance_mm:.1f} %)")
    used = replace(reading, status=DffReadingStatus.USED, n_points=len(metric_obs.point_ids))
    return DffAttachment(used, metric_obs)


def mixed_depth_sigma_mm(selection, distance_mm: float) -> float:
    """The sigma (mm) a reading gets from the AF window's content at other depths than its focused plane.

    The figure of merit of a window holding a fraction f of content at another depth is a blend of two focus curves,
    whose peak lies between the two planes, shifted from the focused plane by up to f x their separation: with the
    separation d (the other content's median depth, in the focused plane's unit, against u) the shift is taken as
    uniform on +-f d, i.e. sigma = f d / sqrt(3). 0 when every map point in the window is on the plane."""
    excluded = [pid for pid, why in selection.excluded.items() if why is ExclusionReason.DEPTH_INCONSISTENT]
    kept = len(selection.depths_map)
    if not excluded or not kept:
        return 0.0
    depths = selection.excluded_depths_map
    f = len(depths) / (len(depths) + kept)
    other_mm = float(np.median(depths)) / float(np.median(selection.depths_map)) * distance_mm
    return f * abs(other_mm - distance_mm) / math.sqrt(3.0)
