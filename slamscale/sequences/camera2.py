"""What the Android phone recorders (MARS logger, VideoIMUCapture) share: Camera2 focus semantics, the optional
``focus_setup.json`` sidecar, the IMU's gravity direction as a camera pitch, and AF states inferred from lens motion.

Camera2's ``LENS_FOCUS_DISTANCE`` is in dioptres (1/m, 0 = infinity). What it means depends on the phone's
``LENS_INFO_FOCUS_DISTANCE_CALIBRATION``: CALIBRATED and APPROXIMATE readings are physical dioptres (read through
:meth:`~slamscale.calibration.LinearDioptreModel.physical_dioptres`, with the level's sigma from
:meth:`slamscale.camera_api.SigmaPolicy.dioptre_sigma`); UNCALIBRATED readings are a monotonic number with 0 at
infinity and no metric meaning, so a recording of them has no calibration until the phone is calibrated with
``slamscale calibrate``.

``focus_setup.json`` (optional, in the recording folder, written by ``slamscale export`` or by hand), every key
optional::

    {"calibration_level": "CALIBRATED",          # the phone's level, for recorders that do not record it (MARS)
     "focus_calibration": "cal.json",            # a slamscale calibration of this phone: a file name in the folder
                                                 # (as `slamscale calibrate --out` writes it) or the model's dict;
                                                 # it maps the recorded focus distance (dioptres) to mm
     "focus_calibration_sigma": 0.05,            # its lens-position sigma in use (dioptres)
     "af_roi": [240, 180, 160, 120]}             # the AF window in frame pixels

With a ``focus_calibration`` the recording's readings go through it whatever the level.

The IMU (Android sensor frame: x right, y up, z out of the screen, in the phone's natural orientation; the
accelerometer reads +9.81 m/s^2 upwards at rest): the rear camera looks along -z, so the elevation of its optical
axis above the horizontal is asin(-a_z / |a|) (:func:`pitch_deg_from_accelerometer`), exact when the phone's own
acceleration is small against gravity.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slamscale.calibration import LensPositionModel, LinearDioptreModel, load_calibration
from slamscale.camera import PinholeCamera
from slamscale.camera_api import AfState, CalibrationLevel, FocusReading
from slamscale.errors import DataFormatError
from slamscale.focus import Roi
from slamscale.sequences._session_meta import parse_af_roi, parse_focus_calibration, parse_focus_calibration_sigma
from slamscale.sequences.base import FocusSetup, Sequence
from slamscale.trajectory import Trajectory

__all__ = ["FOCUS_SIDECAR", "GRAVITY_M_S2", "Camera2Sequence", "ImuSamples", "SidecarFocus", "android_distortion_to_opencv",
           "camera2_focus_setup", "check_level_agrees", "device_from_cam", "frame_pitch_deg", "infer_af_states",
           "opencv_distortion_to_android", "pitch_deg_from_accelerometer", "read_focus_sidecar"]

FOCUS_SIDECAR = "focus_setup.json"
GRAVITY_M_S2 = 9.80665
_SIDECAR_KEYS = {"calibration_level", "focus_calibration", "focus_calibration_sigma", "af_roi"}


def device_from_cam() -> np.ndarray:
    """(3, 3) rotation from the camera frame (x right, y down, z forward) to the Android sensor frame of a rear
    camera whose image is upright in the phone's natural orientation (x right, y up, z towards the user)."""
    return np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class SidecarFocus:
    """The parsed ``focus_setup.json`` (None where a key is absent)."""

    calibration_level: CalibrationLevel | None = None
    calibration: LensPositionModel | None = None
    calibration_sigma: float | None = None
    af_roi: Roi | None = None


def read_focus_sidecar(folder: Path, camera: PinholeCamera) -> SidecarFocus:
    """``folder/focus_setup.json`` parsed and checked (an empty SidecarFocus when the file is absent)."""
    path = folder / FOCUS_SIDECAR
    if not path.exists():
        return SidecarFocus()
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataFormatError(f"cannot parse: {exc}", path) from None
    if not isinstance(data, dict) or not set(data) <= _SIDECAR_KEYS:
        got = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise DataFormatError(f"expected an object with keys among {sorted(_SIDECAR_KEYS)}, got {got}", path)
    level = None
    if "calibration_level" in data:
        try:
            level = CalibrationLevel[data["calibration_level"]]
        except (KeyError, TypeError):
            raise DataFormatError(f"calibration_level must be one of {[m.name for m in CalibrationLevel]}, got "
                                  f"{data['calibration_level']!r}", path) from None
    model_data = data.get("focus_calibration")
    if isinstance(model_data, str):
        model_path = folder / model_data
        if not model_path.is_file():
            raise DataFormatError(f"focus_calibration names {model_data!r}, which is not a file in {folder}", path)
        model = load_calibration(model_path)
    else:
        model = parse_focus_calibration(model_data, path)
    sigma = parse_focus_calibration_sigma(data.get("focus_calibration_sigma"), model, path)
    return SidecarFocus(level, model, sigma, parse_af_roi(data.get("af_roi"), camera, path))


def camera2_focus_setup(level: CalibrationLevel, sidecar: SidecarFocus, app: str) -> FocusSetup:
    """The FocusSetup of a recording of Camera2 focus distances at ``level`` (``app`` names the recorder in the
    reason): the sidecar's calibration when it has one, else physical dioptres for CALIBRATED / APPROXIMATE, else
    no calibration, with the reason and what to do about it."""
    if sidecar.calibration is not None:
        return FocusSetup(calibration=sidecar.calibration, calibration_sigma=sidecar.calibration_sigma,
                          af_roi=sidecar.af_roi)
    if level in (CalibrationLevel.CALIBRATED, CalibrationLevel.APPROXIMATE):
        return FocusSetup(calibration=LinearDioptreModel.physical_dioptres(), af_roi=sidecar.af_roi,
                          calibration_level=level)
    return FocusSetup(af_roi=sidecar.af_roi, no_calibration_reason=(
        f"this {app} recording's focus distances are Camera2 UNCALIBRATED (LENS_INFO_FOCUS_DISTANCE_CALIBRATION"
        " of that phone, or not recorded): they have no metric meaning, so there is no metric scale from them. "
        "Calibrate that phone (`slamscale calibrate` on focus readings or sweeps at known distances, reading the "
        "same focus-distance values) and name the calibration in the recording's focus_setup.json "
        "({\"focus_calibration\": \"cal.json\"}); if the phone is CALIBRATED or APPROXIMATE, say so there "
        "({\"calibration_level\": \"APPROXIMATE\"})"))


def pitch_deg_from_accelerometer(accel_m_s2: np.ndarray) -> np.ndarray:
    """accel_m_s2: (N, 3) Android accelerometer readings (sensor frame) -> (N,) elevation of the rear camera's
    optical axis above the horizontal, degrees (+90 looking up, -90 looking down)."""
    a = np.asarray(accel_m_s2, dtype=np.float64).reshape(-1, 3)
    norm = np.linalg.norm(a, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.degrees(np.arcsin(np.clip(-a[:, 2] / norm, -1.0, 1.0)))


@dataclass(frozen=True)
class ImuSamples:
    """IMU samples in the Android sensor frame: times (N,) int64 ns, gyro (N, 3) rad/s, accel (N, 3) m/s^2."""

    time_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray


def frame_pitch_deg(imu: ImuSamples | None, frame_time_ns: np.ndarray, half_window_ns: int) -> list[float | None]:
    """Per frame, the camera pitch from the mean accelerometer vector over the samples within
    ``half_window_ns`` of the frame time (None when there is none)."""
    if imu is None or len(imu.time_ns) == 0:
        return [None] * len(frame_time_ns)
    out: list[float | None] = []
    for t in np.asarray(frame_time_ns, dtype=np.int64):
        lo = int(np.searchsorted(imu.time_ns, t - half_window_ns, side="left"))
        hi = int(np.searchsorted(imu.time_ns, t + half_window_ns, side="right"))
        if hi <= lo:
            out.append(None)
            continue
        mean = imu.accel_m_s2[lo:hi].mean(axis=0)
        pitch = float(pitch_deg_from_accelerometer(mean[None])[0])
        out.append(pitch if math.isfinite(pitch) else None)
    return out


def infer_af_states(values: list[float | None], settle_frames: int = 2) -> list[AfState | None]:
    """AF states for a stream of focus distances that records no AF state (MARS logger records the AF *mode*
    only), inferred from the lens's motion.

    A hunt starts on the frame before the lens first moves (the hunt measured there) and ends in a lock on the
    frame at which the lens has stayed at one position for ``settle_frames`` frames after its last move; its frames
    before the lock are SCANNING, the lock frame and the still frames after it LOCKED; frames before the first
    hunt INACTIVE. A stop shorter than ``settle_frames`` does not end a hunt (a hunt may sample a position twice).
    Frames without a value (None) have no state (None) and end nothing. Limits, inherent to the
    format: a hunt that failed and left the lens still reads as a lock, and a lock is reported ``settle_frames``
    after the lens arrived, which may be a frame later than the phone declared it.
    """
    if settle_frames < 1:
        raise ValueError(f"settle_frames must be >= 1, got {settle_frames}")
    n = len(values)
    states: list[AfState | None] = [None] * n
    last_value, still, hunting, locked_once = None, 0, False, False
    for i, v in enumerate(values):
        if v is None:
            continue
        if last_value is not None and v != last_value:
            if not hunting:
                hunting = True
                previous = max(j for j in range(i) if values[j] is not None)
                states[previous] = AfState.SCANNING
            still = 0
            states[i] = AfState.SCANNING
        elif hunting:
            still += 1
            if still >= settle_frames:
                hunting, locked_once = False, True
                states[i] = AfState.LOCKED
            else:
                states[i] = AfState.SCANNING
        else:
            states[i] = AfState.LOCKED if locked_once else AfState.INACTIVE
        last_value = v
    return states


def check_level_agrees(recorded: CalibrationLevel, sidecar: SidecarFocus, path: Path) -> None:
    """A sidecar that states a calibration level must agree with one the recording itself records."""
    if sidecar.calibration_level is not None and sidecar.calibration_level is not recorded:
        raise DataFormatError(f"{FOCUS_SIDECAR} says calibration_level {sidecar.calibration_level.name} but the "
                              f"recording records {recorded.name}", path)


def android_distortion_to_opencv(distortion: Any) -> tuple[float, ...]:
    """Camera2 ``LENS_DISTORTION`` [k1, k2, k3, p1, p2] -> OpenCV (k1, k2, p1, p2, k3); () when empty."""
    d = [float(v) for v in distortion]
    if not d:
        return ()
    if len(d) != 5:
        raise ValueError(f"Camera2 distortion has 5 coefficients [k1, k2, k3, p1, p2], got {len(d)}")
    return (d[0], d[1], d[3], d[4], d[2])


def opencv_distortion_to_android(distortion: tuple[float, ...]) -> list[float]:
    """OpenCV (k1, k2, p1, p2[, k3]) -> Camera2 [k1, k2, k3, p1, p2]; [] for none."""
    if not distortion:
        return []
    if len(distortion) not in (4, 5):
        raise ValueError(f"only 4 or 5 OpenCV distortion coefficients have a Camera2 form, got {len(distortion)}")
    k1, k2, p1, p2 = distortion[:4]
    k3 = distortion[4] if len(distortion) == 5 else 0.0
    return [k1, k2, k3, p1, p2]


class Camera2Sequence(Sequence):
    """What the phone-recorder readers share once they have parsed their files: the per-frame focus readings, focal
    lengths and IMU pitch, the FocusSetup, and the ``groundtruth.txt`` sidecar of the folder ``self.path``.
    Subclasses call :meth:`_set_frames` and implement ``_read``."""

    path: Path

    def _set_frames(self, time_ns: np.ndarray, readings: list[FocusReading | None], fx_px: list[float | None],
                    imu: ImuSamples | None, focus_setup: FocusSetup) -> None:
        self._timestamps = np.asarray(time_ns, dtype=np.int64).astype(np.float64) * 1e-9
        self._timestamps.setflags(write=False)
        self._focus, self._fx, self._focus_setup = readings, fx_px, focus_setup
        half = int(np.median(np.diff(time_ns)) // 2) if len(time_ns) > 1 else 16_000_000
        self._pitch = frame_pitch_deg(imu, time_ns, half)
        gt_path = self.path / "groundtruth.txt"
        self._groundtruth = Trajectory.read_tum(gt_path) if gt_path.is_file() else None

    @property
    def timestamps_s(self) -> np.ndarray:
        return self._timestamps

    def focus(self, index: int) -> FocusReading | None:
        return self._focus[self._check_index(index)]

    def focal_length_px(self, index: int) -> float | None:
        return self._fx[self._check_index(index)]

    def pitch_deg(self, index: int) -> float | None:
        return self._pitch[self._check_index(index)]

    @property
    def groundtruth(self) -> Trajectory | None:
        return self._groundtruth

    @property
    def focus_setup(self) -> FocusSetup:
        return self._focus_setup
