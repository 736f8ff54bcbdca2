"""Focus-measure operators: pure functions ``measure(image, roi=None) -> float``, higher = sharper.

The operators follow the families of Pertuz, Puig & Garcia 2013, "Analysis of focus measure operators for
shape-from-focus" (Pattern Recognition 46(5)); the abbreviation of each in that paper is given in its docstring.

Conventions shared by every operator:

- ``image``: grey ``(H, W)`` (or ``(H, W, 1)``) or colour ``(H, W, 3)`` in OpenCV's BGR order (converted to grey),
  dtype uint8, uint16 or float. Integer images are scaled to full scale 1.0 (uint8 / 255, uint16 / 65535), so the
  same scene gives the same value whichever the bit depth; float images are taken as given (conventionally [0, 1]).
- ``roi``: the region measured (pixels of the image), or ``None`` for the whole image.
- Every value is a mean over the ROI's pixels (or blocks), so values are comparable across ROI sizes.
- A constant (or all-black) frame gives 0.0, never NaN. The contrast-normalised operators
  (``normalized_variance``, ``dct_band_ratio``, ``wavelet_ratio``) are invariant to a global brightness gain; the
  others scale with the gain squared (``sum_modified_laplacian``: with the gain).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from slamscale.errors import InvalidInputError

__all__ = [
    "DEFAULT_FOCUS_MEASURE",
    "FOCUS_MEASURES",
    "Roi",
    "brenner",
    "check_roi",
    "dct_band_ratio",
    "focus_measure",
    "laplacian_variance",
    "normalized_variance",
    "sum_modified_laplacian",
    "tenengrad",
    "tenengrad_variance",
    "vollath_f4",
    "wavelet_ratio",
]

_MIN_SIDE_PX = 3  # the smallest ROI side a 3x3 derivative filter can measure
_DCT_BLOCK_PX = 8


@dataclass(frozen=True)
class Roi:
    """A rectangular region of interest in pixels: columns ``x .. x+width-1``, rows ``y .. y+height-1``.

    The one ROI type of slamscale: the autofocus window of a reading, of the focused-plane selection and of the
    online DFF, and the window a focus measure crops. One edge convention: a ROI is a set of whole pixels, and a
    continuous image point (u, v) (x right, y down, pixel centres at integer coordinates, as OpenCV projects) lies
    in it when it falls on one of those pixels, ``x - 0.5 <= u < x + width - 0.5`` and likewise for v
    (:meth:`contains`).
    """

    x: int
    y: int
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("x", "y", "width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise InvalidInputError(f"Roi.{name} must be an integer number of pixels, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.x < 0 or self.y < 0:
            raise InvalidInputError(f"Roi origin must be >= 0, got x={self.x}, y={self.y}")
        if self.width <= 0 or self.height <= 0:
            raise InvalidInputError(f"Roi must not be empty, got width={self.width}, height={self.height}")

    @classmethod
    def parse(cls, text: str) -> Roi:
        """``"X,Y,W,H"`` (pixels, integers) -> Roi. Raises InvalidInputError on anything else."""
        parts = [p.strip() for p in str(text).split(",")]
        if len(parts) != 4:
            raise InvalidInputError(f"ROI must be 'X,Y,W,H' (four integers), got {text!r}")
        try:
            x, y, w, h = (int(p) for p in parts)
        except ValueError:
            raise InvalidInputError(f"ROI must be 'X,Y,W,H' with integer pixels, got {text!r}") from None
        return cls(x, y, w, h)

    @classmethod
    def centered(cls, image_shape: tuple[int, ...], fraction: float) -> Roi:
        """The centred ROI covering ``fraction`` (0, 1] of the image's width and of its height.

        ``image_shape``: ``(H, W)`` or ``(H, W, C)``, as ``image.shape``.
        """
        if len(image_shape) < 2:
            raise InvalidInputError(f"image_shape must be (H, W[, C]), got {image_shape!r}")
        height, width = int(image_shape[0]), int(image_shape[1])
        if height <= 0 or width <= 0:
            raise InvalidInputError(f"image_shape must be non-empty, got {image_shape!r}")
        try:
            frac = float(fraction)
        except (TypeError, ValueError):
            raise InvalidInputError(f"fraction must be a number in (0, 1], got {fraction!r}") from None
        if not (0.0 < frac <= 1.0):
            raise InvalidInputError(f"fraction must be in (0, 1], got {fraction!r}")
        w = max(1, min(width, round(width * frac)))
        h = max(1, min(height, round(height * frac)))
        return cls((width - w) // 2, (height - h) // 2, w, h)

    def validate(self, image_shape: tuple[int, ...]) -> None:
        """Raise InvalidInputError if the ROI is not wholly inside an image of shape ``(H, W[, C])``."""
        height, width = int(image_shape[0]), int(image_shape[1])
        if self.x + self.width > width or self.y + self.height > height:
            raise InvalidInputError(
                f"ROI {self.as_tuple()} (x, y, width, height) lies outside the {width}x{height} image; "
                f"it must satisfy x + width <= {width} and y + height <= {height}"
            )

    def crop(self, image: np.ndarray) -> np.ndarray:
        """The ROI's view of ``image`` (no copy), after checking it fits."""
        self.validate(image.shape)
        return image[self.y : self.y + self.height, self.x : self.x + self.width]

    def as_tuple(self) -> tuple[int, int, int, int]:
        return (self.x, self.y, self.width, self.height)

    def contains(self, points_px: np.ndarray) -> np.ndarray:
        """(N,) bool: which of the continuous image points ``points_px`` (N, 2) fall on the ROI's pixels (the edge
        convention in the class docstring); NaN points are outside."""
        uv = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        with np.errstate(invalid="ignore"):
            return ((uv[:, 0] >= self.x - 0.5) & (uv[:, 0] < self.x + self.width - 0.5)
                    & (uv[:, 1] >= self.y - 0.5) & (uv[:, 1] < self.y + self.height - 0.5))


def check_roi(name: str, roi: Any) -> "Roi":
    """``roi`` if it is a :class:`Roi`, else InvalidInputError naming ``name`` (the one ROI type: no tuples)."""
    if not isinstance(roi, Roi):
        raise InvalidInputError(f"{name} must be a slamscale.focus.Roi (Roi(x, y, width, height) in whole pixels), "
                                f"got {roi!r}")
    return roi


def _grey(image: np.ndarray, roi: Roi | None, min_side_px: int = _MIN_SIDE_PX) -> tuple[np.ndarray, float]:
    """Validate ``image``, crop to ``roi`` and return (grey array, full-scale factor) without rescaling pixels.

    The grey array is uint8, uint16 or float32 (OpenCV filters accept all three); the factor turns its values into
    full-scale units (1/255, 1/65535 or 1.0).
    """
    if not isinstance(image, np.ndarray):
        raise InvalidInputError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise InvalidInputError(
            f"image must be grey (H, W) or colour (H, W, 3), got shape {image.shape}"
        )
    if image.size == 0:
        raise InvalidInputError(f"image is empty (shape {image.shape})")
    if roi is not None:
        if not isinstance(roi, Roi):
            raise InvalidInputError(f"roi must be a Roi or None, got {type(roi).__name__}; use Roi.parse('X,Y,W,H')")
        image = roi.crop(image)
    if image.shape[0] < min_side_px or image.shape[1] < min_side_px:
        raise InvalidInputError(
            f"image/ROI of {image.shape[1]}x{image.shape[0]} px is too small for this focus measure: "
            f"need at least {min_side_px}x{min_side_px} px"
        )
    dtype = image.dtype
    if dtype == np.uint8:
        scale = 1.0 / 255.0
    elif dtype == np.uint16:
        scale = 1.0 / 65535.0
    elif np.issubdtype(dtype, np.floating):
        scale = 1.0
        if dtype != np.float32:
            image = image.astype(np.float32)
        if not np.isfinite(image).all():
            raise InvalidInputError("image contains NaN or infinite pixel values")
    elif dtype == np.bool_ or np.issubdtype(dtype, np.integer):
        # other integer depths (int16, int32, ...): take the values as given, in float.
        scale = 1.0
        image = image.astype(np.float32)
    else:
        raise InvalidInputError(f"image dtype must be uint8, uint16 or float, got {dtype}")
    if image.ndim == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_BGR2GRAY)
    return image, scale


def _as_float(grey: np.ndarray) -> np.ndarray:
    return grey if grey.dtype == np.float32 else grey.astype(np.float32)


def _safe(value: float) -> float:
    """Map tiny negative round-off and non-finite degenerate results to 0.0."""
    value = float(value)
    if not math.isfinite(value):
        return 0.0
    return value


# --- gradient family ---------------------------------------------------------------------------------------------
def tenengrad(image: np.ndarray, roi: Roi | None = None) -> float:
    """Tenengrad (TENG): mean over the ROI of the squared 3x3 Sobel gradient magnitude Gx^2 + Gy^2."""
    grey, scale = _grey(image, roi)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    energy = cv2.norm(gx, cv2.NORM_L2SQR) + cv2.norm(gy, cv2.NORM_L2SQR)
    return _safe(energy / grey.size * scale * scale)


def tenengrad_variance(image: np.ndarray, roi: Roi | None = None) -> float:
    """Tenengrad variance (TENV): variance over the ROI of the Sobel gradient magnitude sqrt(Gx^2 + Gy^2)."""
    grey, scale = _grey(image, roi)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    _, std = cv2.meanStdDev(cv2.magnitude(gx, gy))
    return _safe(float(std[0, 0]) ** 2 * scale * scale)


def brenner(image: np.ndarray, roi: Roi | None = None) -> float:
    """Brenner (BREN): mean of max(dx^2, dy^2), two-pixel differences I(x+2, y) - I(x, y), I(x, y+2) - I(x, y)."""
    grey, scale = _grey(image, roi)
    f = _as_float(grey)
    anchor = f[:-2, :-2]
    dx = cv2.subtract(f[:-2, 2:], anchor)
    dy = cv2.subtract(f[2:, :-2], anchor)
    worst = cv2.max(cv2.multiply(dx, dx), cv2.multiply(dy, dy))
    return _safe(cv2.mean(worst)[0] * scale * scale)


# --- Laplacian family --------------------------------------------------------------------------------------------
def laplacian_variance(image: np.ndarray, roi: Roi | None = None) -> float:
    """Variance of Laplacian (LAPV): variance over the ROI of the 3x3 Laplacian."""
    grey, scale = _grey(image, roi)
    lap = cv2.Laplacian(grey, cv2.CV_32F, ksize=1)
    _, std = cv2.meanStdDev(lap)
    return _safe(float(std[0, 0]) ** 2 * scale * scale)


_SML_KERNEL_X = np.array([[-1.0, 2.0, -1.0]], dtype=np.float32)


def sum_modified_laplacian(image: np.ndarray, roi: Roi | None = None) -> float:
    """Modified Laplacian (LAPM, Nayar & Nakagawa): mean of |d2I/dx2| + |d2I/dy2| over the ROI."""
    grey, scale = _grey(image, roi)
    f = _as_float(grey)
    lx = cv2.filter2D(f, cv2.CV_32F, _SML_KERNEL_X)
    ly = cv2.filter2D(f, cv2.CV_32F, _SML_KERNEL_X.T)
    total = cv2.norm(lx, cv2.NORM_L1) + cv2.norm(ly, cv2.NORM_L1)
    return _safe(total / grey.size * scale)


# --- statistics family -------------------------------------------------------------------------------------------
def normalized_variance(image: np.ndarray, roi: Roi | None = None) -> float:
    """Normalised grey-level variance (GLVN): variance / mean^2 over the ROI.

    Groen et al. divide the variance by the mean to compensate for brightness; dividing by the mean squared
    (the squared coefficient of variation) makes the value dimensionless and exactly invariant to a global gain.
    """
    grey, _ = _grey(image, roi, min_side_px=1)
    mean, std = cv2.meanStdDev(grey)
    mu = float(mean[0, 0])
    if mu <= 0.0:
        return 0.0
    return _safe((float(std[0, 0]) / mu) ** 2)


# --- transform family --------------------------------------------------------------------------------------------
def _dct_matrix(n: int) -> np.ndarray:
    """Orthonormal DCT-II matrix D (n, n) as OpenCV defines it: cv2.dct(x) == D @ x for a column x."""
    return cv2.dct(np.eye(n, dtype=np.float64), flags=cv2.DCT_ROWS).T.astype(np.float32)


_DCT8 = _dct_matrix(_DCT_BLOCK_PX)


def dct_band_ratio(image: np.ndarray, roi: Roi | None = None, *, min_order: int = 4) -> float:
    """DCT band energy ratio (after DCTE of Shen & Chen 2006): 8x8 block-DCT band energy over DC energy.

    The ROI is cut into whole 8x8 blocks (a remainder of < 8 px on the right/bottom is ignored); each block's 2-D
    DCT (OpenCV's orthonormal DCT-II, applied separably) is taken, and the summed squares of the coefficients of
    order u + v >= ``min_order`` (the mid/high band that blur removes first) are divided by the summed squares of
    the DC coefficients. Using the whole AC band instead would, by Parseval, just be the pooled block variance over
    mean^2 (a statistic); the band restriction is what makes this a transform measure. Invariant to a global
    brightness gain.
    """
    grey, _ = _grey(image, roi, min_side_px=_DCT_BLOCK_PX)
    if not (1 <= int(min_order) <= 2 * (_DCT_BLOCK_PX - 1)):
        raise InvalidInputError(f"min_order must be in 1..{2 * (_DCT_BLOCK_PX - 1)}, got {min_order!r}")
    n = _DCT_BLOCK_PX
    rows, cols = grey.shape[0] // n, grey.shape[1] // n
    f = _as_float(grey[: rows * n, : cols * n])
    # blocks (rows, n, cols, n): D along the in-block column axis (one GEMM), then along the in-block row axis.
    along_x = f.reshape(rows, n, cols, n) @ _DCT8.T
    coeffs = np.matmul(_DCT8, along_x.reshape(rows, n, cols * n)).reshape(rows, n, cols, n)
    energy = coeffs * coeffs
    order = np.add.outer(np.arange(n), np.arange(n))
    spectrum = energy.sum(axis=(0, 2), dtype=np.float64)  # (n, n) energy per coefficient, summed over blocks
    band = float(spectrum[order >= int(min_order)].sum())
    dc_energy = float(spectrum[0, 0])
    if dc_energy <= 0.0:
        return 0.0
    return _safe(band / dc_energy)


def wavelet_ratio(image: np.ndarray, roi: Roi | None = None) -> float:
    """Wavelet ratio (WAVR, Xie et al. 2006), one Haar level: detail-band energy / approximation energy.

    The ROI (cropped to even size) is split into 2x2 cells; the orthonormal Haar transform gives the approximation
    (p00 + p01 + p10 + p11) / 2 and three detail coefficients; the ratio of their summed energies is returned.
    Invariant to a global brightness gain. One Haar level sees only the finest scale and is shift-variant: edges
    that fall exactly on the 2x2 cell grid (e.g. a checker of even-sized cells aligned at 0) give no detail energy.
    """
    grey, _ = _grey(image, roi, min_side_px=2)
    h, w = grey.shape[0] // 2 * 2, grey.shape[1] // 2 * 2
    f = _as_float(grey[:h, :w])
    p00, p01, p10, p11 = f[0::2, 0::2], f[0::2, 1::2], f[1::2, 0::2], f[1::2, 1::2]
    s_top, d_top = p00 + p01, p00 - p01
    s_bot, d_bot = p10 + p11, p10 - p11
    approx = cv2.norm(s_top + s_bot, cv2.NORM_L2SQR)
    detail = (
        cv2.norm(s_top - s_bot, cv2.NORM_L2SQR)
        + cv2.norm(d_top + d_bot, cv2.NORM_L2SQR)
        + cv2.norm(d_top - d_bot, cv2.NORM_L2SQR)
    )
    if approx <= 0.0:
        return 0.0
    return _safe(detail / approx)


# --- miscellaneous family ----------------------------------------------------------------------------------------
def vollath_f4(image: np.ndarray, roi: Roi | None = None) -> float:
    """Vollath's F4 autocorrelation (VOLA): mean of I(x)I(x+1) - I(x)I(x+2), along rows and along columns.

    Uses the mean-removed image (which leaves F4 unchanged for an infinite image and removes the large-offset
    cancellation error for a finite one); 0.0 for a constant image.
    """
    grey, scale = _grey(image, roi)
    f = _as_float(grey)
    f = f - np.float32(f.mean(dtype=np.float64))
    h, w = f.shape
    row = (
        float(np.vdot(f[:, : w - 2], f[:, 1 : w - 1])) - float(np.vdot(f[:, : w - 2], f[:, 2:]))
    ) / (h * (w - 2))
    col = (
        float(np.vdot(f[: h - 2, :], f[1 : h - 1, :])) - float(np.vdot(f[: h - 2, :], f[2:, :]))
    ) / ((h - 2) * w)
    return _safe(0.5 * (row + col) * scale * scale)


FOCUS_MEASURES: dict[str, Callable[..., float]] = {
    "tenengrad": tenengrad,
    "tenengrad_variance": tenengrad_variance,
    "brenner": brenner,
    "laplacian_variance": laplacian_variance,
    "sum_modified_laplacian": sum_modified_laplacian,
    "normalized_variance": normalized_variance,
    "dct_band_ratio": dct_band_ratio,
    "wavelet_ratio": wavelet_ratio,
    "vollath_f4": vollath_f4,
}

# Tenengrad: among the most accurate operators of Pertuz et al. 2013 that stay robust under noise (its Sobel
# smoothing), and one of the cheapest here (see benchmarks/focus_speed.py for the <= 1 ms at 640x480 budget).
DEFAULT_FOCUS_MEASURE: str = "tenengrad"


def focus_measure(image: np.ndarray, roi: Roi | None = None, method: str = DEFAULT_FOCUS_MEASURE) -> float:
    """The focus value of ``image`` (within ``roi``) by the operator named ``method`` (a key of FOCUS_MEASURES)."""
    try:
        func = FOCUS_MEASURES[method]
    except (KeyError, TypeError):
        raise InvalidInputError(
            f"unknown focus measure {method!r}; choose one of {sorted(FOCUS_MEASURES)}"
        ) from None
    return func(image, roi)
