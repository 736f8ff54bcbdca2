"""Frames of a video file (cv2.VideoCapture) as a Sequence.

Seeking in compressed video is not frame-exact in every backend, so frames are read sequentially: a request for
an earlier frame reopens the file. Timestamps are ``index / fps`` unless given.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from slamscale.validate import finite_array
from slamscale.camera import PinholeCamera
from slamscale.errors import DataFormatError
from slamscale.sequences.base import Sequence

__all__ = ["VideoSequence", "read_video"]


class VideoSequence(Sequence):
    """A video file with a known camera. timestamps_s: (N,) or None (then from the file's frame rate)."""

    def __init__(self, path: str | Path, camera: PinholeCamera, timestamps_s: np.ndarray | None = None,
                 name: str | None = None) -> None:
        super().__init__()
        self.path = Path(path)
        self.camera = camera
        self.name = name or self.path.stem
        capture = self._open()
        fps = capture.get(cv2.CAP_PROP_FPS)
        count = 0
        while capture.grab():
            count += 1
        capture.release()
        if count == 0:
            raise DataFormatError("video has no readable frames", self.path)
        if timestamps_s is None:
            if not fps or not np.isfinite(fps) or fps <= 0:
                raise DataFormatError("video has no frame rate: pass timestamps_s", self.path)
            t = np.arange(count) / float(fps)
        else:
            t = finite_array("timestamps_s", timestamps_s, (None,))
            if t.shape[0] != count:
                raise DataFormatError(f"video has {count} frames but {t.shape[0]} timestamps were given", self.path)
            if np.any(np.diff(t) <= 0):
                raise DataFormatError("timestamps_s must be strictly increasing", self.path)
        self._timestamps = t
        self._capture: cv2.VideoCapture | None = None
        self._next = 0

    def _open(self) -> cv2.VideoCapture:
        capture = cv2.VideoCapture(str(self.path))
        if not capture.isOpened():
            raise DataFormatError("cannot open video (missing file or unsupported codec)", self.path)
        return capture

    @property
    def timestamps_s(self) -> np.ndarray:
        return self._timestamps

    def _read(self, index: int, grey: bool) -> np.ndarray:
        if self._capture is None or index < self._next:
            if self._capture is not None:
                self._capture.release()
            self._capture, self._next = self._open(), 0
        while self._next < index:
            if not self._capture.grab():
                raise DataFormatError(f"video ended before frame {index}", self.path)
            self._next += 1
        ok, frame = self._capture.read()
        if not ok or frame is None:
            raise DataFormatError(f"cannot decode frame {index}", self.path)
        self._next += 1
        if grey and frame.ndim == 3:
            return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        if not grey and frame.ndim == 2:
            return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        return frame

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None


def read_video(path: str | Path, camera: PinholeCamera, timestamps_s: np.ndarray | None = None) -> VideoSequence:
    return VideoSequence(path, camera, timestamps_s)
