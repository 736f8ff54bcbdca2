"""One exception hierarchy for caller errors and corrupt input.

Expected failures (a flat focus curve, pure rotation, too few points) are *not* exceptions: they come back as a
status enum with a reason inside a result dataclass.
"""

from __future__ import annotations


class SlamScaleError(Exception):
    """Root of every error slamscale raises on purpose."""


class InvalidInputError(SlamScaleError, ValueError):
    """A value given by the caller is out of range, of the wrong shape, or not finite."""


class CalibrationError(SlamScaleError, ValueError):
    """A lens-position calibration cannot be fitted or used (non-monotonic samples, out of range)."""


class OutOfRangeError(CalibrationError):
    """A lens position or distance lies outside the range a calibration is valid for."""


class DataFormatError(SlamScaleError, ValueError):
    """A file is malformed. The message names the file and, where known, the line."""

    def __init__(self, message: str, path: object | None = None, line: int | None = None) -> None:
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        super().__init__(where + message)
        self.path = path
        self.line = line


class CorruptFrameError(DataFormatError):
    """One frame of a recording cannot be read or has the wrong size (``frame_index``); the other frames may be fine,
    so a long run can skip it and say so."""

    def __init__(self, message: str, frame_index: int) -> None:
        super().__init__(message)
        self.frame_index = frame_index


class OutputError(SlamScaleError):
    """An output cannot be written without destroying something (an existing path that is not a slamscale output of
    the same kind, an output that is, contains or lies inside an input), or cannot be written at all."""
