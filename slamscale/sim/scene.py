"""A textured 3D scene for AR simulation: a table top with a few boxes on it, a floor and walls behind.

World frame (metres): z up; the table top is the plane z = 0, centred on the origin, its long side along x; +y points
away from the default viewer, towards the back wall; the floor is at z = -table_height_m. Every surface is a planar
rectangle (:class:`TexturedPlane`) carrying a grey texture image, so a view renders as one homography warp per
plane (see :mod:`slamscale.sim.scene_render`).

Textures are procedural by default (seeded, multi-scale value noise plus sharp-edged polygons, so a Shi-Tomasi / KLT
tracker finds corners at every scale); real photographs can be used instead with ``SceneConfig.photo_paths``
(none are shipped with slamscale). Texel size is physical (``*_texel_mm``), so texture detail is metric.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from slamscale.validate import positive_float
from slamscale.errors import DataFormatError, InvalidInputError

__all__ = ["SceneConfig", "TexturedPlane", "Scene", "build_scene", "procedural_texture"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SceneConfig:
    """Geometry and texture options of :func:`build_scene` (metres unless named otherwise)."""

    table_size_m: tuple[float, float] = (1.2, 0.8)
    table_height_m: float = 0.75
    table_texel_mm: float = 0.5
    n_boxes: int = 3
    box_size_range_m: tuple[float, float] = (0.05, 0.14)
    box_texel_mm: float = 0.5
    walls: bool = True
    floor: bool = True
    wall_gap_m: float = 0.3          # from the back edge of the table to the back wall
    wall_height_m: float = 1.6       # above the floor
    wall_texel_mm: float = 2.0
    floor_size_m: float = 4.0
    floor_texel_mm: float = 4.0
    photo_paths: tuple[str, ...] = ()  # grey photographs used (cyclically) instead of procedural textures

    def __post_init__(self) -> None:
        for name in ("table_height_m", "table_texel_mm", "box_texel_mm", "wall_gap_m", "wall_height_m",
                     "wall_texel_mm", "floor_size_m", "floor_texel_mm"):
            positive_float(name, getattr(self, name))
        if len(self.table_size_m) != 2 or min(self.table_size_m) <= 0:
            raise InvalidInputError(f"table_size_m must be (width, depth) > 0, got {self.table_size_m!r}")
        lo, hi = self.box_size_range_m
        if not 0 < lo <= hi:
            raise InvalidInputError(f"box_size_range_m must be 0 < min <= max, got {self.box_size_range_m!r}")
        if int(self.n_boxes) != self.n_boxes or self.n_boxes < 0:
            raise InvalidInputError(f"n_boxes must be an integer >= 0, got {self.n_boxes!r}")
        object.__setattr__(self, "photo_paths", tuple(str(p) for p in self.photo_paths))


@dataclass(frozen=True, eq=False)
class TexturedPlane:
    """A textured rectangle: points ``origin_m + a * axis_u + b * axis_v`` for a in [0, w], b in [0, h].

    origin_m, axis_u, axis_v: (3,) float64, world frame; the axes are orthonormal and ``axis_u x axis_v`` is the
    outward (visible-side) normal. size_m: (w, h). texture: (Ht, Wt) uint8, columns along axis_u, rows along
    axis_v; texel (col i, row j) covers the point at a = (i + 0.5) w / Wt, b = (j + 0.5) h / Ht. pyramid: the
    texture and its successive cv2.pyrDown halvings (for minified views).
    """

    name: str
    origin_m: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    size_m: tuple[float, float]
    texture: np.ndarray
    pyramid: tuple[np.ndarray, ...] = field(default=(), repr=False)

    def __post_init__(self) -> None:
        u = np.asarray(self.axis_u, dtype=np.float64)
        v = np.asarray(self.axis_v, dtype=np.float64)
        if abs(np.linalg.norm(u) - 1) > 1e-9 or abs(np.linalg.norm(v) - 1) > 1e-9 or abs(u @ v) > 1e-9:
            raise InvalidInputError(f"plane {self.name!r}: axis_u and axis_v must be orthonormal")
        tex = np.asarray(self.texture)
        if tex.ndim != 2 or tex.dtype != np.uint8 or min(tex.shape) < 2:
            raise InvalidInputError(f"plane {self.name!r}: texture must be a (H, W) uint8 image, got "
                                    f"{tex.dtype} {tex.shape}")
        object.__setattr__(self, "origin_m", np.asarray(self.origin_m, dtype=np.float64))
        object.__setattr__(self, "axis_u", u)
        object.__setattr__(self, "axis_v", v)
        if not self.pyramid:
            levels = [tex]
            while min(levels[-1].shape) >= 32:
                levels.append(cv2.pyrDown(levels[-1]))
            object.__setattr__(self, "pyramid", tuple(levels))

    @property
    def normal(self) -> np.ndarray:
        """(3,) outward unit normal, world frame."""
        return np.cross(self.axis_u, self.axis_v)

    def corners_m(self) -> np.ndarray:
        """(4, 3) world corners in order origin, +u, +u+v, +v."""
        w, h = self.size_m
        o, u, v = self.origin_m, self.axis_u, self.axis_v
        return np.array([o, o + w * u, o + w * u + h * v, o + h * v])

    def texel_size_m(self) -> tuple[float, float]:
        """(along u, along v) size of one level-0 texel in metres."""
        h_px, w_px = self.texture.shape
        return (self.size_m[0] / w_px, self.size_m[1] / h_px)

    def point_at_texel(self, col: float, row: float) -> np.ndarray:
        """(3,) world point at level-0 texel coordinates (OpenCV convention: texel centres at integers)."""
        su, sv = self.texel_size_m()
        return self.origin_m + (col + 0.5) * su * self.axis_u + (row + 0.5) * sv * self.axis_v


@dataclass(frozen=True, eq=False)
class Scene:
    """The planes of a scene and the config that built it."""

    planes: tuple[TexturedPlane, ...]
    config: SceneConfig

    def plane(self, name: str) -> TexturedPlane:
        for p in self.planes:
            if p.name == name:
                return p
        raise InvalidInputError(f"no plane named {name!r}; have {[p.name for p in self.planes]}")

    def box_tops(self) -> tuple[TexturedPlane, ...]:
        return tuple(p for p in self.planes if p.name.endswith("_top"))


def procedural_texture(width_px: int, height_px: int, texel_mm: float, rng: np.random.Generator) -> np.ndarray:
    """A seeded multi-scale grey texture with sharp edges and corners -> (height_px, width_px) uint8.

    Sum of value-noise octaves with cell sizes from ~2 mm to ~250 mm (physical, via ``texel_mm``), overlaid with
    filled polygons (rectangles and triangles, random grey) whose sizes are log-uniform between 3 and 80 mm (at most
    40 % of the texture's smaller side).
    """
    if width_px < 2 or height_px < 2:
        raise InvalidInputError(f"texture size must be at least 2x2, got {width_px}x{height_px}")
    texel_mm = positive_float("texel_mm", texel_mm)
    img = np.zeros((height_px, width_px), np.float32)
    for cell_mm in (250.0, 80.0, 25.0, 8.0, 2.5):
        cell_px = cell_mm / texel_mm
        if cell_px < 1.5:
            continue
        gw, gh = max(2, int(math.ceil(width_px / cell_px)) + 1), max(2, int(math.ceil(height_px / cell_px)) + 1)
        grid = rng.standard_normal((gh, gw)).astype(np.float32)
        img += (cell_mm / 250.0) ** 0.35 * cv2.resize(grid, (width_px, height_px), interpolation=cv2.INTER_CUBIC)
    img = 128.0 + 22.0 * img / max(float(img.std()), 1e-6)
    area_mm2 = width_px * height_px * texel_mm**2
    n_shapes = int(min(8000, max(12, area_mm2 / 500.0)))
    max_size_mm = max(4.0, min(80.0, 0.4 * min(width_px, height_px) * texel_mm))
    for _ in range(n_shapes):
        size_px = math.exp(rng.uniform(math.log(3.0), math.log(max_size_mm))) / texel_mm
        cx, cy = rng.uniform(0, width_px), rng.uniform(0, height_px)
        angle = rng.uniform(0, math.pi)
        if rng.random() < 0.6:
            a, b = size_px * rng.uniform(0.4, 1.0), size_px * rng.uniform(0.4, 1.0)
            local = np.array([[-a, -b], [a, -b], [a, b], [-a, b]]) / 2
        else:
            t = rng.uniform(0, 2 * math.pi, 3)
            local = size_px / 2 * np.column_stack([np.cos(t), np.sin(t)])
        rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
        pts = (local @ rot.T + [cx, cy]).round().astype(np.int32)
        grey = float(np.clip(rng.normal(128, 60), 10, 245))
        cv2.fillConvexPoly(img, pts, grey, lineType=cv2.LINE_AA)
    return np.clip(img, 0, 255).astype(np.uint8)


def _texture_for(name: str, size_m: tuple[float, float], texel_mm: float, rng: np.random.Generator,
                 photos: list[np.ndarray]) -> np.ndarray:
    w_px = max(2, int(round(size_m[0] * 1000.0 / texel_mm)))
    h_px = max(2, int(round(size_m[1] * 1000.0 / texel_mm)))
    if photos:
        photo = photos[int(rng.integers(len(photos)))]
        return cv2.resize(photo, (w_px, h_px), interpolation=cv2.INTER_AREA)
    return procedural_texture(w_px, h_px, texel_mm, rng)


def _load_photos(paths: tuple[str, ...]) -> list[np.ndarray]:
    photos = []
    for path in paths:
        if not Path(path).is_file():
            raise DataFormatError("texture photograph not found; pass an existing image file", path)
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None or min(img.shape) < 2:
            raise DataFormatError("cannot decode texture photograph (need PNG/JPEG)", path)
        photos.append(img)
    return photos


def _plane(name: str, origin, axis_u, axis_v, size_m, texel_mm, rng, photos) -> TexturedPlane:
    size = (float(size_m[0]), float(size_m[1]))
    return TexturedPlane(name, np.asarray(origin, float), np.asarray(axis_u, float), np.asarray(axis_v, float),
                         size, _texture_for(name, size, texel_mm, rng, photos))


def _box_planes(index: int, centre_xy, size_xyz, yaw_rad: float, texel_mm: float, rng, photos):
    """Top and four side faces (outward normals) of a box standing on the table (bottom at z = 0)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    ex, ey, ez = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
    sx, sy, sz = size_xyz
    base = np.array([centre_xy[0], centre_xy[1], 0.0]) - ex * sx / 2 - ey * sy / 2  # corner (-x, -y, bottom)
    name = f"box{index}"
    top = base + ez * sz
    return [
        _plane(f"{name}_top", top, ex, ey, (sx, sy), texel_mm, rng, photos),
        _plane(f"{name}_front", top + ex * sx, -ex, -ez, (sx, sz), texel_mm, rng, photos),          # -y face
        _plane(f"{name}_back", top + ey * sy, ex, -ez, (sx, sz), texel_mm, rng, photos),            # +y face
        _plane(f"{name}_left", top, ey, -ez, (sy, sz), texel_mm, rng, photos),                     # -x face
        _plane(f"{name}_right", top + ex * sx + ey * sy, -ey, -ez, (sy, sz), texel_mm, rng, photos),  # +x face
    ]


def build_scene(config: SceneConfig | None = None, seed: int = 0) -> Scene:
    """Build the table-top scene of ``config`` with textures and box placement drawn from ``seed``."""
    config = config or SceneConfig()
    rng = np.random.default_rng(seed)
    photos = _load_photos(config.photo_paths)
    tw, td = config.table_size_m
    planes = [_plane("table", (-tw / 2, -td / 2, 0.0), (1, 0, 0), (0, 1, 0), (tw, td), config.table_texel_mm,
                     rng, photos)]
    placed: list[tuple[float, float, float]] = []
    for i in range(int(config.n_boxes)):
        for _attempt in range(50):
            sx, sy, sz = rng.uniform(*config.box_size_range_m, size=3)
            r = 0.5 * math.hypot(sx, sy)
            # boxes stay off the central 0.3 x 0.2 m of the table (kept free for planar views) and off the edges
            cx = rng.uniform(-tw / 2 + r + 0.02, tw / 2 - r - 0.02)
            cy = rng.uniform(-td / 2 + r + 0.02, td / 2 - r - 0.02)
            if abs(cx) < 0.15 + r and abs(cy) < 0.10 + r:
                continue
            if all(math.hypot(cx - px, cy - py) > r + pr + 0.02 for px, py, pr in placed):
                placed.append((cx, cy, r))
                planes += _box_planes(i, (cx, cy), (sx, sy, sz), rng.uniform(0, math.pi / 2),
                                      config.box_texel_mm, rng, photos)
                break
        else:
            log.warning("could not place box %d without overlap; scene has %d boxes", i, len(placed))
    z_floor = -config.table_height_m
    half = config.floor_size_m / 2
    if config.floor:
        planes.append(_plane("floor", (-half, -half, z_floor), (1, 0, 0), (0, 1, 0),
                             (config.floor_size_m, config.floor_size_m), config.floor_texel_mm, rng, photos))
    if config.walls:
        y_wall = td / 2 + config.wall_gap_m
        top = z_floor + config.wall_height_m
        planes.append(_plane("wall_back", (half, y_wall, top), (-1, 0, 0), (0, 0, -1),
                             (config.floor_size_m, config.wall_height_m), config.wall_texel_mm, rng, photos))
        planes.append(_plane("wall_left", (-tw / 2 - config.wall_gap_m, y_wall, top), (0, -1, 0), (0, 0, -1),
                             (half + y_wall, config.wall_height_m), config.wall_texel_mm, rng, photos))
    return Scene(tuple(planes), config)
