"""The slamscale recorded-session folder format: read and write (the format is documented in datasets/README.md).

    SESSION/
      session.json     format, version, name, frame_count, camera (intrinsics + OpenCV distortion), lens or null,
                       focus {unit, calibration_level, source}, depth_scale, video (null or a file name);
                       optional: af_roi [x, y, w, h] (frame pixels), focus_calibration (a calibration model dict),
                       focus_calibration_sigma (its lens-position sigma in use, focus units; needs focus_calibration),
                       actuator_compensation (ActuatorCompensation.to_dict(): measured hysteresis and gravity)
      frames.csv       index,timestamp_s,image,lens_position,af_state[,focus_fom][,pitch_deg]   (one row per frame)
      images/          000000.png ... (8-bit grey or BGR PNG); with "video", ``image`` is the video frame number
      groundtruth.txt  optional TUM trajectory (world_from_cam, metres) at frame timestamps
      depth/           optional 000000.png ... 16-bit PNG, metres = value / depth_scale, 0 = no reading
      focus_truth.json optional ground truth of the focus (simulator): per AF lock and per frame

A focus reading's timestamp is its frame's timestamp; ``lens_position`` and ``af_state`` are empty when a frame
has no reading.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from slamscale.validate import finite_array, finite_float, positive_float
from slamscale.actuator_compensation import ActuatorCompensation
from slamscale.calibration import LensPositionModel
from slamscale.camera import PinholeCamera
from slamscale.camera_api import AfState, CalibrationLevel, FocusReading, FocusSource, FocusUnit
from slamscale.errors import DataFormatError, InvalidInputError, SlamScaleError
from slamscale.focus import Roi
from slamscale.io_utils import write_json_atomic
from slamscale.outputs import OutputKind, claim_output
from slamscale.sequences._session_meta import (FOCUS_TRUTH_FILE, FocusTruth, check_focus_calibration_sigma,
                                               parse_actuator_compensation, parse_af_roi, parse_focus_calibration,
                                               parse_focus_calibration_sigma, read_focus_truth)
from slamscale.sequences.base import FocusSetup, LensInfo, Sequence, read_image_file
from slamscale.sequences.video import VideoSequence
from slamscale.trajectory import Trajectory

__all__ = ["FORMAT_NAME", "FRAMES_HEADER", "FOM_COLUMN", "PITCH_COLUMN", "FocusTruth", "SessionSequence", "SessionWriter",
           "read_session"]

FORMAT_NAME = "slamscale-session"
FORMAT_VERSION = 1
FRAMES_HEADER = ["index", "timestamp_s", "image", "lens_position", "af_state"]
FOM_COLUMN = "focus_fom"  # optional sixth column: the AF figure of merit (libcamera FocusFoM)
PITCH_COLUMN = "pitch_deg"  # optional last column: optical-axis elevation from the IMU (deg, + looking up)
_OPTIONAL_COLUMNS = (FOM_COLUMN, PITCH_COLUMN)  # in this order, each present or not
_CAMERA_KEYS = {"width_px", "height_px", "fx_px", "fy_px", "cx_px", "cy_px", "distortion"}
_SESSION_KEYS = {"format", "version", "name", "frame_count", "camera", "lens", "focus", "depth_scale", "video"}
_OPTIONAL_SESSION_KEYS = {"af_roi", "focus_calibration", "focus_calibration_sigma", "actuator_compensation",
                          "focus_coc_mm"}
_FOCUS_UNITS = {"none": None, **{u.value: u for u in FocusUnit}}


def _camera_mapping(camera: PinholeCamera) -> dict[str, Any]:
    return {"width_px": int(camera.width_px), "height_px": int(camera.height_px), "fx_px": float(camera.fx_px),
            "fy_px": float(camera.fy_px), "cx_px": float(camera.cx_px), "cy_px": float(camera.cy_px),
            "distortion": list(camera.distortion)}


class SessionWriter:
    """Write a session folder. Files go to a hidden temporary folder next to ``out_dir``, renamed to ``out_dir``
    by ``close()``: an interrupted or failed write leaves no folder that reads as a valid session, and the next
    writer of that path removes what an interrupted one left (``slamscale.outputs``). An existing path is refused.

    focus_unit: "dioptres", "motor_count", "normalized" or "none"; every reading must be in this unit (and share
    the first reading's calibration level and source). af_roi: the autofocus window in frame pixels (whose figure
    of merit ``add_frame(focus_fom=...)`` records). focus_calibration: the module's lens-position model (e.g. the
    published dioptre map), stored with ``to_dict()`` so readers can interpret ``lens_position``.
    focus_calibration_sigma: that model's lens-position sigma in use (focus units, >= 0; needs focus_calibration).
    actuator_compensation: the unit's measured hysteresis and gravity sensitivity
    (:class:`slamscale.actuator_compensation.ActuatorCompensation`; needs focus_calibration, whose model then reads
    compensated positions).
    """

    def __init__(self, out_dir: str | Path, camera: PinholeCamera, lens: LensInfo | None, focus_unit: str,
                 depth_scale: float = 5000.0, *, name: str | None = None, af_roi: Roi | None = None,
                 focus_calibration: LensPositionModel | None = None,
                 focus_calibration_sigma: float | None = None,
                 actuator_compensation: ActuatorCompensation | None = None,
                 focus_coc_mm: float | None = None) -> None:
        self.out_dir = Path(out_dir)
        self.focus_coc_mm = None if focus_coc_mm is None else positive_float("focus_coc_mm", focus_coc_mm)
        if os.path.lexists(self.out_dir):
            raise InvalidInputError(f"session folder {self.out_dir} already exists; choose a new path or remove it")
        if focus_unit not in _FOCUS_UNITS:
            raise InvalidInputError(f"unknown focus_unit {focus_unit!r}; expected one of {sorted(_FOCUS_UNITS)}")
        self.camera, self.lens, self.focus_unit = camera, lens, focus_unit
        self.depth_scale = positive_float("depth_scale", depth_scale)
        self.name = name or self.out_dir.name
        if af_roi is not None:
            if not isinstance(af_roi, Roi):
                raise InvalidInputError(f"af_roi must be a slamscale.focus.Roi, got {type(af_roi).__name__}")
            af_roi.validate((camera.height_px, camera.width_px))
        if focus_calibration is not None and not isinstance(focus_calibration, LensPositionModel):
            raise InvalidInputError("focus_calibration must be a slamscale.calibration model, got "
                                    f"{type(focus_calibration).__name__}")
        self.af_roi, self.focus_calibration = af_roi, focus_calibration
        self.focus_calibration_sigma = check_focus_calibration_sigma(focus_calibration_sigma, focus_calibration)
        if actuator_compensation is not None:
            if not isinstance(actuator_compensation, ActuatorCompensation):
                raise InvalidInputError("actuator_compensation must be a slamscale.actuator_compensation."
                                        f"ActuatorCompensation, got {type(actuator_compensation).__name__}")
            if focus_calibration is None:
                raise InvalidInputError("actuator_compensation needs a focus_calibration: pass the model it belongs to")
        self.actuator_compensation = actuator_compensation
        self._focus_truth: FocusTruth | None = None
        self._slot = claim_output(self.out_dir, OutputKind.SESSION)
        try:
            self._tmp = self._slot.begin_folder()
            (self._tmp / "images").mkdir()
        except BaseException:
            self._slot.release()
            raise
        self._rows: list[list[str]] = []
        self._poses: list[tuple[float, np.ndarray]] = []
        self._focus_meta: tuple[CalibrationLevel, FocusSource] | None = None
        self._closed = False

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def abort(self) -> None:
        """Delete the temporary folder without producing a session."""
        self._closed = True
        self._slot.discard_folder()
        self._slot.release()

    def add_frame(self, timestamp_s: float, image: np.ndarray, focus: FocusReading | None = None,
                  world_from_cam: np.ndarray | None = None, depth_m: np.ndarray | None = None,
                  focus_fom: float | None = None, pitch_deg: float | None = None) -> int:
        """Add one frame; returns its index. image: (H, W) or (H, W, 3) uint8 at the camera's size;
        world_from_cam: (4, 4) ground truth; depth_m: (H, W) metres, 0 = no reading; focus_fom: the AF figure of
        merit of this frame (finite, higher = sharper; None = not reported); pitch_deg: the elevation of the optical
        axis above the horizontal from the IMU's gravity vector (degrees in [-90, 90], + looking up; None = not
        reported)."""
        if self._closed:
            raise InvalidInputError("SessionWriter is closed")
        t = finite_float("timestamp_s", timestamp_s)
        index = len(self._rows)
        if self._rows and t <= float(self._rows[-1][1]):
            raise InvalidInputError(f"timestamp_s {t!r} of frame {index} does not follow {self._rows[-1][1]}")
        fom = "" if focus_fom is None else repr(finite_float("focus_fom", focus_fom))
        pitch = ""
        if pitch_deg is not None:
            pitch_value = finite_float("pitch_deg", pitch_deg)
            if abs(pitch_value) > 90.0:
                raise InvalidInputError(f"pitch_deg must be in [-90, 90] degrees (optical-axis elevation), got "
                                        f"{pitch_deg!r}")
            pitch = repr(pitch_value)
        image = np.asarray(image)
        size = (self.camera.height_px, self.camera.width_px)
        if image.dtype != np.uint8 or image.shape[:2] != size or image.ndim not in (2, 3) or \
                (image.ndim == 3 and image.shape[2] != 3):
            raise InvalidInputError(f"image must be uint8 of shape {size} or {size + (3,)}, got {image.dtype} "
                                    f"{image.shape}; convert with np.clip(x * 255, 0, 255).astype(np.uint8)")
        lens_position, af_state = "", ""
        if focus is not None:
            if self.focus_unit == "none" or focus.unit is not _FOCUS_UNITS[self.focus_unit]:
                raise InvalidInputError(f"focus reading in {focus.unit.value} but the session's focus_unit is "
                                        f"{self.focus_unit!r}")
            meta = (focus.calibration_level, focus.source)
            if self._focus_meta is None:
                self._focus_meta = meta
            elif meta != self._focus_meta:
                raise InvalidInputError(f"focus reading {meta} differs from the session's {self._focus_meta}")
            lens_position, af_state = repr(focus.value), focus.af_state.value
        if depth_m is not None:
            d = finite_array("depth_m", depth_m, size)
            if np.any(d < 0):
                raise InvalidInputError("depth_m must be >= 0 (0 = no reading)")
            raw = np.round(d * self.depth_scale)
            if raw.max(initial=0) > 65535:
                raise InvalidInputError(f"depth {d.max():.3f} m exceeds 65535 / depth_scale = "
                                        f"{65535 / self.depth_scale:.3f} m; use a smaller depth_scale")
            (self._tmp / "depth").mkdir(exist_ok=True)
            self._imwrite(self._tmp / "depth" / f"{index:06d}.png", raw.astype(np.uint16))
        if world_from_cam is not None:
            m = finite_array("world_from_cam", world_from_cam, (4, 4))
            Trajectory.from_matrices(np.array([t]), m[None])  # validates rigidity
            self._poses.append((t, m))
        image_name = f"images/{index:06d}.png"
        self._imwrite(self._tmp / image_name, image)
        self._rows.append([str(index), repr(t), image_name, lens_position, af_state, fom, pitch])
        return index

    def set_focus_truth(self, truth: FocusTruth) -> None:
        """Ground truth of the focus (written as focus_truth.json on close); frames must exist by then."""
        if not isinstance(truth, FocusTruth):
            raise InvalidInputError(f"set_focus_truth needs a FocusTruth, got {type(truth).__name__}")
        self._focus_truth = truth

    @staticmethod
    def _imwrite(path: Path, image: np.ndarray) -> None:
        if not cv2.imwrite(str(path), image):
            raise SlamScaleError(f"cannot write {path}")

    def close(self) -> None:
        """Write the index files and rename the folder into place."""
        if self._closed:
            return
        try:
            if not self._rows:
                raise InvalidInputError("a session needs at least one frame")
            keep = [5 + k for k in range(len(_OPTIONAL_COLUMNS)) if any(row[5 + k] for row in self._rows)]
            with open(self._tmp / "frames.csv", "w", newline="") as fh:
                writer = csv.writer(fh, lineterminator="\n")
                writer.writerow(FRAMES_HEADER + [_OPTIONAL_COLUMNS[k - 5] for k in keep])
                writer.writerows([row[:5] + [row[k] for k in keep] for row in self._rows])
            if self._focus_truth is not None:
                self._focus_truth.check_frames(len(self._rows))
                write_json_atomic(self._tmp / FOCUS_TRUTH_FILE, self._focus_truth.to_mapping())
            if self._poses:
                Trajectory.from_matrices(np.array([p[0] for p in self._poses]),
                                         np.stack([p[1] for p in self._poses])).write_tum(self._tmp / "groundtruth.txt")
            level, source = self._focus_meta or (CalibrationLevel.UNCALIBRATED, FocusSource.SIMULATOR)
            meta: dict[str, Any] = {
                "format": FORMAT_NAME, "version": FORMAT_VERSION, "name": self.name, "frame_count": len(self._rows),
                "camera": _camera_mapping(self.camera), "lens": self.lens.to_mapping() if self.lens else None,
                "focus": {"unit": self.focus_unit, "calibration_level": level.name, "source": source.value},
                "depth_scale": self.depth_scale, "video": None,
            }
            if self.af_roi is not None:
                meta["af_roi"] = list(self.af_roi.as_tuple())
            if self.focus_calibration is not None:
                meta["focus_calibration"] = self.focus_calibration.to_dict()
            if self.focus_calibration_sigma is not None:
                meta["focus_calibration_sigma"] = self.focus_calibration_sigma
            if self.actuator_compensation is not None:
                meta["actuator_compensation"] = self.actuator_compensation.to_dict()
            if self.focus_coc_mm is not None:
                meta["focus_coc_mm"] = self.focus_coc_mm
            write_json_atomic(self._tmp / "session.json", meta)
            self._slot.commit_folder()
        except BaseException:
            self.abort()
            raise
        self._closed = True
        self._slot.release()


def _optional_positive(value: Any, name: str, path: Path) -> float | None:
    if value is None:
        return None
    try:
        return positive_float(name, value)
    except InvalidInputError as exc:
        raise DataFormatError(str(exc), path) from None


class SessionSequence(Sequence):
    """A session folder written by SessionWriter (or by hand following datasets/README.md)."""

    def __init__(self, path: str | Path) -> None:
        super().__init__()
        self.path = Path(path)
        meta_path = self.path / "session.json"
        try:
            meta = json.loads(meta_path.read_text())
        except FileNotFoundError:
            raise DataFormatError("not a session folder: session.json missing", meta_path) from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DataFormatError(f"cannot parse session.json: {exc}", meta_path) from None
        if not isinstance(meta, dict) or not _SESSION_KEYS <= set(meta) <= _SESSION_KEYS | _OPTIONAL_SESSION_KEYS:
            got = sorted(meta) if isinstance(meta, dict) else type(meta).__name__
            raise DataFormatError(f"session.json must have exactly the keys {sorted(_SESSION_KEYS)} (optional: "
                                  f"{sorted(_OPTIONAL_SESSION_KEYS)}), got {got}", meta_path)
        if meta["format"] != FORMAT_NAME or meta["version"] != FORMAT_VERSION:
            raise DataFormatError(f"unsupported format {meta['format']!r} version {meta['version']!r}", meta_path)
        self.name = str(meta["name"])
        self.camera = self._parse_camera(meta["camera"], meta_path)
        self._lens = None if meta["lens"] is None else LensInfo.from_mapping(meta["lens"], meta_path)
        self._focus_unit, self._level, self._source = self._parse_focus(meta["focus"], meta_path)
        try:
            self.depth_scale = positive_float("depth_scale", meta["depth_scale"])
        except InvalidInputError as exc:
            raise DataFormatError(str(exc), meta_path) from None
        calibration = parse_focus_calibration(meta.get("focus_calibration"), meta_path)
        self._focus_setup = FocusSetup(
            calibration=calibration,
            calibration_sigma=parse_focus_calibration_sigma(meta.get("focus_calibration_sigma"), calibration,
                                                            meta_path),
            compensation=parse_actuator_compensation(meta.get("actuator_compensation"), calibration, meta_path),
            af_roi=parse_af_roi(meta.get("af_roi"), self.camera, meta_path),
            coc_mm=_optional_positive(meta.get("focus_coc_mm"), "focus_coc_mm", meta_path),
            no_calibration_reason="session.json records no focus_calibration")
        self._video = None
        if meta["video"] is not None:
            self._video = VideoSequence(self.path / str(meta["video"]), self.camera)
        self._read_frames(meta["frame_count"])
        gt_path = self.path / "groundtruth.txt"
        self._groundtruth = Trajectory.read_tum(gt_path) if gt_path.exists() else None
        self.focus_truth: FocusTruth | None = read_focus_truth(self.path / FOCUS_TRUTH_FILE, len(self))

    @staticmethod
    def _parse_camera(data: Any, path: Path) -> PinholeCamera:
        if not isinstance(data, dict) or set(data) != _CAMERA_KEYS:
            raise DataFormatError(f"camera must have exactly the keys {sorted(_CAMERA_KEYS)}", path)
        try:
            return PinholeCamera(**{**data, "distortion": tuple(data["distortion"])})
        except (InvalidInputError, TypeError) as exc:
            raise DataFormatError(f"camera: {exc}", path) from None

    @staticmethod
    def _parse_focus(data: Any, path: Path) -> tuple[FocusUnit | None, CalibrationLevel, FocusSource]:
        if not isinstance(data, dict) or set(data) != {"unit", "calibration_level", "source"}:
            raise DataFormatError("focus must have exactly the keys calibration_level, source, unit", path)
        if not isinstance(data["unit"], str) or data["unit"] not in _FOCUS_UNITS:
            raise DataFormatError(f"unknown focus unit {data['unit']!r}; expected one of {sorted(_FOCUS_UNITS)}",
                                  path)
        try:
            return (_FOCUS_UNITS[data["unit"]], CalibrationLevel[data["calibration_level"]],
                    FocusSource(data["source"]))
        except (KeyError, ValueError, TypeError):
            raise DataFormatError(f"unknown focus calibration_level or source in {data}", path) from None

    def _read_frames(self, frame_count: Any) -> None:
        path = self.path / "frames.csv"
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise DataFormatError(f"cannot read frames index: {exc}", path) from None
        rows = list(csv.reader(text.splitlines()))
        extra = rows[0][len(FRAMES_HEADER):] if rows else []
        if not rows or rows[0][:len(FRAMES_HEADER)] != FRAMES_HEADER or \
                extra not in ([c for c in _OPTIONAL_COLUMNS if c in extra],) or len(set(extra)) != len(extra):
            raise DataFormatError(f"header must be {','.join(FRAMES_HEADER)} (optionally ,{FOM_COLUMN} and/or "
                                  f",{PITCH_COLUMN}, in that order)", path, 1)
        n_columns = len(rows[0])
        i_fom = 5 + extra.index(FOM_COLUMN) if FOM_COLUMN in extra else None
        i_pitch = 5 + extra.index(PITCH_COLUMN) if PITCH_COLUMN in extra else None
        times, images, focus, foms, pitches = [], [], [], [], []
        for number, row in enumerate(rows[1:], start=2):
            if len(row) != n_columns:
                raise DataFormatError(f"expected {n_columns} columns, got {len(row)} (truncated?)", path, number)
            index, t_text, image, lens_position, af_state = row[:5]
            fom_text = row[i_fom] if i_fom is not None else ""
            pitch_text = row[i_pitch] if i_pitch is not None else ""
            if index != str(number - 2):
                raise DataFormatError(f"index {index!r} out of order: expected {number - 2} (missing frame?)",
                                      path, number)
            try:
                t = float(t_text)
                position = float(lens_position) if lens_position else None
                fom = float(fom_text) if fom_text else None
                pitch = float(pitch_text) if pitch_text else None
            except ValueError:
                raise DataFormatError(f"non-numeric timestamp, lens position, focus_fom or pitch_deg in {row}", path,
                                      number) from None
            if not all(math.isfinite(x) for x in (t, position, fom, pitch) if x is not None):
                raise DataFormatError(f"NaN or infinite value in {row}", path, number)
            if pitch is not None and abs(pitch) > 90.0:
                raise DataFormatError(f"pitch_deg {pitch_text} outside [-90, 90] degrees (optical-axis elevation; "
                                      "radians?)", path, number)
            if times and t <= times[-1]:
                raise DataFormatError(f"timestamp {t_text} does not follow {times[-1]!r}", path, number)
            reading = None
            if position is not None:
                if self._focus_unit is None:
                    raise DataFormatError("lens_position given but the session's focus unit is 'none'", path, number)
                try:
                    reading = FocusReading(position, self._focus_unit, self._level, self._source, t,
                                           AfState(af_state) if af_state else AfState.INACTIVE)
                except (InvalidInputError, ValueError) as exc:
                    raise DataFormatError(f"bad focus reading: {exc}", path, number) from None
            if self._video is not None:
                if image != str(number - 2):
                    raise DataFormatError(f"with a video, image must be the frame number {number - 2}", path, number)
            elif not image or not (self.path / image).is_file():
                raise DataFormatError(f"image file {image!r} is missing", path, number)
            times.append(t)
            images.append(image)
            focus.append(reading)
            foms.append(fom)
            pitches.append(pitch)
        if frame_count != len(times) or not times:
            raise DataFormatError(f"session.json says frame_count {frame_count!r} but frames.csv has {len(times)} "
                                  "rows (truncated index?)", path)
        if self._video is not None and len(self._video) != len(times):
            raise DataFormatError(f"video has {len(self._video)} frames, frames.csv {len(times)}", path)
        self._timestamps = np.asarray(times)
        self._timestamps.setflags(write=False)
        self._images, self._focus, self._foms, self._pitches = images, focus, foms, pitches

    @property
    def timestamps_s(self) -> np.ndarray:
        return self._timestamps

    def _read(self, index: int, grey: bool) -> np.ndarray:
        if self._video is not None:
            return self._video._read(index, grey)
        return read_image_file(self.path / self._images[index], grey, self.path / "frames.csv", index + 2)

    def focus(self, index: int) -> FocusReading | None:
        return self._focus[self._check_index(index)]

    def focus_fom(self, index: int) -> float | None:
        return self._foms[self._check_index(index)]

    def pitch_deg(self, index: int) -> float | None:
        return self._pitches[self._check_index(index)]

    @property
    def groundtruth(self) -> Trajectory | None:
        return self._groundtruth

    def depth_m(self, index: int) -> np.ndarray | None:
        path = self.path / "depth" / f"{self._check_index(index):06d}.png"
        if not path.exists():
            return None
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16 or raw.shape != (self.camera.height_px, self.camera.width_px):
            raise DataFormatError("depth must be a 16-bit single-channel PNG at the camera's size", path)
        return raw.astype(np.float64) / self.depth_scale

    @property
    def has_depth(self) -> bool:
        depth = self.path / "depth"
        return depth.is_dir() and any(depth.glob("*.png"))

    @property
    def lens(self) -> LensInfo | None:
        return self._lens

    @property
    def focus_setup(self) -> FocusSetup:
        return self._focus_setup


def read_session(path: str | Path) -> SessionSequence:
    return SessionSequence(path)
