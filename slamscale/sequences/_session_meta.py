"""Optional parts of a session folder: the AF window, the lens-position calibration, and the focus ground truth.

``session.json`` may carry ``"af_roi": [x, y, w, h]`` (frame pixels, the window the ``focus_fom`` column is measured
in), ``"focus_calibration"`` (a :class:`slamscale.calibration.LensPositionModel` as its ``to_dict()``) and, with
it, ``"focus_calibration_sigma"`` (the model's lens-position standard deviation in use, in the focus unit, >= 0)
and ``"actuator_compensation"`` (:class:`slamscale.actuator_compensation.ActuatorCompensation` as its ``to_dict()``:
the unit's measured hysteresis and gravity sensitivity; the model then reads compensated positions).
``focus_truth.json`` (simulated sessions) holds the true focus: for every AF lock its first LOCKED frame, the
commanded lens position, the distance the lens truly focuses at and the true median scene distance in the AF window;
and per frame the true in-focus distance (null = at or beyond infinity) and the true median scene distance in the
AF window (null = no surface).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from slamscale.actuator_compensation import ActuatorCompensation
from slamscale.calibration import LensPositionModel
from slamscale.camera import PinholeCamera
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.focus import Roi

__all__ = ["FOCUS_TRUTH_FILE", "FocusTruth", "check_focus_calibration_sigma", "parse_actuator_compensation",
           "parse_af_roi", "parse_focus_calibration",
           "parse_focus_calibration_sigma", "read_focus_truth"]

FOCUS_TRUTH_FILE = "focus_truth.json"
_LOCK_KEYS = ("frame", "lens_position", "true_focus_distance_mm", "centre_distance_mm")


@dataclass(frozen=True)
class FocusTruth:
    """Ground truth of a session's focus. Distances in mm (math.inf = at or beyond infinity).

    lock_frames: (L,) first frame reported LOCKED after each successful hunt; lock_positions: (L,) commanded lens
    positions (session focus unit); lock_true_focus_distance_mm: (L,) distance the lens truly focuses at (exact
    thin lens of the true sensor distance); lock_centre_distance_mm: (L,) true median scene distance in the AF window
    on the last frame of the hunt; frame_true_focus_distance_mm, frame_centre_distance_mm: (N,) the same per frame,
    or () when not recorded.
    """

    lock_frames: tuple[int, ...]
    lock_positions: tuple[float, ...]
    lock_true_focus_distance_mm: tuple[float, ...]
    lock_centre_distance_mm: tuple[float, ...]
    frame_true_focus_distance_mm: tuple[float, ...] = ()
    frame_centre_distance_mm: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        n = len(self.lock_frames)
        if not (len(self.lock_positions) == len(self.lock_true_focus_distance_mm) == len(self.lock_centre_distance_mm)
                == n):
            raise InvalidInputError("FocusTruth lock_* tuples must all have one entry per lock")
        object.__setattr__(self, "lock_frames", tuple(int(f) for f in self.lock_frames))
        for name in ("lock_positions", "lock_true_focus_distance_mm", "lock_centre_distance_mm",
                     "frame_true_focus_distance_mm", "frame_centre_distance_mm"):
            values = tuple(float(v) for v in getattr(self, name))
            is_position = name == "lock_positions"
            if any(not math.isfinite(v) if is_position else (math.isnan(v) or v < 0) for v in values):
                what = "finite" if is_position else "distances >= 0 (inf allowed)"
                raise InvalidInputError(f"FocusTruth.{name} must be {what}, got {values}")
            object.__setattr__(self, name, values)

    def check_frames(self, n_frames: int) -> None:
        """Raise InvalidInputError unless the lock frames and the per-frame list fit a session of ``n_frames``."""
        if any(not 0 <= f < n_frames + 1 for f in self.lock_frames):  # a lock may end on the session's last frame
            raise InvalidInputError(f"FocusTruth lock_frames {self.lock_frames} outside the {n_frames} frames")
        for name in ("frame_true_focus_distance_mm", "frame_centre_distance_mm"):
            values = getattr(self, name)
            if values and len(values) != n_frames:
                raise InvalidInputError(f"FocusTruth.{name} has {len(values)} entries for {n_frames} frames")

    def to_mapping(self) -> dict[str, Any]:
        def mm(v: float) -> float | None:
            return v if math.isfinite(v) else None

        locks = [{"frame": f, "lens_position": p, "true_focus_distance_mm": mm(u), "centre_distance_mm": mm(c)}
                 for f, p, u, c in zip(self.lock_frames, self.lock_positions, self.lock_true_focus_distance_mm,
                                       self.lock_centre_distance_mm)]
        return {"locks": locks, "frame_true_focus_distance_mm": [mm(v) for v in self.frame_true_focus_distance_mm],
                "frame_centre_distance_mm": [mm(v) for v in self.frame_centre_distance_mm]}

    @classmethod
    def from_mapping(cls, data: Any, path: Path | None = None) -> FocusTruth:
        def mm(v: Any) -> float:
            if v is None:
                return math.inf
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise DataFormatError(f"focus truth distance must be a number or null, got {v!r}", path)
            return float(v)

        keys = {"locks", "frame_true_focus_distance_mm", "frame_centre_distance_mm"}
        if not isinstance(data, dict) or set(data) != keys:
            raise DataFormatError(f"focus truth must have exactly the keys {sorted(keys)}", path)
        locks, frames, centres = data["locks"], data["frame_true_focus_distance_mm"], data["frame_centre_distance_mm"]
        if not all(isinstance(v, list) for v in (locks, frames, centres)):
            raise DataFormatError(f"focus truth {sorted(keys)} must be lists", path)
        for lock in locks:
            if not isinstance(lock, dict) or set(lock) != set(_LOCK_KEYS):
                raise DataFormatError(f"every focus truth lock must have exactly the keys {sorted(_LOCK_KEYS)}", path)
            if isinstance(lock["frame"], bool) or not isinstance(lock["frame"], int) or \
                    isinstance(lock["lens_position"], bool) or not isinstance(lock["lens_position"], (int, float)):
                raise DataFormatError(f"focus truth lock frame / lens_position must be numbers: {lock}", path)
        try:
            return cls(tuple(lk["frame"] for lk in locks), tuple(lk["lens_position"] for lk in locks),
                       tuple(mm(lk["true_focus_distance_mm"]) for lk in locks),
                       tuple(mm(lk["centre_distance_mm"]) for lk in locks), tuple(mm(v) for v in frames),
                       tuple(mm(v) for v in centres))
        except InvalidInputError as exc:
            raise DataFormatError(str(exc), path) from None


def read_focus_truth(path: Path, n_frames: int) -> FocusTruth | None:
    """The focus truth of a session (None when the file is absent); DataFormatError naming the file otherwise."""
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataFormatError(f"cannot parse {path.name}: {exc}", path) from None
    truth = FocusTruth.from_mapping(data, path)
    try:
        truth.check_frames(n_frames)
    except InvalidInputError as exc:
        raise DataFormatError(str(exc), path) from None
    return truth


def parse_af_roi(data: Any, camera: PinholeCamera, path: Path) -> Roi | None:
    """session.json ``af_roi`` [x, y, w, h] (integers, inside the image) -> Roi, or None when absent."""
    if data is None:
        return None
    if not isinstance(data, list) or len(data) != 4 or any(isinstance(v, bool) or not isinstance(v, int)
                                                           for v in data):
        raise DataFormatError(f"af_roi must be [x, y, width, height] in integer frame pixels, got {data!r}", path)
    try:
        roi = Roi(*data)
        roi.validate((camera.height_px, camera.width_px))
    except InvalidInputError as exc:
        raise DataFormatError(f"af_roi: {exc}", path) from None
    return roi


def parse_focus_calibration(data: Any, path: Path) -> LensPositionModel | None:
    """session.json ``focus_calibration`` (a model's to_dict()) -> the model, or None when absent."""
    if data is None:
        return None
    try:
        return LensPositionModel.from_dict(data)
    except (DataFormatError, InvalidInputError) as exc:
        raise DataFormatError(f"focus_calibration: {exc}", path) from None


def check_focus_calibration_sigma(sigma: Any, model: LensPositionModel | None) -> float | None:
    """A focus_calibration_sigma to write: None, or a finite number >= 0 beside a calibration model."""
    if sigma is None:
        return None
    if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not math.isfinite(sigma) or sigma < 0:
        raise InvalidInputError(f"focus_calibration_sigma must be a finite number >= 0 (lens-position units), got "
                                f"{sigma!r}")
    if model is None:
        raise InvalidInputError("focus_calibration_sigma needs a focus_calibration: pass the model it belongs to")
    return float(sigma)


def parse_focus_calibration_sigma(data: Any, model: LensPositionModel | None, path: Path) -> float | None:
    """session.json ``focus_calibration_sigma`` -> float (None when absent); DataFormatError when malformed."""
    try:
        return check_focus_calibration_sigma(data, model)
    except InvalidInputError as exc:
        raise DataFormatError(str(exc), path) from None


def parse_actuator_compensation(data: Any, model: LensPositionModel | None, path: Path) -> ActuatorCompensation | None:
    """session.json ``actuator_compensation`` -> ActuatorCompensation (None when absent); it needs a
    focus_calibration; DataFormatError when malformed."""
    if data is None:
        return None
    if model is None:
        raise DataFormatError("actuator_compensation needs a focus_calibration (the model it belongs to)", path)
    return ActuatorCompensation.from_dict(data, path)
