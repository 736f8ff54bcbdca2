"""One simulated measurement on one phone: random pre-focus, AF lock (the paper's reading), then our focus sweep.

A phone is a :class:`slamscale.sim.Actuator` of one unit of the N900 actuator (its own spread, hysteresis, gravity
sag, settling jitter); the scene is the A3 poster perpendicular to the optical axis at distance u, rendered at full
sensor resolution in a centre ROI with breathing, defocus and sensor noise. Positions are N900 driver ticks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from slamscale.dff_experiment.config import DffExperimentConfig, SweepDesign
from slamscale.focus import focus_measure
from slamscale.sim.actuator import Actuator
from slamscale.sim.autofocus import HillClimbConfig, hill_climb_autofocus, laplacian_variance
from slamscale.sim.cameras import CameraModule
from slamscale.sim.defocus import default_roi, render_planar_target
from slamscale.sim.textures import PosterTexture
from slamscale.sweep import FocusCurve, PeakFitConfig, find_peak

__all__ = ["Measurement", "PhoneRig", "measure_once"]


@dataclass(frozen=True)
class Measurement:
    """One measurement. ``af_position``/``sweep_position`` are NaN when that reading was not taken or failed.

    ``truth_up_position``: the commanded position that focuses u exactly when approached from below at this pitch
    (diagnostic only: no method sees it).
    """

    phone: int
    distance_mm: float
    repetition: int
    pitch_deg: float
    af_position: float
    af_ok: bool
    af_frames: int
    sweep_position: float
    sweep_sigma: float
    sweep_status: str
    sweep_frames: int
    truth_up_position: float


@dataclass
class PhoneRig:
    """A phone in use: its module, actuator state and the rendering setup (mutable: the lens moves)."""

    index: int
    module: CameraModule
    actuator: Actuator
    texture: PosterTexture
    roi: tuple[int, int, int, int]
    af_config: HillClimbConfig


def make_af_config(module: CameraModule, config: DffExperimentConfig) -> HillClimbConfig:
    a = config.af
    return HillClimbConfig.from_dioptres(module.actuator, a.coarse_dioptres, a.fine_dioptres, start=a.start,
                                         final_pick=a.final_pick,
                                         position_quantum=1.0 if config.imperfections.quantisation else 0.0)


def make_roi(module: CameraModule, config: DffExperimentConfig) -> tuple[int, int, int, int]:
    w, h = config.roi_size_px
    return default_roi(module, int(w), int(h))


def _sweep(rig: PhoneRig, render: Callable[[], np.ndarray], center: float, design: SweepDesign,
           quantised: bool) -> tuple[FocusCurve, int]:
    """One upward sweep around ``center``: pre-position below, then step up; returns the curve and frame count."""
    lo, hi = rig.module.actuator.af_range
    start = center - design.half_width_ticks
    if quantised:
        start = math.floor(start + 0.5)
    positions = start + design.step_ticks * np.arange(design.n_samples)
    positions = positions[(positions >= lo) & (positions <= hi)]
    rig.actuator.move_to(max(float(positions[0]) - design.approach_ticks, rig.module.actuator.position_min))
    values = np.empty(len(positions))
    for i, p in enumerate(positions):
        rig.actuator.move_to(float(p))
        values[i] = focus_measure(render(), None, design.focus_measure)
    return FocusCurve.from_samples(positions, values), len(positions)


def measure_once(rig: PhoneRig, distance_mm: float, repetition: int, config: DffExperimentConfig,
                 rng: np.random.Generator, *, af: bool = True, sweep: bool = True) -> Measurement:
    """Pre-focus at a random lens position, draw pitch and aim, then take the AF lock and/or our sweep.

    Without ``af`` the sweep centres on the module's nominal position for ``distance_mm`` would be cheating, so the
    sweep always starts from an AF lock (taken but, with ``af=False``, not reported).
    """
    module, act = rig.module, rig.actuator
    spec = module.actuator
    lo, hi = spec.af_range
    pitch = float(rng.uniform(-config.pitch_range_deg, config.pitch_range_deg))
    act.set_pitch_deg(pitch)
    ax, ay = config.aim_range_mm
    aim = (rig.texture.width_mm / 2 + float(rng.uniform(-ax, ax)), rig.texture.height_mm / 2 + float(rng.uniform(-ay, ay)))
    act.move_to(float(rng.uniform(lo, hi)))  # the paper: refocused at a random distance before each measurement

    def render() -> np.ndarray:
        return render_planar_target(module, rig.texture, distance_mm, act.image_distance_mm(), rig.roi, rng,
                                    config.noise, axis_point_mm=aim)

    def measure_at(position: float) -> float:
        act.move_to(position)
        return laplacian_variance(render())

    out = hill_climb_autofocus(measure_at, spec.af_range, rig.af_config, start_position=act.commanded_position)
    af_pos = float(out.locked_position) if out.success else math.nan
    sweep_pos, sweep_sigma, status, n_sweep = math.nan, math.nan, "not_taken", 0
    if sweep:
        design = config.sweep
        center = float(out.locked_position)
        curve, n = _sweep(rig, render, center, design, config.imperfections.quantisation)
        n_sweep += n
        i_max = int(np.argmax(curve.focus_values))
        if i_max < design.edge_margin_samples or i_max > len(curve) - 1 - design.edge_margin_samples:
            curve, n = _sweep(rig, render, float(curve.lens_positions[i_max]), design,
                              config.imperfections.quantisation)
            n_sweep += n
        peak = find_peak(curve, PeakFitConfig(window_half_width=design.peak_window_half_width,
                                              model=design.peak_model))
        status = peak.status.value
        if peak.ok:
            sweep_pos, sweep_sigma = float(peak.peak_position), float(peak.peak_sigma)
    imp = rig.actuator.unit.imperfections
    truth = (rig.actuator.unit.static_position_for_distance_mm(distance_mm, module.focal_length_mm)
             + imp.hysteresis_units + imp.gravity_offset_units * math.sin(math.radians(pitch)))
    return Measurement(rig.index, float(distance_mm), int(repetition), pitch, af_pos if af else math.nan,
                       bool(out.success) if af else False, int(out.n_frames), sweep_pos, sweep_sigma, status,
                       n_sweep, float(truth))
