"""Lens-position models: autofocus lens position (motor count / driver code / dioptre reading) <-> object distance.

Paper mode 1 (two-point thin lens), mode 2 (fitted hyperbola m = a/u + b), mode 2 with one-step user calibration,
linear-in-dioptres (Android Camera2, libcamera, FCam N900) and the exact thin lens with a fitted actuator; fitting
(robust least squares in position space), JSON save/load and sample CSVs. See ``models`` for the conventions.
"""

from slamscale.calibration._base import LensPositionModel, range_tolerance
from slamscale.calibration.fitting import CalibrationFit, fit_calibration, per_unit_reference_positions
from slamscale.calibration.models import (
    MODEL_CLASSES,
    MODEL_NAMES,
    HyperbolicModel,
    HyperbolicOneStepModel,
    LinearDioptreModel,
    ThinLensActuatorModel,
    TwoPointThinLens,
)
from slamscale.calibration.storage import (
    load_calibration,
    read_samples_csv,
    read_unit_samples_csv,
    save_calibration,
)

__all__ = [
    "MODEL_CLASSES",
    "MODEL_NAMES",
    "CalibrationFit",
    "HyperbolicModel",
    "HyperbolicOneStepModel",
    "LensPositionModel",
    "LinearDioptreModel",
    "ThinLensActuatorModel",
    "TwoPointThinLens",
    "fit_calibration",
    "load_calibration",
    "per_unit_reference_positions",
    "range_tolerance",
    "read_samples_csv",
    "read_unit_samples_csv",
    "save_calibration",
]
