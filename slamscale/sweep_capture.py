"""Record a focus sweep with a UVC webcam through OpenCV (V4L2 on Linux) and write it as a sweep folder
(:mod:`slamscale.sweep_io`: frames + ``sweep.csv`` with ``image,lens_position,timestamp_s``).

The sweep switches autofocus off (``CAP_PROP_AUTOFOCUS`` 0; refused -> error), asks for manual exposure
(``CAP_PROP_AUTO_EXPOSURE``; refused -> a warning, since a changing exposure changes every focus measure that is not
contrast-normalised), then for each focus value from ``focus_min`` to ``focus_max`` in ``step`` sets
``CAP_PROP_FOCUS`` (refused -> error: the camera has no manual focus), keeps reading frames for ``settle_s`` (the
lens moves and the driver's buffered frames drain) and keeps the last one; the lens position recorded is the value
the driver reports back (``get(CAP_PROP_FOCUS)``), which may differ from the one asked for (clamped or rounded).
OpenCV does not report a focus control's range: give the one ``v4l2-ctl --list-ctrls`` shows (``focus_absolute
min=0 max=255 step=5`` on many Logitech cameras, the default here). Larger values focus nearer on UVC cameras.

The capture object is injected (anything with ``isOpened``, ``set``, ``get``, ``read``, ``release``), so the sweep
runs against :class:`slamscale.sim.fake_uvc.FakeUvcCamera` in tests; ``clock`` (seconds) defaults to
``time.monotonic``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from slamscale.errors import InvalidInputError, SlamScaleError
from slamscale.io_utils import staged_folder
from slamscale.sweep_io import write_sweep_dir

__all__ = ["SweepCaptureConfig", "SweepCaptureResult", "capture_sweep", "open_v4l2_camera"]

log = logging.getLogger(__name__)

_MANUAL_EXPOSURE_V4L2 = 1  # V4L2_EXPOSURE_MANUAL through OpenCV's V4L2 backend


@dataclass(frozen=True)
class SweepCaptureConfig:
    """focus_min / focus_max / step: the focus values swept (inclusive, driver units); settle_s: how long frames are
    read after each focus step before the last one is kept (the shared webcam sweep used 0.5 s)."""

    focus_min: int = 0
    focus_max: int = 255
    step: int = 5
    settle_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("focus_min", "focus_max", "step"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise InvalidInputError(f"{name} must be an integer (driver units), got {value!r}")
        if self.step <= 0 or self.focus_max <= self.focus_min:
            raise InvalidInputError(f"need step > 0 and focus_max > focus_min, got {self.focus_min}..{self.focus_max}"
                                    f" step {self.step}")
        if len(self.positions) < 3:
            raise InvalidInputError("a sweep needs at least 3 focus values; widen the range or lower the step")
        if not (isinstance(self.settle_s, (int, float)) and math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise InvalidInputError(f"settle_s must be a finite number >= 0, got {self.settle_s!r}")

    @property
    def positions(self) -> list[int]:
        return list(range(self.focus_min, self.focus_max + 1, self.step))


@dataclass(frozen=True)
class SweepCaptureResult:
    """out_dir: the sweep folder written; lens_positions (N,) as the driver reported them; requested (N,) the values
    asked for; frames_read: frames read in all (the kept ones and those discarded while settling)."""

    out_dir: Path
    lens_positions: np.ndarray
    requested: np.ndarray
    frames_read: int


def open_v4l2_camera(device: int) -> Any:
    """``cv2.VideoCapture(device, cv2.CAP_V4L2)``, or SlamScaleError when it does not open."""
    capture = cv2.VideoCapture(int(device), cv2.CAP_V4L2)
    if not capture.isOpened():
        raise SlamScaleError(f"cannot open V4L2 camera {device} (/dev/video{device}): missing, busy or not a camera")
    return capture


def capture_sweep(capture: Any, out_dir: str | Path, config: SweepCaptureConfig = SweepCaptureConfig(), *,
                  clock: Callable[[], float] = time.monotonic,
                  progress: Callable[[int, int], None] | None = None) -> SweepCaptureResult:
    """Sweep the focus of ``capture`` (see the module docstring) and write the sweep folder ``out_dir`` (a new
    folder, written whole or not at all). The capture is left open (the caller releases it)."""
    if not capture.isOpened():
        raise SlamScaleError("the camera is not open")
    if not capture.set(cv2.CAP_PROP_AUTOFOCUS, 0):
        raise SlamScaleError("the camera refused to switch autofocus off (CAP_PROP_AUTOFOCUS): no manual focus sweep")
    if not capture.set(cv2.CAP_PROP_AUTO_EXPOSURE, _MANUAL_EXPOSURE_V4L2):
        log.warning("the camera refused manual exposure: brightness may change during the sweep (use a "
                    "contrast-normalised focus measure such as normalized_variance)")
    positions = config.positions
    frames, reported, times = [], [], []
    n_read = 0
    t_start = clock()
    for k, position in enumerate(positions):
        if not capture.set(cv2.CAP_PROP_FOCUS, position):
            raise SlamScaleError(f"the camera refused CAP_PROP_FOCUS = {position}: it has no manual focus control "
                                 "(or the value is outside its range)")
        t0, frame = clock(), None
        while frame is None or clock() - t0 < config.settle_s:
            ok, image = capture.read()
            n_read += 1
            if not ok or image is None:
                raise SlamScaleError(f"the camera stopped delivering frames at focus {position}")
            frame = image
        value = float(capture.get(cv2.CAP_PROP_FOCUS))
        if not math.isfinite(value):
            raise SlamScaleError(f"the camera reports focus {value!r} after setting {position}")
        if value != position:
            log.info("focus %d asked for, %g reported: the reported value is recorded", position, value)
        frames.append(frame)
        reported.append(value)
        times.append(clock() - t_start)
        if progress is not None:
            progress(k + 1, len(positions))
    with staged_folder(out_dir) as tmp:
        write_sweep_dir(tmp, frames, reported, times)
    return SweepCaptureResult(Path(out_dir), np.asarray(reported), np.asarray(positions, dtype=np.float64), n_read)
