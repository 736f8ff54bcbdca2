"""Render a view of a :class:`~slamscale.sim.scene.Scene`: geometry, per-pixel defocus, sensor noise.

Geometry: each visible plane is clipped to the near plane, projected, and its texture warped by the exact
texel -> pixel homography (cv2.warpPerspective, from a mip level matched to the minification) into the bounding box
of its projection; the depth of every pixel (camera z, metres) is computed analytically from the plane equation and
a z-buffer keeps the nearest surface. Camera frame: x right, y down, z forward; no lens distortion.

Defocus: the blur-circle diameter of every pixel from its depth and the current sensor distance (thin lens,
c = A |v_s - v_o| / v_o, converted to pixels of the rendered image), then a layered blur: a few blur diameters
(0 and a geometric series up to ``max_blur_px``), the image blurred once per level in use, and every pixel linearly
interpolated between the two levels that bracket its diameter. Noise: shot + read noise in electrons, quantised to
uint8.

Autofocus window: a phone's ISP computes its AF statistics at FULL sensor resolution in a centre window, not on the
binned video frame. :func:`sensor_window_camera` gives the pinhole camera of the sensor crop behind a ROI of the
rendered frame at the sensor's native pixel pitch (same optical axis and focal length, principal point shifted), so
the window renders through the same :func:`render_frame` with the defocus sized at the native pitch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from slamscale.validate import finite_array, positive_float
from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from slamscale.focus import Roi
from slamscale.geometry import invert_rigid, transform_points
from slamscale.lens import ThinLens
from slamscale.sim.scene import Scene, TexturedPlane

__all__ = [
    "DefocusConfig", "NoiseConfig", "RenderConfig", "RenderedView", "render_view", "blur_diameter_px",
    "apply_layered_defocus", "add_sensor_noise", "render_frame", "sensor_window_camera",
]


@dataclass(frozen=True)
class DefocusConfig:
    """Layered defocus: ``n_levels`` blur diameters (0, then geometric from 1 px to ``max_blur_px``)."""

    n_levels: int = 8
    max_blur_px: float = 24.0
    kernel: str = "gaussian"   # "gaussian" (sigma = diameter / 4, the disc's second moment) or "disc"

    def __post_init__(self) -> None:
        if int(self.n_levels) != self.n_levels or self.n_levels < 3:
            raise InvalidInputError(f"n_levels must be an integer >= 3, got {self.n_levels!r}")
        if positive_float("max_blur_px", self.max_blur_px) <= 1.0:
            raise InvalidInputError(f"max_blur_px must exceed 1, got {self.max_blur_px!r}")
        if self.kernel not in ("gaussian", "disc"):
            raise InvalidInputError(f"kernel must be 'gaussian' or 'disc', got {self.kernel!r}")

    def level_diameters_px(self) -> np.ndarray:
        """(n_levels,) blur diameters of the levels: 0, 1, ..., max_blur_px (geometric after 0)."""
        return np.concatenate([[0.0], np.geomspace(1.0, self.max_blur_px, self.n_levels - 1)])


@dataclass(frozen=True)
class NoiseConfig:
    """Sensor noise of one (binned) pixel: ``full_well_e`` electrons at grey 255, read noise in electrons."""

    enabled: bool = True
    full_well_e: float = 4000.0
    read_noise_e: float = 4.0

    def __post_init__(self) -> None:
        positive_float("full_well_e", self.full_well_e)
        if not (math.isfinite(self.read_noise_e) and self.read_noise_e >= 0):
            raise InvalidInputError(f"read_noise_e must be finite and >= 0, got {self.read_noise_e!r}")


@dataclass(frozen=True)
class RenderConfig:
    defocus: DefocusConfig = DefocusConfig()
    noise: NoiseConfig = NoiseConfig()
    near_m: float = 0.01
    background_grey: int = 96

    def __post_init__(self) -> None:
        positive_float("near_m", self.near_m)


@dataclass(frozen=True, eq=False)
class RenderedView:
    """image: (H, W) uint8. depth_m: (H, W) float32 camera-z depth in metres, +inf where no surface."""

    image: np.ndarray
    depth_m: np.ndarray


def _clip_near(points_cam: np.ndarray, near_m: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (N, 3) against z >= near_m -> (M, 3), possibly empty."""
    out = []
    n = len(points_cam)
    for i in range(n):
        a, b = points_cam[i], points_cam[(i + 1) % n]
        a_in, b_in = a[2] >= near_m, b[2] >= near_m
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (near_m - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)


def _render_plane(plane: TexturedPlane, k: np.ndarray, cam_from_world: np.ndarray, centre_world: np.ndarray,
                  near_m: float, image: np.ndarray, zbuf: np.ndarray) -> None:
    """Draw one plane into ``image`` / ``zbuf`` (modified in place) with z-buffering; ``centre_world``: the camera
    centre."""
    r_cw, t_cw = cam_from_world[:3, :3], cam_from_world[:3, 3]
    if plane.normal @ (centre_world - plane.origin_m) <= 0:
        return  # back face (or edge-on)
    poly_cam = _clip_near(transform_points(cam_from_world, plane.corners_m()), near_m)
    if len(poly_cam) < 3:
        return
    height, width = zbuf.shape
    proj = poly_cam @ k.T
    poly_px = proj[:, :2] / proj[:, 2:3]
    x0 = max(0, int(math.floor(poly_px[:, 0].min())))
    y0 = max(0, int(math.floor(poly_px[:, 1].min())))
    x1 = min(width, int(math.ceil(poly_px[:, 0].max())) + 1)
    y1 = min(height, int(math.ceil(poly_px[:, 1].max())) + 1)
    if x1 <= x0 or y1 <= y0:
        return
    roi_w, roi_h = x1 - x0, y1 - y0
    su, sv = plane.texel_size_m()
    h_tex = k @ np.column_stack([r_cw @ plane.axis_u * su, r_cw @ plane.axis_v * sv,
                                 r_cw @ plane.point_at_texel(0.0, 0.0) + t_cw])
    shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    h_roi = shift @ h_tex
    # mip level from the texels-per-pixel scale at the projected polygon's centroid
    c = poly_px.mean(axis=0) - (x0, y0)
    h_inv = np.linalg.inv(h_roi)
    pts = np.array([[c[0], c[1], 1.0], [c[0] + 1, c[1], 1.0], [c[0], c[1] + 1, 1.0]]) @ h_inv.T
    pts = pts[:, :2] / pts[:, 2:3]
    (ax, ay), (bx, by) = pts[1] - pts[0], pts[2] - pts[0]
    scale = math.sqrt(abs(ax * by - ay * bx))
    level = int(np.clip(math.floor(math.log2(max(scale, 1e-9))), 0, len(plane.pyramid) - 1))
    m = 2.0**level
    h_level = h_roi @ np.diag([m, m, 1.0])
    warped = cv2.warpPerspective(plane.pyramid[level], h_level, (roi_w, roi_h), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REPLICATE)
    mask = np.zeros((roi_h, roi_w), np.uint8)
    cv2.fillConvexPoly(mask, np.round((poly_px - (x0, y0)) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    # analytic depth: plane n.X = d in the camera frame; the ray of pixel (x, y) is z * K^-1 [x, y, 1]
    n_cam = r_cw @ plane.normal
    d_cam = float(n_cam @ (r_cw @ plane.origin_m + t_cw))
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    xs = (np.arange(x0, x1, dtype=np.float32) - cx) * np.float32(n_cam[0] / fx)
    ys = (np.arange(y0, y1, dtype=np.float32) - cy) * np.float32(n_cam[1] / fy) + np.float32(n_cam[2])
    denom = ys[:, None] + xs[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.float32(d_cam) / denom
    zroi = zbuf[y0:y1, x0:x1]
    closer = (mask > 0) & (z < zroi) & (z >= near_m)
    image[y0:y1, x0:x1][closer] = warped[closer]
    zroi[closer] = z[closer]


def render_view(scene: Scene, camera: PinholeCamera, world_from_cam: np.ndarray,
                config: RenderConfig | None = None) -> RenderedView:
    """The sharp, noise-free view of ``scene`` from ``world_from_cam`` (4, 4) through ``camera`` (no distortion)."""
    config = config or RenderConfig()
    wfc = finite_array("world_from_cam", world_from_cam, (4, 4))
    if camera.has_distortion:
        raise InvalidInputError("render_view renders undistorted images: pass camera.without_distortion()")
    r_wc = wfc[:3, :3]
    if np.abs(r_wc.T @ r_wc - np.eye(3)).max() > 1e-6 or np.linalg.det(r_wc) < 0:
        raise InvalidInputError("world_from_cam must be a rigid transform (orthonormal rotation, det +1)")
    cam_from_world = invert_rigid(wfc)
    image = np.full((camera.height_px, camera.width_px), config.background_grey, np.uint8)
    zbuf = np.full((camera.height_px, camera.width_px), np.inf, np.float32)
    for plane in scene.planes:
        _render_plane(plane, camera.K, cam_from_world, wfc[:3, 3], config.near_m, image, zbuf)
    return RenderedView(image, zbuf)


def blur_diameter_px(depth_m: np.ndarray, lens: ThinLens, sensor_distance_mm: float,
                     pixel_pitch_mm: float) -> np.ndarray:
    """Blur-circle diameter (pixels) of every pixel: c = A |v_s - v_o| / v_o / pitch -> (H, W) float32.

    depth_m: (H, W) object distances in metres (+inf allowed: v_o = f). sensor_distance_mm: v_s, the current
    lens-to-sensor distance. pixel_pitch_mm: pitch of the rendered image's pixels (binned sensor).
    """
    v_s = positive_float("sensor_distance_mm", sensor_distance_mm)
    pitch = positive_float("pixel_pitch_mm", pixel_pitch_mm)
    f = np.float32(lens.focal_length_mm)
    u_mm = np.maximum(np.asarray(depth_m, np.float32) * np.float32(1000.0), f * np.float32(1.001))
    # v_s / v_o - 1 with v_o = f u / (u - f)  ->  v_s (u - f) / (f u) - 1; u = inf gives v_s / f - 1
    with np.errstate(invalid="ignore"):
        ratio = np.where(np.isinf(u_mm), np.float32(v_s / lens.focal_length_mm),
                         np.float32(v_s) * (u_mm - f) / (f * u_mm))
    return np.abs(ratio - np.float32(1.0)) * np.float32(lens.aperture_diameter_mm / pitch)


def _disc_kernel(diameter_px: float) -> np.ndarray:
    r = diameter_px / 2.0
    n = int(math.ceil(r)) * 2 + 1
    yy, xx = np.mgrid[:n, :n] - n // 2
    # anti-aliased disc: coverage approximated by a 1-pixel ramp at the rim
    kern = np.clip(r + 0.5 - np.hypot(xx, yy), 0.0, 1.0).astype(np.float32)
    return kern / kern.sum()


def _blur(image: np.ndarray, diameter_px: float, kernel: str) -> np.ndarray:
    if diameter_px <= 0:
        return image
    if kernel == "gaussian":
        return cv2.GaussianBlur(image, (0, 0), sigmaX=diameter_px / 4.0, borderType=cv2.BORDER_REFLECT)
    return cv2.filter2D(image, -1, _disc_kernel(diameter_px), borderType=cv2.BORDER_REFLECT)


def apply_layered_defocus(image: np.ndarray, blur_px: np.ndarray, config: DefocusConfig | None = None) -> np.ndarray:
    """Per-pixel defocus of ``image`` (H, W) uint8 by blur diameters ``blur_px`` (H, W) -> (H, W) float32."""
    config = config or DefocusConfig()
    if image.shape != blur_px.shape or image.ndim != 2:
        raise InvalidInputError(f"image {image.shape} and blur_px {blur_px.shape} must be the same (H, W)")
    levels = config.level_diameters_px()
    c = np.clip(np.asarray(blur_px, np.float32), 0.0, np.float32(levels[-1]))
    # fractional level index: linear in [0, 1] px, logarithmic above
    ratio = levels[2] / levels[1]
    with np.errstate(divide="ignore"):
        idx = np.where(c < 1.0, c, np.float32(1.0) + np.log(np.maximum(c, 1.0)) * np.float32(1.0 / math.log(ratio)))
    idx = np.minimum(idx, np.float32(len(levels) - 1 - 1e-4))
    counts = np.bincount(idx.astype(np.int32).ravel(), minlength=len(levels))
    src = image.astype(np.float32)
    out = np.zeros(image.shape, np.float32)
    weight = np.empty(image.shape, np.float32)
    used = sorted({int(i) for i in np.flatnonzero(counts)} | {int(i) + 1 for i in np.flatnonzero(counts)})
    for level in used:
        # triangle weight max(0, 1 - |idx - level|): linear interpolation between the bracketing levels
        np.subtract(idx, np.float32(level), out=weight)
        np.abs(weight, out=weight)
        np.subtract(np.float32(1.0), weight, out=weight)
        np.maximum(weight, np.float32(0.0), out=weight)
        out += weight * (src if level == 0 else _blur(src, float(levels[level]), config.kernel))
    return out


def add_sensor_noise(image: np.ndarray, rng: np.random.Generator, config: NoiseConfig | None = None) -> np.ndarray:
    """Shot + read noise (in electrons, Gaussian approximation) and quantisation: (H, W) float -> uint8."""
    config = config or NoiseConfig()
    img = np.asarray(image, np.float32)
    if config.enabled:
        gain = np.float32(255.0 / config.full_well_e)  # grey levels per electron
        sigma = np.sqrt(np.maximum(img, 0.0) * gain + np.float32((config.read_noise_e * gain) ** 2))
        img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_frame(scene: Scene, camera: PinholeCamera, world_from_cam: np.ndarray, lens: ThinLens,
                 sensor_distance_mm: float, pixel_pitch_mm: float, rng: np.random.Generator,
                 config: RenderConfig | None = None, view: RenderedView | None = None) -> RenderedView:
    """A recorded frame: the view, defocused for the lens at ``sensor_distance_mm``, with sensor noise.

    ``view`` (from :func:`render_view` for the same pose) skips the geometry pass, e.g. for the frames of an AF
    hunt. Returns the noisy uint8 image and the ground-truth depth (metres, +inf where no surface).
    """
    config = config or RenderConfig()
    view = view or render_view(scene, camera, world_from_cam, config)
    blur = blur_diameter_px(view.depth_m, lens, sensor_distance_mm, pixel_pitch_mm)
    defocused = apply_layered_defocus(view.image, blur, config.defocus)
    return RenderedView(add_sensor_noise(defocused, rng, config.noise), view.depth_m)


def sensor_window_camera(camera: PinholeCamera, roi: Roi, scale: float) -> PinholeCamera:
    """The camera of the sensor crop behind ``roi`` of ``camera``'s image, sampled ``scale`` times finer.

    camera: the rendered (binned) frame's pinhole camera, no distortion. roi: a window of that frame (pixels).
    scale: frame pixel pitch / native pixel pitch (e.g. sensor_width_px / frame_width_px, 4.025 for the N900 at
    640 px). The window is round(roi.width * scale) x round(roi.height * scale) pixels, fx and fy are scaled by
    ``scale`` and the principal point is shifted so that the ROI's centre (frame pixel (x + (w - 1) / 2,
    y + (h - 1) / 2)) projects to the window's centre ((W - 1) / 2, (H - 1) / 2): a ray's window pixel is
    ``((frame_px - roi_centre) * scale) + window_centre``.
    """
    s = positive_float("scale", scale)
    if camera.has_distortion:
        raise InvalidInputError("sensor_window_camera needs an undistorted camera: pass camera.without_distortion()")
    roi.validate((camera.height_px, camera.width_px))
    width, height = max(1, int(round(roi.width * s))), max(1, int(round(roi.height * s)))
    roi_cx, roi_cy = roi.x + (roi.width - 1) / 2.0, roi.y + (roi.height - 1) / 2.0
    cx = (camera.cx_px - roi_cx) * s + (width - 1) / 2.0
    cy = (camera.cy_px - roi_cy) * s + (height - 1) / 2.0
    return PinholeCamera(width, height, camera.fx_px * s, camera.fy_px * s, cx, cy)
