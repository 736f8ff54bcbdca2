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
from slamscale.errors import InvalidInputError
from slamscale.focus import Roi, focus_measure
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
    sweep_by_measure: dict | None = None  # measure -> (position, sigma, status, contrast) when several were computed


@dataclass
class PhoneRig:
    """A phone in use: its module, actuator state and the rendering setup (mutable: the lens moves)."""

    index: int
    module: CameraModule
    actuator: Actuator
    texture: PosterTexture
    roi: Roi  # the rendered window at full sensor resolution
    af_config: HillClimbConfig


def make_af_config(module: CameraModule, config: DffExperimentConfig) -> HillClimbConfig:
    a = config.af
    return HillClimbConfig.from_dioptres(module.actuator, a.coarse_dioptres, a.fine_dioptres, start=a.start,
                                         final_pick=a.final_pick,
                                         position_quantum=1.0 if config.imperfections.quantisation else 0.0)


def make_roi(module: CameraModule, config: DffExperimentConfig) -> Roi:
    w, h = config.roi_size_px
    return default_roi(module, int(w), int(h))


def _sweep(rig: PhoneRig, render: Callable[[], np.ndarray], center: float, design: SweepDesign,
           quantised: bool, measures: tuple[str, ...]) -> tuple[dict[str, FocusCurve], int]:
    """One upward sweep around ``center``: pre-position below, then step up; returns a curve per focus measure
    (all on the same frames) and the frame count."""
    lo, hi = rig.module.actuator.af_range
    start = center - design.half_width_ticks
    if quantised:
        start = math.floor(start + 0.5)
    positions = start + design.step_ticks * np.arange(design.n_samples)
    positions = positions[(positions >= lo) & (positions <= hi)]
    rig.actuator.move_to(max(float(positions[0]) - design.approach_ticks, rig.module.actuator.position_min))
    values = np.empty((len(measures), len(positions)))
    for i, p in enumerate(positions):
        rig.actuator.move_to(float(p))
        img = render()
        for k, name in enumerate(measures):
            values[k, i] = focus_measure(img, None, name)
    return {name: FocusCurve.from_samples(positions, values[k]) for k, name in enumerate(measures)}, len(positions)


def prefocused_probe(rig: PhoneRig, distance_mm: float, pitch_deg: float, aim_range_mm, noise, rng):
    """Hold the phone at ``pitch_deg``, aim at a random point of the poster (within +-``aim_range_mm`` of its centre)
    and refocus at a random lens position, as the paper's protocol does before each measurement. Returns
    ``(render, measure_at)``: the current frame, and the focus value after moving the lens to a position."""
    act = rig.actuator
    lo, hi = rig.module.actuator.af_range
    act.set_pitch_deg(pitch_deg)
    ax, ay = aim_range_mm
    aim = (rig.texture.width_mm / 2 + float(rng.uniform(-ax, ax)), rig.texture.height_mm / 2 + float(rng.uniform(-ay, ay)))
    act.move_to(float(rng.uniform(lo, hi)))  # refocused at a random distance before each measurement

    def render() -> np.ndarray:
        return render_planar_target(rig.module, rig.texture, distance_mm, act.image_distance_mm(), rig.roi, rng,
                                    noise, axis_point_mm=aim)

    def measure_at(position: float) -> float:
        act.move_to(position)
        return laplacian_variance(render())

    return render, measure_at


def measure_once(rig: PhoneRig, distance_mm: float, repetition: int, config: DffExperimentConfig,
                 rng: np.random.Generator, *, af: bool = True, sweep: bool = True,
                 measures: tuple[str, ...] = ()) -> Measurement:
    """Pre-focus at a random lens position, draw pitch and aim, then take the AF lock and/or our sweep.

    The sweep always starts from an AF lock (with ``af=False`` taken but not reported). ``measures``: the focus
    measures of the sweep (default: the design's); the first steers the sweep and fills the main fields, all of them
    are in ``sweep_by_measure`` when there are several.
    """
    module, act = rig.module, rig.actuator
    spec = module.actuator
    pitch = float(rng.uniform(-config.pitch_range_deg, config.pitch_range_deg))
    render, measure_at = prefocused_probe(rig, distance_mm, pitch, config.aim_range_mm, config.noise, rng)

    out = hill_climb_autofocus(measure_at, spec.af_range, rig.af_config, start_position=act.commanded_position)
    af_pos = float(out.locked_position) if out.success else math.nan
    sweep_pos, sweep_sigma, status, n_sweep, by_measure = math.nan, math.nan, "not_taken", 0, None
    if sweep:
        design = config.sweep
        measures = measures or (design.focus_measure,)
        if "auto" in measures:
            raise InvalidInputError('focus_measure "auto" is resolved on the calibration sweeps; pass measures=')
        q = config.imperfections.quantisation
        curves, n = _sweep(rig, render, float(out.locked_position), design, q, measures)
        n_sweep += n
        steer = curves[measures[0]]
        i_max = int(np.argmax(steer.focus_values))
        if i_max < design.edge_margin_samples or i_max > len(steer) - 1 - design.edge_margin_samples:
            curves, n = _sweep(rig, render, float(steer.lens_positions[i_max]), design, q, measures)
            n_sweep += n
        fit_cfg = PeakFitConfig(window_half_width=design.peak_window_half_width, model=design.peak_model)
        by_measure = {}
        for name, curve in curves.items():
            peak = find_peak(curve, fit_cfg)
            v = curve.focus_values
            contrast = float(v.max() / np.median(v) - 1.0) if np.median(v) > 0 else math.inf
            by_measure[name] = ((float(peak.peak_position), float(peak.peak_sigma)) if peak.ok
                                else (math.nan, math.nan)) + (peak.status.value, contrast)
        sweep_pos, sweep_sigma, status, _ = by_measure[measures[0]]
        if len(measures) == 1:
            by_measure = None
    imp = rig.actuator.unit.imperfections
    truth = (rig.actuator.unit.static_position_for_distance_mm(distance_mm, module.focal_length_mm)
             + imp.hysteresis_units + imp.gravity_offset_units * math.sin(math.radians(pitch)))
    return Measurement(rig.index, float(distance_mm), int(repetition), pitch, af_pos if af else math.nan,
                       bool(out.success) if af else False, int(out.n_frames), sweep_pos, sweep_sigma, status,
                       n_sweep, float(truth), by_measure)
