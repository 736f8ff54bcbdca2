"""A fake UVC webcam with a manual-focus lens, rendered by the simulator: a stand-in for ``cv2.VideoCapture`` on a
V4L2 device, for testing :func:`slamscale.sweep_capture.capture_sweep` without a camera.

It answers the calls the sweep makes, as a UVC camera behind OpenCV's V4L2 backend does: ``set`` / ``get`` of
``CAP_PROP_AUTOFOCUS``, ``CAP_PROP_FOCUS`` (refused while autofocus is on; clamped to the focus range and rounded to
an integer, like V4L2 ``focus_absolute``), ``CAP_PROP_AUTO_EXPOSURE``, ``CAP_PROP_FRAME_WIDTH/HEIGHT``, and
``read()``. The focus value maps linearly onto the simulated module's actuator range (larger = nearer, the UVC
convention); the lens reaches a new focus ``lens_settle_s`` after the command, so frames read before then still show
the old focus. Each ``read`` advances the camera's own clock (``clock()``) by one frame interval, so a sweep driven by
that clock runs instantly. Frames: a poster (:mod:`slamscale.sim.textures`) at ``distance_mm``, through the exact
thin lens with breathing, defocus and sensor noise (:func:`slamscale.sim.defocus.render_planar_target`), as BGR.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from slamscale.validate import positive_float
from slamscale.errors import InvalidInputError
from slamscale.sim.actuator import Actuator, ActuatorImperfections, ActuatorUnit
from slamscale.sim.defocus import default_roi, render_planar_target
from slamscale.sim.cameras import resolve_module
from slamscale.sim.textures import poster_texture

__all__ = ["FakeUvcCamera"]


class FakeUvcCamera:
    """A simulated manual-focus webcam looking at a poster ``distance_mm`` away (see the module docstring)."""

    def __init__(self, distance_mm: float, *, module: str = "n900", focus_range: tuple[int, int] = (0, 255),
                 size_px: tuple[int, int] = (320, 240), fps: float = 30.0, lens_settle_s: float = 0.2,
                 seed: int = 0) -> None:
        self.module = resolve_module(module)
        self.distance_mm = positive_float("distance_mm", distance_mm)
        lo, hi = (int(v) for v in focus_range)
        if not lo < hi:
            raise InvalidInputError(f"focus_range must be (min, max) with min < max, got {focus_range!r}")
        self.focus_range = (lo, hi)
        self.width_px, self.height_px = (int(v) for v in size_px)
        self.frame_interval_s = 1.0 / positive_float("fps", fps)
        self.lens_settle_s = float(lens_settle_s)
        self._rng = np.random.default_rng(seed)
        self._texture = poster_texture(seed)
        unit = ActuatorUnit(self.module.actuator, imperfections=ActuatorImperfections.ideal())
        self._actuator = Actuator(unit, self._rng, 0.0, focal_length_mm=self.module.focal_length_mm)
        self._roi = default_roi(self.module, self.width_px, self.height_px)
        self._time_s = 0.0
        self._autofocus = True
        self._focus = lo  # commanded
        self._lens_focus = lo  # where the lens is
        self._command_time_s = -math.inf
        self._open = True

    # --- the cv2.VideoCapture surface the sweep uses -----------------------------------------------------------
    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return self._open

    def release(self) -> None:
        self._open = False

    def set(self, prop: int, value: float) -> bool:
        if prop == cv2.CAP_PROP_AUTOFOCUS:
            self._autofocus = bool(value)
            return True
        if prop == cv2.CAP_PROP_FOCUS:
            if self._autofocus:
                return False  # V4L2: focus_absolute is inactive while focus_automatic_continuous is on
            lo, hi = self.focus_range
            self._lens_focus = self._lens_position_now()
            self._focus = int(round(min(max(float(value), lo), hi)))
            self._command_time_s = self._time_s
            return True
        return prop == cv2.CAP_PROP_AUTO_EXPOSURE

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_FOCUS:
            return float(self._focus)
        if prop == cv2.CAP_PROP_AUTOFOCUS:
            return float(self._autofocus)
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return float(self.width_px)
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return float(self.height_px)
        return 0.0

    def read(self) -> tuple[bool, np.ndarray | None]:
        if not self._open:
            return False, None
        self._time_s += self.frame_interval_s
        v_mm = self._actuator.move_to(self._actuator_position(self._lens_position_now()))
        grey = render_planar_target(self.module, self._texture, self.distance_mm, v_mm, self._roi, self._rng)
        return True, cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)

    # --- the simulator's side -----------------------------------------------------------------------------------
    def clock(self) -> float:
        """The camera's time in seconds (advanced by ``read``)."""
        return self._time_s

    def _lens_position_now(self) -> int:
        settled = self._time_s - self._command_time_s >= self.lens_settle_s
        return self._focus if settled else self._lens_focus

    def _actuator_span(self) -> tuple[float, float]:
        """(far, near) actuator positions the focus range maps onto: infinity to the AF range's near end."""
        spec = self.module.actuator
        return spec.position_at_infinity, spec.position_at_zero_dioptres + spec.dioptres_max / spec.gain_dioptres_per_unit

    def _actuator_position(self, focus: float) -> float:
        lo, hi = self.focus_range
        p_far, p_near = self._actuator_span()
        return p_far + (float(focus) - lo) / (hi - lo) * (p_near - p_far)

    def true_focus_value(self) -> float:
        """The (continuous) focus value that focuses exactly at ``distance_mm``: the sweep's true peak."""
        p = self._actuator.unit.static_position_for_distance_mm(self.distance_mm, self.module.focal_length_mm)
        lo, hi = self.focus_range
        p_far, p_near = self._actuator_span()
        return lo + (p - p_far) / (p_near - p_far) * (hi - lo)
