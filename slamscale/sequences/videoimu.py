"""VideoIMUCapture (DavidGillsjo/VideoIMUCapture-Android) recordings: read and write.

    RECORDING/
      video_recording.mp4    the video
      video_meta.pb3         protobuf ``videoimu.VideoCaptureData`` (schema: :mod:`slamscale.sequences._videoimu_proto`):
                             ``camera_meta`` (CameraInfo: ``intrinsic_params`` fx, fy, cx, cy, s at the video
                             resolution; ``distortion_params`` Camera2 [k1, k2, k3, p1, p2]; ``focus_calibration``
                             UNCALIBRATED / APPROXIMATE / CALIBRATED, the phone's LENS_INFO_FOCUS_DISTANCE_CALIBRATION;
                             ``resolution``), ``video_meta`` (one VideoFrameMetaData per frame: ``time_ns``
                             SENSOR_TIMESTAMP, ``frame_number`` the video frame it belongs to, ``focal_length_mm``,
                             ``est_focal_length_pix`` (focus breathing), ``focus_distance_diopters``
                             LENS_FOCUS_DISTANCE, ``focus_locked`` = the AF state is not scanning,
                             ``frame_readout_ns`` SENSOR_ROLLING_SHUTTER_SKEW, 0 when not recorded) and ``imu``
                             (IMUData: ``time_ns``, ``gyro`` rad/s, ``accel`` m/s^2 in the Android sensor frame,
                             optional ``gyro_drift`` / ``accel_bias``)
    slamscale sidecars (optional): focus_setup.json (:mod:`slamscale.sequences.camera2`; a calibration_level there must
    agree with the recorded one), groundtruth.txt (TUM trajectory, world_from_cam, metres)

The sequence's frames are the video frames that have metadata, in frame-number order, at their ``time_ns`` (the
container's times are not used); video frames without metadata are left out (the app drops metadata it cannot match
to a frame). A scanning frame (``focus_locked`` false) followed by a locked one is an AF lock; a failed hunt ends in
a locked frame too (Camera2 NOT_FOCUSED_LOCKED is not scanning), so it also reads as a lock. proto3 cannot tell a
missing focus distance from 0 (infinity): every frame has a reading. Without ``intrinsic_params`` (phones without
LENS_INTRINSIC_CALIBRATION) the camera is the first frame's ``est_focal_length_pix`` with the principal point at the
image centre and no distortion (logged as a warning).
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
from google.protobuf.message import DecodeError

from slamscale.camera import PinholeCamera
from slamscale.camera_api import AfState, CalibrationLevel, FocusReading
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.sequences._camera2_export import camera2_stream, write_camera2_sidecars, write_video
from slamscale.sequences._videoimu_proto import messages
from slamscale.io_utils import staged_folder
from slamscale.sequences.base import Sequence
from slamscale.sequences.camera2 import (Camera2Sequence, ImuSamples, android_distortion_to_opencv,
                                         camera2_focus_setup, check_level_agrees, opencv_distortion_to_android,
                                         read_focus_sidecar)
from slamscale.sequences.video import VideoSequence

__all__ = ["VideoImuSequence", "is_videoimu_folder", "read_videoimu", "write_videoimu"]

log = logging.getLogger(__name__)

VIDEO_FILE, META_FILE = "video_recording.mp4", "video_meta.pb3"


def is_videoimu_folder(path: str | Path) -> bool:
    path = Path(path)
    return (path / META_FILE).is_file() and (path / VIDEO_FILE).is_file()


def _read_proto(path: Path):
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataFormatError(f"cannot read: {exc.strerror}", path) from None
    try:
        return messages()["VideoCaptureData"].FromString(data)
    except DecodeError as exc:
        raise DataFormatError(f"not a VideoCaptureData protobuf (truncated or another file?): {exc}", path) from None


class VideoImuSequence(Camera2Sequence):
    """A VideoIMUCapture recording folder (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        super().__init__()
        self.path = Path(path)
        self.name = self.path.name
        if not is_videoimu_folder(self.path):
            raise DataFormatError(f"not a VideoIMUCapture folder: expected {VIDEO_FILE} and {META_FILE}", self.path)
        meta_path = self.path / META_FILE
        proto = _read_proto(meta_path)
        frames = sorted(proto.video_meta, key=lambda f: f.frame_number)
        if not frames:
            raise DataFormatError("no video_meta (frame metadata)", meta_path)
        numbers = np.array([f.frame_number for f in frames], dtype=np.int64)
        if numbers[0] < 0 or np.any(np.diff(numbers) == 0):
            raise DataFormatError(f"frame_number must be distinct and >= 0, got {numbers[:10].tolist()}...", meta_path)
        t_ns = np.array([f.time_ns for f in frames], dtype=np.int64)
        if np.any(np.diff(t_ns) <= 0):
            k = int(np.flatnonzero(np.diff(t_ns) <= 0)[0])
            raise DataFormatError(f"time_ns {t_ns[k + 1]} of frame {numbers[k + 1]} does not follow {t_ns[k]}",
                                  meta_path)
        self.camera = self._camera(proto.camera_meta, frames, meta_path)
        self._video = VideoSequence(self.path / VIDEO_FILE, self.camera, name=self.name)
        if numbers[-1] >= len(self._video):
            raise DataFormatError(f"metadata for video frame {numbers[-1]}, but the video has {len(self._video)} "
                                  "frames", meta_path)
        if len(numbers) < len(self._video):
            log.info("%s: %d of %d video frames have no metadata and are left out", self.name,
                     len(self._video) - len(numbers), len(self._video))
        self._numbers = numbers
        level = CalibrationLevel(int(proto.camera_meta.focus_calibration))
        sidecar = read_focus_sidecar(self.path, self.camera)
        check_level_agrees(level, sidecar, self.path)
        readings = []
        for f in frames:
            try:
                readings.append(FocusReading.from_camera2(
                    f.focus_distance_diopters, level, timestamp_s=f.time_ns * 1e-9,
                    af_state=AfState.LOCKED if f.focus_locked else AfState.SCANNING))
            except InvalidInputError as exc:
                raise DataFormatError(f"frame {f.frame_number}: {exc}", meta_path) from None
        fx = [float(f.est_focal_length_pix) if f.est_focal_length_pix > 1.0 else None for f in frames]
        self._set_frames(t_ns, readings, fx, self._imu(proto.imu, meta_path),
                         camera2_focus_setup(level, sidecar, "VideoIMUCapture"))
        readout_ns = np.array([f.frame_readout_ns for f in frames], dtype=np.float64)
        self._readout_s = float(np.median(readout_ns[readout_ns > 0])) * 1e-9 if np.any(readout_ns > 0) else None

    @property
    def rolling_shutter_readout_s(self) -> float | None:
        """The median of the frames' ``frame_readout_ns`` (SENSOR_ROLLING_SHUTTER_SKEW), None when none is > 0."""
        return self._readout_s

    def _camera(self, info, frames, path: Path) -> PinholeCamera:
        capture = cv2.VideoCapture(str(self.path / VIDEO_FILE))
        width, height = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        capture.release()
        if width <= 0 or height <= 0:
            raise DataFormatError("cannot open the video (missing or unsupported codec)", self.path / VIDEO_FILE)
        if info.resolution.width and (info.resolution.width, info.resolution.height) != (width, height):
            raise DataFormatError(f"camera_meta.resolution {info.resolution.width}x{info.resolution.height} differs "
                                  f"from the {width}x{height} video (a rotated recording is not supported)", path)
        k = list(info.intrinsic_params)
        try:
            distortion = android_distortion_to_opencv(info.distortion_params)
        except ValueError as exc:
            raise DataFormatError(f"distortion_params: {exc}", path) from None
        if not k:
            fx = next((f.est_focal_length_pix for f in frames if f.est_focal_length_pix > 1.0), None)
            if fx is None:
                raise DataFormatError("no intrinsic_params and no est_focal_length_pix: the camera is unknown", path)
            log.warning("%s: no intrinsic_params; using est_focal_length_pix %.1f px and the image centre",
                        self.name, fx)
            return PinholeCamera(width, height, float(fx), float(fx), (width - 1) / 2.0, (height - 1) / 2.0)
        if len(k) != 5:
            raise DataFormatError(f"intrinsic_params must be [fx, fy, cx, cy, s], got {len(k)} values", path)
        fx, fy, cx, cy, skew = (float(v) for v in k)
        if abs(skew) > 1e-6 * abs(fx):
            raise DataFormatError(f"intrinsic skew s = {skew} is not supported (a pinhole camera has s = 0)", path)
        try:
            return PinholeCamera(width, height, fx, fy, cx, cy, distortion)
        except InvalidInputError as exc:
            raise DataFormatError(f"intrinsic_params: {exc}", path) from None

    @staticmethod
    def _imu(samples, path: Path) -> ImuSamples | None:
        if not samples:
            return None
        rows = sorted(samples, key=lambda s: s.time_ns)
        if any(len(s.gyro) != 3 or len(s.accel) != 3 for s in rows):
            raise DataFormatError("every IMUData needs 3 gyro and 3 accel values", path)
        accel = np.array([[a - (s.accel_bias[j] if len(s.accel_bias) == 3 else 0.0) for j, a in enumerate(s.accel)]
                          for s in rows])
        return ImuSamples(np.array([s.time_ns for s in rows], dtype=np.int64),
                          np.array([list(s.gyro) for s in rows], dtype=np.float64), accel)

    def _read(self, index: int, grey: bool) -> np.ndarray:
        return self._video._read(int(self._numbers[index]), grey)


def read_videoimu(path: str | Path) -> VideoImuSequence:
    return VideoImuSequence(path)


def write_videoimu(sequence: Sequence, out_dir: str | Path) -> Path:
    """Write ``sequence`` as a VideoIMUCapture folder (focus, IMU and frames as in
    :mod:`slamscale.sequences._camera2_export`), ``video_meta.pb3`` as the app writes it (a header message, then one
    message per IMU sample and per frame), plus focus_setup.json (the AF window) and groundtruth.txt. Frames without
    a focus reading are refused (the format cannot say "none"). Whole or not at all."""
    stream = camera2_stream(sequence)
    if any(d is None for d in stream.dioptres):
        raise InvalidInputError(f"{sequence.name} has frames without a focus reading: VideoIMUCapture writes a focus "
                                "distance for every frame (0 would read as infinity)")
    m = messages()
    camera, lens = sequence.camera, sequence.lens
    header = m["VideoCaptureData"]()
    info = header.camera_meta
    info.intrinsic_params.extend([camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px, 0.0])
    info.distortion_params.extend(opencv_distortion_to_android(camera.distortion))
    info.focus_calibration = stream.level.value
    info.resolution.width, info.resolution.height = camera.size
    if len(stream.time_ns) > 1:
        header.imu_meta.sample_frequency = float(1e9 / np.median(np.diff(stream.time_ns)))
    chunks = [header.SerializeToString()]
    if stream.imu is not None:
        for t, g, a in zip(stream.imu.time_ns, stream.imu.gyro_rad_s, stream.imu.accel_m_s2):
            msg = m["VideoCaptureData"]()
            sample = msg.imu.add(time_ns=int(t))
            sample.gyro.extend(g.tolist())
            sample.accel.extend(a.tolist())
            chunks.append(msg.SerializeToString())
    readout = sequence.rolling_shutter_readout_s
    readout_ns = 0 if readout is None else int(round(readout * 1e9))  # 0: not recorded (a global shutter)
    for i, t in enumerate(stream.time_ns):
        msg = m["VideoCaptureData"]()
        msg.video_meta.add(time_ns=int(t), frame_number=i, est_focal_length_pix=float(stream.fx_px[i]),
                           frame_readout_ns=readout_ns,
                           focal_length_mm=0.0 if lens is None else lens.focal_length_mm,
                           focus_distance_diopters=float(stream.dioptres[i]),
                           focus_locked=stream.af_states[i] is not AfState.SCANNING)
        chunks.append(msg.SerializeToString())
    with staged_folder(out_dir) as tmp:
        write_video(tmp / VIDEO_FILE, sequence)
        (tmp / META_FILE).write_bytes(b"".join(chunks))
        write_camera2_sidecars(tmp, sequence, stream.level, with_level=False)
    return Path(out_dir)
