"""The reference paper's N900 depth-from-focus study, repeated in simulation, with our sweep method beside it.

``run_dff_experiment(DffExperimentConfig.full())`` (or ``.quick()``) -> :class:`DffExperimentResult` with per-method
relative depth errors (per distance, per range, per phone), sigma honesty, scale-unit errors and the Figure-2 data.
Modules: ``config`` (presets), ``measure`` (one simulated AF lock + sweep), ``methods`` (calibrations and readouts),
``result`` (summaries, table), ``run`` (the sessions).
"""

from slamscale.dff_experiment.config import AfLockDesign, DffExperimentConfig, PAPER_DISTANCES_MM, SweepDesign
from slamscale.dff_experiment.methods import METHOD_LABELS
from slamscale.dff_experiment.result import DffExperimentResult, MethodResult
from slamscale.dff_experiment.run import run_dff_experiment

__all__ = ["AfLockDesign", "DffExperimentConfig", "DffExperimentResult", "METHOD_LABELS", "MethodResult",
           "PAPER_DISTANCES_MM", "SweepDesign", "run_dff_experiment"]
