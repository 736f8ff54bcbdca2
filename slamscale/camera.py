"""Pinhole camera intrinsics with OpenCV radial-tangential distortion (k1, k2, p1, p2, k3).

Pixel convention: OpenCV's, the centre of the top-left pixel is (0, 0), x to the right, y down. Camera frame: x
right, y down, z forward (optical axis); depth is the z coordinate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slamscale.validate import finite_array, finite_float, positive_float, positive_int
from slamscale.errors import InvalidInputError


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics of a pinhole camera; ``distortion`` is OpenCV's (k1, k2, p1, p2, k3) or empty for none."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        try:
            width, height = positive_int("width_px", self.width_px), positive_int("height_px", self.height_px)
        except InvalidInputError:
            raise InvalidInputError(f"image size must be positive integers, got {self.width_px!r}x{self.height_px!r}") \
                from None
        object.__setattr__(self, "width_px", width)
        object.__setattr__(self, "height_px", height)
        for name in ("fx_px", "fy_px"):
            object.__setattr__(self, name, positive_float(name, getattr(self, name)))
        for name in ("cx_px", "cy_px"):
            object.__setattr__(self, name, finite_float(name, getattr(self, name)))
        try:
            coefficients = tuple(self.distortion)
        except TypeError:
            raise InvalidInputError(f"distortion must be a list of numbers, got {self.distortion!r}") from None
        object.__setattr__(self, "distortion", tuple(finite_float("distortion", d) for d in coefficients))
        if len(self.distortion) not in (0, 4, 5, 8):
            raise InvalidInputError(f"distortion must have 0, 4, 5 or 8 coefficients, got {len(self.distortion)}")

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the standard name
        """3x3 calibration matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        return np.asarray(self.distortion if self.distortion else np.zeros(5), dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        return any(abs(d) > 0 for d in self.distortion)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) as OpenCV wants it."""
        return (int(self.width_px), int(self.height_px))

    def without_distortion(self) -> "PinholeCamera":
        return PinholeCamera(self.width_px, self.height_px, self.fx_px, self.fy_px, self.cx_px, self.cy_px, ())

    def scaled(self, factor: float) -> "PinholeCamera":
        """The same camera at an image resolution scaled by ``factor`` (e.g. 0.5 for a half-size image)."""
        s = positive_float("factor", factor)
        return PinholeCamera(
            int(round(self.width_px * s)), int(round(self.height_px * s)), self.fx_px * s, self.fy_px * s,
            (self.cx_px + 0.5) * s - 0.5, (self.cy_px + 0.5) * s - 0.5, self.distortion,
        )

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """points_cam: (N, 3) in the camera frame, z > 0 -> (N, 2) undistorted pixel coordinates."""
        p = finite_array("points_cam", points_cam, (None, 3))
        if np.any(p[:, 2] <= 0):
            raise InvalidInputError("points_cam must all be in front of the camera (z > 0)")
        return np.column_stack([self.fx_px * p[:, 0] / p[:, 2] + self.cx_px, self.fy_px * p[:, 1] / p[:, 2] + self.cy_px])

    def unproject(self, points_px: np.ndarray, depth: np.ndarray | float = 1.0) -> np.ndarray:
        """points_px: (N, 2) undistorted pixels, depth: scalar or (N,) z -> (N, 3) camera-frame points."""
        px = finite_array("points_px", points_px, (None, 2))
        z = np.broadcast_to(np.asarray(depth, dtype=np.float64), (px.shape[0],))
        x = (px[:, 0] - self.cx_px) / self.fx_px
        y = (px[:, 1] - self.cy_px) / self.fy_px
        return np.column_stack([x * z, y * z, z])

    def contains(self, points_px: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Boolean (N,) mask of pixels inside the image (with an optional margin)."""
        px = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        return (
            (px[:, 0] >= -0.5 + margin_px) & (px[:, 0] <= self.width_px - 0.5 - margin_px)
            & (px[:, 1] >= -0.5 + margin_px) & (px[:, 1] <= self.height_px - 0.5 - margin_px)
        )
