"""MARS logger (OSUPCVLab/mobile-ar-sensor-logger, Android) recordings: read and write.

    RECORDING/
      movie.mp4              the video (H.264 from the app; any codec OpenCV decodes)
      frame_timestamps.txt   header ``Frame timestamp[nanosec]`` (newer: ``,Unix time[nanosec]``), then one line per
                             video frame, in video order: its presentation time (sensor clock, ns, microsecond steps)
      movie_metadata.csv     header ``Timestamp[nanosec],fx[px],fy[px],Frame No.,Exposure time[nanosec],Sensor frame
                             duration[nanosec],Frame readout time[nanosec],ISO,Focal length,Focus distance,AF mode``
                             (newer: ``,Unix time[nanosec]``), one row per Camera2 capture result: SENSOR_TIMESTAMP,
                             the focal length in pixels (from LENS_INTRINSIC_CALIBRATION, or else from LENS_FOCAL_LENGTH
                             and the focus distance: focus breathing), LENS_FOCUS_DISTANCE (dioptres, 0 = infinity)
                             and CONTROL_AF_MODE; the readout time is SENSOR_ROLLING_SHUTTER_SKEW
                             (``rolling_shutter_readout_s``: the median); a missing value is written ``null``
      gyro_accel.csv         ``Timestamp[nanosec],gx[rad/s],gy[rad/s],gz[rad/s],ax[m/s^2],ay[m/s^2],az[m/s^2]``
                             (newer: ``,Unix time[nanosec]``), Android sensor frame; optional here
    slamscale sidecars (optional; the app writes none):
      focus_setup.json       see :mod:`slamscale.sequences.camera2`: MARS does not record the phone's
                             LENS_INFO_FOCUS_DISTANCE_CALIBRATION, so without ``calibration_level`` (or a
                             ``focus_calibration``) the focus distances are UNCALIBRATED
      camera.yaml            intrinsics and distortion (TUM camera.yaml keys); without it the camera is the first
                             frame's fx, fy with the principal point at the image centre and no distortion
      groundtruth.txt        TUM trajectory, world_from_cam, metres

Frame times come from the metadata, not the container: each video frame is matched to the capture result with
the nearest ``Timestamp`` within 1 ms of its ``frame_timestamps.txt`` time (the app truncates presentation times to
microseconds) and takes that exact time; a frame without one keeps its frame_timestamps time and has no focus
reading. MARS records no AF state: hunts and locks are inferred from the lens's motion
(:func:`slamscale.sequences.camera2.infer_af_states`); frames with AF mode OFF (0) are INACTIVE. The camera pitch
comes from the accelerometer (mean over +-half a frame interval).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import cv2
import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.camera_api import AfState, CalibrationLevel, FocusReading
from slamscale.errors import DataFormatError
from slamscale.sequences._camera2_export import camera2_stream, write_camera2_sidecars, write_video
from slamscale.io_utils import staged_folder
from slamscale.sequences.base import Sequence, nearest_indices
from slamscale.sequences.camera2 import (Camera2Sequence, ImuSamples, camera2_focus_setup, infer_af_states,
                                         read_focus_sidecar)
from slamscale.sequences.tum import camera_yaml_text, read_camera_yaml
from slamscale.sequences.video import VideoSequence

__all__ = ["METADATA_HEADER", "MarsSequence", "is_mars_folder", "read_mars", "write_mars"]

METADATA_HEADER = ["Timestamp[nanosec]", "fx[px]", "fy[px]", "Frame No.", "Exposure time[nanosec]",
                   "Sensor frame duration[nanosec]", "Frame readout time[nanosec]", "ISO", "Focal length",
                   "Focus distance", "AF mode"]
IMU_HEADER = ["Timestamp[nanosec]", "gx[rad/s]", "gy[rad/s]", "gz[rad/s]", "ax[m/s^2]", "ay[m/s^2]", "az[m/s^2]"]
UNIX_TIME = "Unix time[nanosec]"
FRAME_TIMES_HEADER = "Frame timestamp[nanosec]"
MATCH_TOLERANCE_NS = 1_000_000
AF_MODE_OFF, AF_MODE_CONTINUOUS_VIDEO = 0, 3


def is_mars_folder(path: str | Path) -> bool:
    path = Path(path)
    return (path / "movie_metadata.csv").is_file() and (path / "movie.mp4").is_file()


def _rows(path: Path, header: list[str]) -> list[tuple[int, list[str]]]:
    """The data rows of a MARS CSV whose header is ``header`` (optionally + the Unix-time column)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"cannot read: {exc}", path) from None
    rows = [(n, [c.strip() for c in row]) for n, row in enumerate(csv.reader(text.splitlines()), start=1) if row]
    if not rows or rows[0][1] not in (header, header + [UNIX_TIME]):
        raise DataFormatError(f"header must be {','.join(header)}[,{UNIX_TIME}]", path, 1)
    width = len(rows[0][1])
    for n, row in rows[1:]:
        if len(row) != width:
            raise DataFormatError(f"expected {width} columns, got {len(row)} (truncated?)", path, n)
    return rows[1:]


def _number(text: str, path: Path, line: int, what: str, kind=float) -> float | int | None:
    """A MARS field: ``null`` -> None, else a finite number of ``kind``."""
    if text == "null":
        return None
    try:
        value = kind(text)
    except ValueError:
        raise DataFormatError(f"{what} is not a number: {text!r}", path, line) from None
    if not math.isfinite(value):
        raise DataFormatError(f"{what} is not finite: {text!r}", path, line)
    return value


def _timestamp(text: str, path: Path, line: int) -> int:
    value = _number(text, path, line, "timestamp", int)
    if value is None:
        raise DataFormatError("timestamp is null", path, line)
    return int(value)


def _read_frame_times(path: Path) -> np.ndarray:
    try:
        lines = [(n, raw.strip()) for n, raw in enumerate(path.read_text().splitlines(), start=1) if raw.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"cannot read: {exc}", path) from None
    if not lines or lines[0][1].split(",")[0].strip() != FRAME_TIMES_HEADER:
        raise DataFormatError(f"header must be {FRAME_TIMES_HEADER}[,{UNIX_TIME}]", path, 1)
    times = np.array([_timestamp(text.split(",")[0].strip(), path, n) for n, text in lines[1:]], dtype=np.int64)
    if times.size == 0:
        raise DataFormatError("no frame timestamps", path)
    bad = np.flatnonzero(np.diff(times) <= 0)
    if bad.size:
        raise DataFormatError(f"timestamp {times[bad[0] + 1]} does not follow {times[bad[0]]}", path,
                              lines[bad[0] + 2][0])
    return times


def read_imu_csv(path: Path) -> ImuSamples:
    """gyro_accel.csv -> ImuSamples (sorted by time as written; times must increase)."""
    rows = _rows(path, IMU_HEADER)
    t, values = [], []
    for n, row in rows:
        t.append(_timestamp(row[0], path, n))
        v = [_number(x, path, n, IMU_HEADER[k + 1]) for k, x in enumerate(row[1:7])]
        if any(x is None for x in v):
            raise DataFormatError("null IMU value", path, n)
        values.append(v)
    t_ns = np.asarray(t, dtype=np.int64)
    if np.any(np.diff(t_ns) < 0):
        raise DataFormatError("IMU timestamps are not in order", path)
    data = np.asarray(values, dtype=np.float64).reshape(-1, 6)
    return ImuSamples(t_ns, data[:, :3], data[:, 3:])


class MarsSequence(Camera2Sequence):
    """A MARS logger recording folder (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        super().__init__()
        self.path = Path(path)
        self.name = self.path.name
        if not is_mars_folder(self.path):
            raise DataFormatError("not a MARS logger folder: expected movie.mp4 and movie_metadata.csv", self.path)
        frame_ns = _read_frame_times(self.path / "frame_timestamps.txt")
        meta_path = self.path / "movie_metadata.csv"
        rows = _rows(meta_path, METADATA_HEADER)
        if not rows:
            raise DataFormatError("no capture results", meta_path)
        meta_ns = np.array([_timestamp(r[0], meta_path, n) for n, r in rows], dtype=np.int64)
        if np.any(np.diff(meta_ns) <= 0):
            raise DataFormatError("capture-result timestamps do not increase", meta_path)
        k = nearest_indices(meta_ns, frame_ns)
        matched = np.abs(meta_ns[k] - frame_ns) <= MATCH_TOLERANCE_NS
        t_ns = np.where(matched, meta_ns[k], frame_ns)
        if np.any(np.diff(t_ns) <= 0):
            raise DataFormatError("two video frames match one capture result (frame times closer than 1 ms)",
                                  self.path / "frame_timestamps.txt")
        n_frames = len(frame_ns)
        fx: list[float | None] = [None] * n_frames
        fy: list[float | None] = [None] * n_frames
        dioptres: list[float | None] = [None] * n_frames
        af_modes: list[int | None] = [None] * n_frames
        readouts = [_number(r[6], meta_path, n, "Frame readout time") for n, r in rows]
        positive = [v for v in readouts if v is not None and v > 0]
        self._readout_s = float(np.median(positive)) * 1e-9 if positive else None
        for i in np.flatnonzero(matched):
            n, row = rows[int(k[i])]
            fx_i, fy_i = (_number(row[c], meta_path, n, METADATA_HEADER[c]) for c in (1, 2))
            # the app writes 1.0 when it has no focal length at all
            fx[i] = fx_i if fx_i is not None and fx_i > 1.0 else None
            fy[i] = fy_i if fy_i is not None and fy_i > 1.0 else None
            d = _number(row[9], meta_path, n, "Focus distance")
            if d is not None and d < 0:
                raise DataFormatError(f"Focus distance {d} < 0 dioptres", meta_path, n)
            dioptres[i] = d
            af_modes[i] = _number(row[10], meta_path, n, "AF mode", int)
        self.camera = self._camera(fx, fy)
        self._video = VideoSequence(self.path / "movie.mp4", self.camera, t_ns * 1e-9, name=self.name)
        sidecar = read_focus_sidecar(self.path, self.camera)
        level = sidecar.calibration_level or CalibrationLevel.UNCALIBRATED
        states = infer_af_states(dioptres)
        readings = [None if d is None else FocusReading.from_camera2(
            d, level, timestamp_s=float(t) * 1e-9, af_state=AfState.INACTIVE if mode == AF_MODE_OFF else state)
            for d, t, mode, state in zip(dioptres, t_ns, af_modes, states)]
        imu_path = self.path / "gyro_accel.csv"
        imu = read_imu_csv(imu_path) if imu_path.is_file() else None
        self._set_frames(t_ns, readings, fx, imu, camera2_focus_setup(level, sidecar, "MARS logger"))

    @property
    def rolling_shutter_readout_s(self) -> float | None:
        """The median ``Frame readout time`` of the capture results (SENSOR_ROLLING_SHUTTER_SKEW), None when none."""
        return self._readout_s

    def _camera(self, fx: list, fy: list) -> PinholeCamera:
        yaml_path = self.path / "camera.yaml"
        if yaml_path.is_file():
            return read_camera_yaml(yaml_path)[0]
        capture = cv2.VideoCapture(str(self.path / "movie.mp4"))
        width, height = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        capture.release()
        first = next((i for i, f in enumerate(fx) if f is not None and fy[i] is not None), None)
        if first is None or width <= 0 or height <= 0:
            raise DataFormatError("no focal length in movie_metadata.csv (or an unreadable video): add a camera.yaml "
                                  "with the phone's intrinsics", self.path)
        return PinholeCamera(width, height, fx[first], fy[first], (width - 1) / 2.0, (height - 1) / 2.0)

    def _read(self, index: int, grey: bool) -> np.ndarray:
        return self._video._read(index, grey)


def read_mars(path: str | Path) -> MarsSequence:
    return MarsSequence(path)


def _f32(value: float) -> str:
    """A float as Java prints a Camera2 Float (32-bit)."""
    return repr(float(np.float32(value)))


def write_mars(sequence: Sequence, out_dir: str | Path) -> Path:
    """Write ``sequence`` as a MARS logger folder (see :mod:`slamscale.sequences._camera2_export` for how focus,
    IMU and frames are expressed), with the sidecars focus_setup.json (the calibration level MARS cannot record,
    the AF window), camera.yaml and groundtruth.txt. Exposure, frame duration and ISO are written ``null`` (not
    known), the readout time as the sequence's ``rolling_shutter_readout_s`` (``null`` when None). Whole or not at
    all."""
    stream = camera2_stream(sequence)
    camera = sequence.camera
    lens = sequence.lens
    with staged_folder(out_dir) as tmp:
        write_video(tmp / "movie.mp4", sequence)
        frame_lines = [FRAME_TIMES_HEADER] + [str(t // 1000 * 1000) for t in stream.time_ns]
        (tmp / "frame_timestamps.txt").write_text("\n".join(frame_lines) + "\n")
        rows = [",".join(METADATA_HEADER)]
        readout = "null" if sequence.rolling_shutter_readout_s is None else str(
            int(round(sequence.rolling_shutter_readout_s * 1e9)))
        for i, t in enumerate(stream.time_ns):
            d = stream.dioptres[i]
            fx = stream.fx_px[i]
            rows.append(",".join([str(int(t)), _f32(fx), _f32(fx * camera.fy_px / camera.fx_px), str(i), "null",
                                  "null", readout, "null", "null" if lens is None else _f32(lens.focal_length_mm),
                                  "null" if d is None else _f32(d), str(AF_MODE_CONTINUOUS_VIDEO)]))
        (tmp / "movie_metadata.csv").write_text("\n".join(rows) + "\n")
        if stream.imu is not None:
            imu = stream.imu
            lines = [",".join(IMU_HEADER)] + [",".join([str(int(t)), *(_f32(v) for v in g), *(_f32(v) for v in a)])
                                              for t, g, a in zip(imu.time_ns, imu.gyro_rad_s, imu.accel_m_s2)]
            (tmp / "gyro_accel.csv").write_text("\n".join(lines) + "\n")
        write_camera2_sidecars(tmp, sequence, stream.level, with_level=True)
        (tmp / "camera.yaml").write_text(camera_yaml_text(camera))
    return Path(out_dir)

