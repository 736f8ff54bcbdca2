"""A Sequence as an Android Camera2 recording would report it: what the MARS and VideoIMUCapture writers share.

Focus readings become Camera2 focus distances in dioptres. Readings that already are dioptres are kept with their
level (an UNCALIBRATED one stays UNCALIBRATED). Other readings (motor counts) go through the sequence's own
calibration (``focus_setup``): D = 1000 / u(position), after the unit's actuator compensation when it has one (the
position corrected for its approach direction, the sign of the last lens move, and for the pitch of the frame on
which the lens arrived there), as a phone's HAL reports the compensated focus distance of its command and keeps
reporting it while the command stands; positions beyond the calibrated range are clamped to its ends (the far end
beyond infinity to 0 D). The level: CALIBRATED when the calibration carries a measured sigma or a compensation (a per-unit
calibration), APPROXIMATE otherwise (a published map). A sequence without readings or without a calibration for its
motor counts cannot be expressed in dioptres and is refused.

IMU: written at the frame times from the ground truth (world z up, the simulator's convention): the gyro is the
device-frame rotation rate (central differences of the ground-truth rotations), the accelerometer the static
gravity reaction in the device frame (no motion acceleration) with the frame's recorded pitch (when the sequence
has one) and the ground truth's roll. Without ground truth at every frame no IMU is written.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from slamscale.camera_api import AfState, CalibrationLevel, FocusUnit
from slamscale.errors import InvalidInputError, OutOfRangeError, SlamScaleError
from slamscale.sequences._write import poses_at_frames
from slamscale.sequences.base import Sequence
from slamscale.sequences.camera2 import FOCUS_SIDECAR, GRAVITY_M_S2, ImuSamples, device_from_cam

__all__ = ["Camera2Stream", "camera2_stream", "write_camera2_sidecars", "write_video"]

VIDEO_FOURCC = "mp4v"  # MPEG-4 Part 2 in MP4: what OpenCV's FFmpeg writes everywhere (H.264 needs a licensed encoder)


@dataclass(frozen=True)
class Camera2Stream:
    """Per frame: time_ns (N,) int64 strictly increasing; dioptres (None: no reading); af_states; fx_px (N,) the
    focal length in pixels; imu (None without ground truth); world_from_cam (N, 4, 4) or None."""

    time_ns: np.ndarray
    dioptres: list[float | None]
    af_states: list[AfState | None]
    level: CalibrationLevel
    fx_px: np.ndarray
    imu: ImuSamples | None
    world_from_cam: np.ndarray | None


def _approach_directions(positions: list[float | None]) -> list[int]:
    """Per frame, the sign of the last non-zero lens move up to it (0 before the first move), as
    :class:`slamscale.focus_events.AfLockDetector` tracks it."""
    out, last, direction = [], None, 0
    for p in positions:
        if p is not None:
            if last is not None and p != last:
                direction = 1 if p > last else -1
            last = p
        out.append(direction)
    return out


def _dioptres_of(model, position: float) -> float:
    """1000 / u(position) through ``model``, clamped to the model's range (0 D at or beyond infinity)."""
    try:
        u = model.object_distance_mm(position)
    except OutOfRangeError:
        lo, hi = model.position_range
        end = lo if position < lo else hi
        u = model.object_distance_mm(end)
    return 0.0 if not math.isfinite(u) else 1000.0 / u


def camera2_stream(sequence: Sequence) -> Camera2Stream:
    """The Camera2 view of ``sequence`` (see the module docstring)."""
    n = len(sequence)
    t_ns = np.round(np.asarray(sequence.timestamps_s, dtype=np.float64) * 1e9).astype(np.int64)
    if np.any(np.diff(t_ns) <= 0):
        raise InvalidInputError("frame timestamps closer than 1 ns cannot be written as Camera2 nanoseconds")
    readings = [sequence.focus(i) for i in range(n)]
    present = [r for r in readings if r is not None]
    if not present:
        raise InvalidInputError(f"{sequence.name} has no focus readings: a phone recording needs them (export it as "
                                "kitti or tum instead)")
    setup = sequence.focus_setup
    if present[0].unit is FocusUnit.DIOPTRES:  # already Camera2-like numbers: written as they are, with their level
        level = present[0].calibration_level
        dioptres = [None if r is None else r.value for r in readings]
    else:
        model = setup.calibration
        if model is None:
            raise InvalidInputError(f"{sequence.name}'s {present[0].unit.value} focus readings have no calibration "
                                    f"({setup.no_calibration_reason}): they cannot be written as Camera2 dioptres")
        comp = setup.compensation
        level = CalibrationLevel.CALIBRATED if (setup.calibration_sigma is not None or comp is not None) \
            else CalibrationLevel.APPROXIMATE
        positions = [None if r is None else r.value for r in readings]
        directions = _approach_directions(positions)
        dioptres, last = [], None
        for i, p in enumerate(positions):
            if p is None:
                dioptres.append(None)
                continue
            if last is None or p != last[0]:  # the lens moved: the HAL reports the new command's focus distance
                corrected = p if comp is None else comp.corrected_position(p, directions[i], sequence.pitch_deg(i))
                last = (p, _dioptres_of(model, corrected))
            dioptres.append(last[1])
    states = [None if r is None else r.af_state for r in readings]
    fx = np.array([sequence.focal_length_px(i) or sequence.camera.fx_px for i in range(n)], dtype=np.float64)
    poses = poses_at_frames(sequence)
    imu = None if poses is None else _imu_from_poses(t_ns, poses, [sequence.pitch_deg(i) for i in range(n)])
    return Camera2Stream(t_ns, dioptres, states, level, fx, imu, poses)


def _imu_from_poses(t_ns: np.ndarray, world_from_cam: np.ndarray, pitch_deg: list[float | None]) -> ImuSamples:
    r_wd = Rotation.from_matrix(world_from_cam[:, :3, :3] @ device_from_cam().T)
    n = len(t_ns)
    t = t_ns.astype(np.float64) * 1e-9
    gyro = np.zeros((n, 3))
    if n > 1:
        lo = np.clip(np.arange(n) - 1, 0, n - 1)
        hi = np.clip(np.arange(n) + 1, 0, n - 1)
        gyro = (r_wd[lo].inv() * r_wd[hi]).as_rotvec() / (t[hi] - t[lo])[:, None]
    up = r_wd.inv().apply(np.array([0.0, 0.0, 1.0]))  # world up in the device frame
    for i, p in enumerate(pitch_deg):
        if p is None:
            continue
        horizontal = np.hypot(up[i, 0], up[i, 1])
        direction = up[i, :2] / horizontal if horizontal > 1e-9 else np.array([0.0, 1.0])
        up[i] = [*(math.cos(math.radians(p)) * direction), -math.sin(math.radians(p))]
    return ImuSamples(t_ns.copy(), gyro, GRAVITY_M_S2 * up)


def write_video(path: Path, sequence: Sequence) -> None:
    """The sequence's stored (distorted) frames as an MP4 (``VIDEO_FOURCC``, BGR); the frame rate written into the
    container is nominal (1 / median frame interval): readers take frame times from the metadata."""
    n = len(sequence)
    dt = float(np.median(np.diff(sequence.timestamps_s))) if n > 1 else 1.0 / 30.0
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*VIDEO_FOURCC), 1.0 / dt, sequence.camera.size, True)
    if not writer.isOpened():
        raise SlamScaleError(f"OpenCV cannot write an {VIDEO_FOURCC} video to {path}")
    try:
        for i in range(n):
            writer.write(sequence.image(i, grey=False, undistort=False))
    finally:
        writer.release()


def write_camera2_sidecars(folder: Path, sequence: Sequence, level: CalibrationLevel, *, with_level: bool) -> None:
    """focus_setup.json (the calibration level, ``with_level``, for a format that cannot record it; the AF window)
    and groundtruth.txt, when there is something to write."""
    data: dict = {}
    if with_level:
        data["calibration_level"] = level.name
    if sequence.focus_setup.af_roi is not None:
        data["af_roi"] = list(sequence.focus_setup.af_roi.as_tuple())
    if data:
        (folder / FOCUS_SIDECAR).write_text(json.dumps(data, indent=2) + "\n")
    if sequence.groundtruth is not None:
        sequence.groundtruth.write_tum(folder / "groundtruth.txt")
