"""EuRoC MAV sequences (ASL folder layout): mav0/cam0/data.csv, data/*.png, sensor.yaml.

Ground truth is read from ``mav0/groundtruth_tum.txt`` (TUM format, seconds) or else from the original
``mav0/state_groundtruth_estimate0/data.csv`` (ns, p xyz, q wxyz, ...). Both give the BODY (IMU) pose
world_from_body; the camera pose is ``world_from_cam = world_from_body @ body_from_cam`` with body_from_cam the
``T_BS`` of cam0/sensor.yaml.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.sequences._yaml import read_simple_yaml
from slamscale.sequences.base import Sequence, read_image_file
from slamscale.trajectory import Trajectory

__all__ = ["EurocSequence", "read_euroc", "find_mav0"]


def find_mav0(path: str | Path) -> Path:
    path = Path(path)
    for candidate in (path, path / "mav0"):
        if (candidate / "cam0" / "data.csv").is_file():
            return candidate
    raise DataFormatError("not a EuRoC folder: no mav0/cam0/data.csv", path)


def _sensor(path: Path) -> tuple[PinholeCamera, np.ndarray]:
    if not path.is_file():
        raise DataFormatError("sensor.yaml missing", path)
    data = read_simple_yaml(path)
    try:
        if data.get("camera_model", "pinhole") != "pinhole" or \
                data.get("distortion_model", "radial-tangential") != "radial-tangential":
            raise DataFormatError(f"unsupported camera/distortion model {data.get('camera_model')}/"
                                  f"{data.get('distortion_model')} (need pinhole/radial-tangential)", path)
        fu, fv, cu, cv = (float(v) for v in data["intrinsics"])
        width, height = (int(v) for v in data["resolution"])
        camera = PinholeCamera(width, height, fu, fv, cu, cv, tuple(float(d) for d in data["distortion_coefficients"]))
        t_bs = np.asarray(data["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
    except KeyError as exc:
        raise DataFormatError(f"missing key {exc}", path) from None
    except (TypeError, ValueError, OverflowError, InvalidInputError) as exc:
        raise DataFormatError(f"bad sensor parameters: {exc}", path) from None
    try:
        Trajectory.from_matrices(np.zeros(1), t_bs[None])
    except InvalidInputError:
        raise DataFormatError("T_BS is not a rigid transform", path) from None
    return camera, t_bs


def _read_lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"cannot read: {exc}", path) from None


def _read_asl_groundtruth(path: Path) -> Trajectory:
    rows = []
    for number, raw in enumerate(_read_lines(path), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split(",")
        try:
            values = [float(f) for f in fields[:8]]
        except ValueError:
            raise DataFormatError("non-numeric value", path, number) from None
        if len(values) < 8 or not all(math.isfinite(v) for v in values):
            raise DataFormatError("expected at least 8 finite columns (timestamp ns, p xyz, q wxyz)", path, number)
        rows.append(values)
    if not rows:
        raise DataFormatError("no poses", path)
    a = np.asarray(rows)
    try:
        return Trajectory(a[:, 0] * 1e-9, a[:, 1:4], a[:, [5, 6, 7, 4]])
    except InvalidInputError as exc:
        raise DataFormatError(str(exc), path) from None


class EurocSequence(Sequence):
    def __init__(self, path: str | Path) -> None:
        super().__init__()
        self.mav0 = find_mav0(path)
        self.name = self.mav0.parent.name if self.mav0.name == "mav0" else self.mav0.name
        cam = self.mav0 / "cam0"
        self.camera, self.body_from_cam = _sensor(cam / "sensor.yaml")
        index = cam / "data.csv"
        ns: list[int] = []
        self._images: list[str] = []
        for number, raw in enumerate(_read_lines(index), start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            fields = [f.strip() for f in line.split(",")]
            if len(fields) != 2:
                raise DataFormatError(f"expected 'timestamp_ns,filename', got {len(fields)} columns", index, number)
            if not re.fullmatch(r"[0-9]{1,19}", fields[0]) or int(fields[0]) >= 2**63:
                raise DataFormatError(f"timestamp {fields[0]!r} is not a whole number of nanoseconds in "
                                      "[0, 2^63)", index, number)
            t = int(fields[0])
            if ns and t <= ns[-1]:
                raise DataFormatError(f"timestamp {t} does not follow {ns[-1]}", index, number)
            if not (cam / "data" / fields[1]).is_file():
                raise DataFormatError(f"image {fields[1]!r} is missing", index, number)
            ns.append(t)
            self._images.append(fields[1])
        if not ns:
            raise DataFormatError("no frames", index)
        self.timestamps_ns = np.asarray(ns, dtype=np.int64)
        self._timestamps = self.timestamps_ns.astype(np.float64) * 1e-9
        self._timestamps.setflags(write=False)
        self._groundtruth = None
        body = self.groundtruth_body
        if body is not None:
            self._groundtruth = Trajectory.from_matrices(body.timestamps_s, body.world_from_cam() @ self.body_from_cam)

    @property
    def groundtruth_body(self) -> Trajectory | None:
        """The ground truth as stored: world_from_body (IMU frame), or None."""
        tum = self.mav0 / "groundtruth_tum.txt"
        asl = self.mav0 / "state_groundtruth_estimate0" / "data.csv"
        if tum.is_file():
            return Trajectory.read_tum(tum)
        if asl.is_file():
            return _read_asl_groundtruth(asl)
        return None

    @property
    def timestamps_s(self) -> np.ndarray:
        return self._timestamps

    def _read(self, index: int, grey: bool) -> np.ndarray:
        return read_image_file(self.mav0 / "cam0" / "data" / self._images[index], grey, self.mav0 / "cam0" / "data.csv")

    @property
    def groundtruth(self) -> Trajectory | None:
        """world_from_cam of cam0 = world_from_body @ T_BS."""
        return self._groundtruth


def read_euroc(path: str | Path) -> EurocSequence:
    return EurocSequence(path)
