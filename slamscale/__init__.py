"""slamscale: metric scale for monocular markerless AR maps from the camera's autofocus (depth from focus)."""

import logging

from slamscale.errors import (
    CalibrationError,
    DataFormatError,
    InvalidInputError,
    OutOfRangeError,
    SlamScaleError,
)

__version__ = "0.1.0"
logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = [
    "CalibrationError",
    "DataFormatError",
    "InvalidInputError",
    "OutOfRangeError",
    "SlamScaleError",
    "__version__",
]
