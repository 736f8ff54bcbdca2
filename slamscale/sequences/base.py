"""The common interface of every recorded sequence (session folder, TUM RGB-D, EuRoC, KITTI, MARS logger,
VideoIMUCapture, video).

A reader gives a :class:`Sequence`: ``camera`` (the calibrated, possibly distorted camera), ``len(seq)`` frames
with ``timestamps_s`` (N,) strictly increasing, lazily loaded images, and optionally focus readings (with the
:class:`FocusSetup` that turns them into distances), per-frame focal lengths (focus breathing), a ground-truth
trajectory (world_from_cam, metres), depth maps (metres) and lens data. ``image(i, undistort=True)`` returns the
image remapped to the pinhole camera ``camera.without_distortion()`` (same K, no distortion).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from slamscale.validate import positive_float
from slamscale.actuator_compensation import ActuatorCompensation
from slamscale.calibration import LensPositionModel
from slamscale.camera import PinholeCamera
from slamscale.camera_api import DEFAULT_SIGMA_POLICY, CalibrationLevel, FocusReading
from slamscale.focus import Roi
from slamscale.errors import CorruptFrameError, DataFormatError, InvalidInputError
from slamscale.trajectory import Trajectory

__all__ = ["FocusSetup", "LensInfo", "Sequence", "read_image_file"]


@dataclass(frozen=True)
class LensInfo:
    """Lens and sensor data a recording may carry (for the thin-lens model): millimetres and micrometres."""

    focal_length_mm: float
    f_number: float
    pixel_pitch_um: float

    def __post_init__(self) -> None:
        for name in ("focal_length_mm", "f_number", "pixel_pitch_um"):
            object.__setattr__(self, name, positive_float(name, getattr(self, name)))

    def to_mapping(self) -> dict[str, float]:
        return {"focal_length_mm": self.focal_length_mm, "f_number": self.f_number,
                "pixel_pitch_um": self.pixel_pitch_um}

    @classmethod
    def from_mapping(cls, data: Any, path: Path | None = None) -> "LensInfo":
        keys = {"focal_length_mm", "f_number", "pixel_pitch_um"}
        if not isinstance(data, dict) or set(data) != keys:
            got = sorted(data) if isinstance(data, dict) else type(data).__name__
            raise DataFormatError(f"lens must have exactly the keys {sorted(keys)}, got {got}", path)
        try:
            return cls(**data)
        except InvalidInputError as exc:
            raise DataFormatError(f"lens: {exc}", path) from None


@dataclass(frozen=True)
class FocusSetup:
    """How a recording's focus readings become distances: part of every :class:`Sequence` (``focus_setup``).

    calibration: the lens-position model of this camera unit (reading -> distance), or None when the recording
    carries no usable one (then ``no_calibration_reason`` says why: no readings at all, or readings with no physical
    unit such as Camera2 UNCALIBRATED focus distances, which need a ``slamscale calibrate`` of that phone);
    calibration_sigma: the model's lens-position standard deviation in use, in the reading's unit (None: the
    observation's default); compensation: the unit's measured hysteresis and gravity sag (the model then reads
    compensated positions); af_roi: the autofocus window in frame pixels (None: the centre quarter).
    calibration_level: for readings that are physical dioptres read through
    :meth:`~slamscale.calibration.LinearDioptreModel.physical_dioptres` (Android Camera2, libcamera), their
    calibration level (CALIBRATED or APPROXIMATE); :meth:`position_sigma_for` then gives the reading's sigma by the
    one policy of :meth:`slamscale.camera_api.SigmaPolicy.dioptre_sigma`, which depends on the reading (a fraction of
    it, with a floor), so it cannot be a single ``calibration_sigma``. None for every other recording.
    coc_mm: the circle of confusion of the focus measurement in mm (two pixels of the sensor at the resolution the
    autofocus measures at: its native pitch, not the recorded video's), which decides the depth of field of a
    reading; None: two pixels of the recorded frames (a wider, more permissive depth of field).
    synthesized: when the readings are not a camera's but were synthesized (:mod:`slamscale.sim.synthetic_focus`),
    how and from what truth, for the results to say so; empty for a recording's own readings.
    """

    calibration: LensPositionModel | None = None
    calibration_sigma: float | None = None
    compensation: ActuatorCompensation | None = None
    af_roi: Roi | None = None
    no_calibration_reason: str = "the recording has no focus readings"
    calibration_level: CalibrationLevel | None = None
    coc_mm: float | None = None
    synthesized: str = ""

    def __post_init__(self) -> None:
        if self.calibration is not None and not isinstance(self.calibration, LensPositionModel):
            raise InvalidInputError(f"FocusSetup.calibration must be a slamscale.calibration model, got "
                                    f"{type(self.calibration).__name__}")
        if self.calibration_sigma is not None:
            sigma = self.calibration_sigma
            if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not sigma >= 0 or sigma == float("inf"):
                raise InvalidInputError(f"FocusSetup.calibration_sigma must be a finite number >= 0, got {sigma!r}")
        if self.compensation is not None and not isinstance(self.compensation, ActuatorCompensation):
            raise InvalidInputError("FocusSetup.compensation must be an ActuatorCompensation, got "
                                    f"{type(self.compensation).__name__}")
        if self.coc_mm is not None and (isinstance(self.coc_mm, bool) or not isinstance(self.coc_mm, (int, float))
                                        or not 0 < self.coc_mm < float("inf")):
            raise InvalidInputError(f"FocusSetup.coc_mm must be a finite number > 0, got {self.coc_mm!r}")
        if self.af_roi is not None and not isinstance(self.af_roi, Roi):
            raise InvalidInputError(f"FocusSetup.af_roi must be a slamscale.focus.Roi, got {type(self.af_roi).__name__}")
        if self.calibration_level is not None:
            if self.calibration_level not in (CalibrationLevel.CALIBRATED, CalibrationLevel.APPROXIMATE):
                raise InvalidInputError("FocusSetup.calibration_level must be CalibrationLevel.CALIBRATED or "
                                        f"APPROXIMATE (physical dioptres), got {self.calibration_level!r}")
            if self.calibration is None or self.calibration_sigma is not None:
                raise InvalidInputError("FocusSetup.calibration_level needs the physical-dioptre calibration and no "
                                        "calibration_sigma (the level gives the sigma per reading)")

    @property
    def has_calibration(self) -> bool:
        return self.calibration is not None

    def position_sigma_for(self, position: float) -> float | None:
        """The lens-position standard deviation (reading units) of a reading at ``position``: ``calibration_sigma``
        when set; for physical dioptres at a ``calibration_level``, that level's dioptre sigma
        (:meth:`slamscale.camera_api.SigmaPolicy.dioptre_sigma`); None otherwise (the observation's default)."""
        if self.calibration_level is not None:
            return DEFAULT_SIGMA_POLICY.dioptre_sigma(self.calibration_level, position)
        return self.calibration_sigma


def read_image_file(path: Path, grey: bool, index_file: Path | None = None, line: int | None = None) -> np.ndarray:
    """Read an 8-bit image (grey (H, W) or BGR (H, W, 3)); a missing or unreadable file is a DataFormatError."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
    if image is None:
        raise DataFormatError(f"cannot read image {path}", index_file or path, line)
    return image


class Sequence(abc.ABC):
    """A recorded sequence. Subclasses set ``name``, ``camera`` and implement ``timestamps_s``, ``_read``."""

    name: str
    camera: PinholeCamera

    def __init__(self) -> None:
        self._undistort_maps: tuple[np.ndarray, np.ndarray] | None = None

    @property
    @abc.abstractmethod
    def timestamps_s(self) -> np.ndarray:
        """(N,) float64 frame timestamps, strictly increasing."""

    @abc.abstractmethod
    def _read(self, index: int, grey: bool) -> np.ndarray:
        """The stored (distorted) image of frame ``index``."""

    def __len__(self) -> int:
        return int(self.timestamps_s.shape[0])

    def _check_index(self, index: int) -> int:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise InvalidInputError(f"frame index must be an integer, got {index!r}")
        if not 0 <= int(index) < len(self):
            raise InvalidInputError(f"frame index {index} out of range for {len(self)} frames of {self.name}")
        return int(index)

    def image(self, index: int, grey: bool = True, undistort: bool = True) -> np.ndarray:
        """Frame ``index`` as uint8 (H, W) grey or (H, W, 3) BGR; undistorted to ``camera.without_distortion()``.

        A frame that cannot be read (missing, truncated or undecodable file) or has the wrong size raises
        CorruptFrameError (a DataFormatError) carrying ``frame_index``: a pipeline can skip that frame and report it.
        """
        index = self._check_index(index)
        try:
            image = self._read(index, grey)
        except CorruptFrameError:
            raise
        except DataFormatError as exc:
            raise CorruptFrameError(f"frame {index}: {exc}", index) from None
        if image.shape[:2] != (self.camera.height_px, self.camera.width_px):
            raise CorruptFrameError(f"{self.name}: frame {index} is {image.shape[1]}x{image.shape[0]}, the camera is "
                                    f"{self.camera.width_px}x{self.camera.height_px}", index)
        if not undistort or not self.camera.has_distortion:
            return image
        if self._undistort_maps is None:
            self._undistort_maps = cv2.initUndistortRectifyMap(
                self.camera.K, self.camera.dist_coeffs, None, self.camera.K, self.camera.size, cv2.CV_32FC1)
        map_x, map_y = self._undistort_maps
        return cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    @property
    def undistorted_camera(self) -> PinholeCamera:
        return self.camera.without_distortion()

    def focus(self, index: int) -> FocusReading | None:
        """The focus reading of frame ``index``, or None when the recording has none."""
        self._check_index(index)
        return None

    def focal_length_px(self, index: int) -> float | None:
        """The horizontal focal length in pixels of frame ``index`` as the recording reports it per frame (phone
        recorders report it from the lens's focus distance: focus breathing, the image magnifies as the lens moves
        near; the vertical focal length scales by the same factor), or None when the recording reports none (then
        ``camera.fx_px`` holds for every frame). The scale unit (:func:`slamscale.dff.scale_unit_mm_per_px`) needs
        it at the frame of a DFF reading."""
        self._check_index(index)
        return None

    def focus_fom(self, index: int) -> float | None:
        """The autofocus figure of merit of frame ``index`` (as libcamera's FocusFoM: higher = sharper, measured
        in the recording's AF window), or None when the recording has none."""
        self._check_index(index)
        return None

    def pitch_deg(self, index: int) -> float | None:
        """The elevation of the camera's optical axis above the horizontal at frame ``index``, in degrees (+90:
        looking straight up, -90: straight down), as the IMU's gravity vector gives it; None when not recorded."""
        self._check_index(index)
        return None

    @property
    def groundtruth(self) -> Trajectory | None:
        """Ground-truth camera trajectory (world_from_cam, metres), or None."""
        return None

    def depth_m(self, index: int) -> np.ndarray | None:
        """(H, W) float64 depth in metres (0 = no reading), or None when the recording has no depth."""
        self._check_index(index)
        return None

    @property
    def has_depth(self) -> bool:
        """Whether the recording has depth maps at all (``depth_m`` is None for every frame when not)."""
        return False

    @property
    def lens(self) -> LensInfo | None:
        return None

    @property
    def rolling_shutter_readout_s(self) -> float | None:
        """The time from the exposure of the image's first row to its last row's, when the recording says (Camera2's
        SENSOR_ROLLING_SHUTTER_SKEW); None: it does not (a global shutter, or not recorded)."""
        return None

    @property
    def focus_setup(self) -> FocusSetup:
        """How this recording's focus readings become distances (calibration, its sigma, compensation, AF window)."""
        return FocusSetup()

    def groundtruth_world_from_cam(self, index: int, max_difference_s: float = 0.02) -> np.ndarray | None:
        """(4, 4) ground-truth world_from_cam nearest in time to frame ``index`` (within max_difference_s)."""
        index = self._check_index(index)
        gt = self.groundtruth
        if gt is None or len(gt) == 0:
            return None
        t = self.timestamps_s[index]
        k = int(nearest_indices(gt.timestamps_s, np.array([t]))[0])
        if abs(gt.timestamps_s[k] - t) > max_difference_s:
            return None
        return gt.take([k]).world_from_cam()[0]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, {len(self)} frames, {self.camera.width_px}x{self.camera.height_px})"


def nearest_indices(reference_s: np.ndarray, query_s: np.ndarray) -> np.ndarray:
    """For each query time, the index of the nearest reference time (reference increasing, non-empty)."""
    ref = np.asarray(reference_s)
    k = np.clip(np.searchsorted(ref, query_s), 1, max(len(ref) - 1, 1))
    if len(ref) == 1:
        return np.zeros(len(query_s), dtype=np.intp)
    left = np.abs(ref[k - 1] - query_s) <= np.abs(ref[k] - query_s)
    return np.where(left, k - 1, k).astype(np.intp)
