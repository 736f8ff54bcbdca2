"""The mapper's re-find of map points in its keyframes' images (PTAM's ReFindNewlyMade and re-finding of old points).

The tracker follows a point only while KLT keeps it, and makes it a map point only once it has followed it far enough
for parallax: the keyframes before its first observation never observe it, and those after its track was lost never
do again, though most of them saw it. On the rendered 60 s session a point was observed in ~9.6 keyframes but
visible, within the search's view gates, in ~36 (~10.7 before its first observation, 60 % of those within the 40
keyframes before: ``benchmarks.map_visibility``). The mapper keeps the images of its newest graph keyframes, and what
each of them observes (``KeyframeRing``), and after each keyframe looks for

- *backward*: each new point in every kept keyframe that does not observe it;
- *forward*: each point of the map in the new keyframe, where it is not observed;

from the point's earliest observation by the tracker among the kept keyframes (``KeyframeRing.sources``): not the
nearest in time, which is mostly where the point's track ended, after KLT's drift had moved it, and not a find, which
would drift as a chain of KLT steps does (on the rendered 60 s session, against the point's true pixel from its
first observation: forward finds from the nearest tracker observation lay a median 1.45 px away, from the earliest
0.61 px; the tracker's own observations 0.83 px). The search
(``find_in_keyframe``) resamples the source keyframe's neighbourhood of the point through the affine map the change of
view induces (``tracker.patch_search.affine_warps``: PTAM's plane through the point facing the source camera), so that
it looks as the target keyframe should see it, and tracks it by pyramidal Lucas-Kanade from the point's projection
into the target image (every point in one call: the tiles side by side in two mosaics, ``track_tiles``). A find must
come back to where it started (forward-backward check), lie within ``radius_px`` of the projection and correlate with
the source's patch.

Frames and units: poses are cam_from_world (4, 4) in the mapper's current unit, points (3,) world in the same unit,
pixels undistorted. The observations the mapper uses are *geometric* pixels (where the point was at the time of the
image's centre row: ``TrackerConfig.rolling_shutter_readout_s``); a ``KeyframeImage`` says how its raw pixels differ
from them (the keyframe's readout and median image velocity), and the search converts both ways.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np

from slamscale.errors import InvalidInputError
from tracker.map_search import in_image, seen_alike
from tracker.patch_search import affine_warps, patch_at


@dataclass(frozen=True)
class RefindConfig:
    """enabled: the tracker sends each keyframe's image with it and the mapper re-finds points in its kept keyframes
    (module docstring); keyframes: how many of the newest graph keyframes' images the mapper keeps (memory: one grey
    image each; a frozen keyframe takes no observation, so more than ``LocalMappingConfig``'s active window is never
    useful); forward: also look for the map's points in each new keyframe (not only the new points in the older
    keyframes); radius_px: how far from its projection a find may lie (a point just triangulated has an uncertain
    depth, so its projection into a keyframe farther back is off by a few pixels); tile_px / window_px / max_level:
    the resampled neighbourhood's side, Lucas-Kanade's window and pyramid levels; max_back_px: the forward-backward
    check; patch_px / min_ncc: the patches compared at the find (zero-mean normalised cross-correlation);
    max_view_angle_deg / max_depth_ratio: the view gates between the target keyframe and the source keyframe;
    border_px: the projection's distance from the image border at least;
    max_in_graph: backward finds of a new point that go into the factor graph (the oldest first: they tie the point
    to the oldest part of the active map; a point's clique in the Bayes tree grows with the square of the keyframes
    that observe it); relabel_px / relabel_reprojection_px: a candidate track this close to a forward find, whose
    every pixel reprojects this close to the point, is the point (``LocalMapping._relabel_candidates``); forward
    finds go in as the tracker's observations do
    (``LocalMappingConfig.max_observations_per_point``). Finds beyond these are counted as observations (as the
    tracker's beyond the cap are), not optimised."""

    enabled: bool = False
    keyframes: int = 80
    forward: bool = True
    radius_px: float = 4.0
    tile_px: int = 31
    window_px: int = 11
    max_level: int = 1
    max_back_px: float = 0.5
    patch_px: int = 11
    min_ncc: float = 0.8
    max_view_angle_deg: float = 60.0
    max_depth_ratio: float = 2.0
    border_px: float = 16.0
    max_in_graph: int = 2
    relabel_px: float = 1.5
    relabel_reprojection_px: float = 3.0

    def __post_init__(self) -> None:
        for name in ("keyframes", "tile_px", "window_px", "max_level", "patch_px", "max_in_graph"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise InvalidInputError(f"RefindConfig.{name} must be an integer >= 0, got {v!r}")
        if self.keyframes < 1:
            raise InvalidInputError(f"RefindConfig.keyframes must be >= 1, got {self.keyframes!r}")
        for name in ("radius_px", "border_px", "max_back_px", "relabel_px", "relabel_reprojection_px"):
            if not float(getattr(self, name)) > 0:
                raise InvalidInputError(f"RefindConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.window_px < 3 or self.patch_px < 3 or self.tile_px < max(self.window_px, self.patch_px) + 2 * float(
                self.radius_px):
            raise InvalidInputError(f"RefindConfig: window_px and patch_px must be >= 3 and tile_px at least "
                                    f"max(window_px, patch_px) + 2 radius_px, got {self.window_px!r}, "
                                    f"{self.patch_px!r}, {self.tile_px!r}")
        if not -1.0 <= float(self.min_ncc) <= 1.0:
            raise InvalidInputError(f"RefindConfig.min_ncc must be in [-1, 1], got {self.min_ncc!r}")
        if not 0.0 < float(self.max_view_angle_deg) <= 90.0 or not float(self.max_depth_ratio) >= 1.0:
            raise InvalidInputError(f"RefindConfig.max_view_angle_deg must be in (0, 90] and max_depth_ratio >= 1, got "
                                    f"{self.max_view_angle_deg!r}, {self.max_depth_ratio!r}")


def readout_shift(px: np.ndarray, cy: float, height: int, readout_s: np.ndarray, velocity_px_s: np.ndarray
                  ) -> np.ndarray:
    """(N, 2) how far each geometric pixel's raw image lies from it: row v is exposed (v - cy) / height x readout
    after the centre row, while the scene moves by the velocity ((N,) readouts, (N, 2) or (1, 2) velocities)."""
    readout = np.asarray(readout_s, np.float64).reshape(-1, 1)
    dt_row = (px[:, 1:2] - cy) / int(height) * readout
    with np.errstate(invalid="ignore"):
        return np.where(readout == 0.0, 0.0, np.asarray(velocity_px_s, np.float64) * dt_row)  # global shutter: 0


@dataclass(frozen=True, eq=False)
class KeyframeImage:
    """A keyframe's (H, W) uint8 undistorted grey image, with what relates its raw pixels to the geometric ones of
    the observations: row v is exposed (v - cy) / height x ``readout_s`` after the centre row, and the scene moved by
    ``velocity_px_s`` (2,) (the keyframe's median track velocity) meanwhile (a global shutter: readout 0)."""

    pixels: np.ndarray
    readout_s: float = 0.0
    velocity_px_s: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def _shift(self, px: np.ndarray, cy: float) -> np.ndarray:
        return readout_shift(px, cy, self.pixels.shape[0], np.full(len(px), float(self.readout_s)),
                             np.asarray(self.velocity_px_s, np.float64).reshape(1, 2))

    def raw_from_geometric(self, px: np.ndarray, cy: float) -> np.ndarray:
        """Where in the image the (N, 2) geometric pixels are (to first order in the readout)."""
        px = np.asarray(px, np.float64).reshape(-1, 2)
        return px + self._shift(px, cy)

    def geometric_from_raw(self, px: np.ndarray, cy: float) -> np.ndarray:
        """The (N, 2) image pixels as the observations give them (``TrackerConfig.rolling_shutter_readout_s``)."""
        px = np.asarray(px, np.float64).reshape(-1, 2)
        return px - self._shift(px, cy)


@dataclass(eq=False)
class _Kept:
    image: KeyframeImage
    point_ids: np.ndarray  # (N,) sorted: the points it observes by the tracker's tracks
    px: np.ndarray  # (N, 2) geometric
    found_ids: np.ndarray  # (F,) sorted: the points the re-find found in it


def _isin_sorted(sorted_ids: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mask (N,), positions (N,)) of the ids in the sorted array (positions valid where the mask is)."""
    if len(sorted_ids) == 0:
        return np.zeros(len(ids), bool), np.zeros(len(ids), np.int64)
    at = np.minimum(np.searchsorted(sorted_ids, ids), len(sorted_ids) - 1)
    return sorted_ids[at] == ids, at


class KeyframeRing:
    """The newest ``capacity`` keyframes' images and the map points each observes (the oldest is dropped first): the
    tracker's observations, which are the re-find's sources, and the re-find's finds, which are not."""

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self._kept: OrderedDict[int, _Kept] = OrderedDict()

    def add(self, keyframe_id: int, image: KeyframeImage, point_ids: np.ndarray, px: np.ndarray) -> None:
        self._kept[int(keyframe_id)] = _Kept(image, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, np.int64))
        self.add_observations(keyframe_id, point_ids, px)
        while len(self._kept) > self.capacity:
            self._kept.popitem(last=False)

    def add_observations(self, keyframe_id: int, point_ids, px) -> None:
        """More of the tracker's observations of a kept keyframe (points it observes already keep their pixel)."""
        kept = self._kept.get(int(keyframe_id))
        if kept is None:
            return
        ids, first = np.unique(np.asarray(point_ids, np.int64).reshape(-1), return_index=True)
        px = np.asarray(px, np.float64).reshape(-1, 2)[first]
        new = ~_isin_sorted(kept.point_ids, ids)[0]
        ids = np.concatenate([kept.point_ids, ids[new]])
        order = np.argsort(ids, kind="stable")
        kept.point_ids, kept.px = ids[order], np.vstack([kept.px, px[new]])[order]

    def add_finds(self, keyframe_id: int, point_ids) -> None:
        """Points the re-find found in a kept keyframe (not looked for there again; not sources)."""
        kept = self._kept.get(int(keyframe_id))
        if kept is not None:
            kept.found_ids = np.union1d(kept.found_ids, np.asarray(point_ids, np.int64).reshape(-1))

    def image(self, keyframe_id: int) -> KeyframeImage | None:
        kept = self._kept.get(int(keyframe_id))
        return None if kept is None else kept.image

    def ids(self) -> list[int]:
        return list(self._kept)

    def observes(self, keyframe_id: int, point_ids) -> np.ndarray:
        """(N,) bool: whether the kept keyframe observes each point, by a track or a find (False for a keyframe not
        kept)."""
        ids = np.asarray(point_ids, np.int64).reshape(-1)
        kept = self._kept.get(int(keyframe_id))
        if kept is None:
            return np.zeros(len(ids), bool)
        return _isin_sorted(kept.point_ids, ids)[0] | _isin_sorted(kept.found_ids, ids)[0]

    def sources(self, point_ids) -> tuple[np.ndarray, np.ndarray]:
        """For each point, the earliest kept keyframe whose tracks observe it, and its pixel there: ((N,) keyframe
        ids, -1: none; (N, 2) geometric pixels)."""
        ids = np.asarray(point_ids, np.int64).reshape(-1)
        source = np.full(len(ids), -1, np.int64)
        px = np.full((len(ids), 2), np.nan)
        for k, kept in self._kept.items():  # oldest first
            todo = np.flatnonzero(source < 0)
            if len(todo) == 0:
                break
            hit, at = _isin_sorted(kept.point_ids, ids[todo])
            source[todo[hit]] = k
            px[todo[hit]] = kept.px[at[hit]]
        return source, px


def _mosaic(tiles: np.ndarray, cols: int) -> np.ndarray:
    """The (N, T, T) tiles side by side, ``cols`` per row, in one (rows T, cols T) image."""
    n, t = len(tiles), tiles.shape[1]
    rows = -(-n // cols)
    canvas = np.zeros((rows * cols, t, t), tiles.dtype)
    canvas[:n] = tiles
    return np.ascontiguousarray(canvas.reshape(rows, cols, t, t).transpose(0, 2, 1, 3).reshape(rows * t, cols * t))


def track_tiles(source_tiles: np.ndarray, target_tiles: np.ndarray, window_px: int, max_level: int,
                max_offset_px: float, max_back_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``) of each (N, T, T) source tile's centre into its target
    tile, all in one call (the tiles side by side in two mosaics), then back (the forward-backward check). Returns
    (ok (N,), offsets (N, 2) of the point from the target tile's centre): ok when both directions converged, the
    offset is within ``max_offset_px`` and the way back ends within ``max_back_px`` of the source centre."""
    n, t = len(source_tiles), int(source_tiles.shape[1]) if len(source_tiles) else 0
    if n == 0:
        return np.zeros(0, bool), np.zeros((0, 2))
    cols = max(1, int(np.ceil(np.sqrt(n))))
    c = (t - 1) / 2.0
    centres = np.stack([np.arange(n) % cols * t + c, np.arange(n) // cols * t + c], axis=1).astype(np.float32)
    prev, nxt = _mosaic(source_tiles, cols), _mosaic(target_tiles, cols)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    win = (int(window_px), int(window_px))
    fwd, st, _ = cv2.calcOpticalFlowPyrLK(prev, nxt, centres.reshape(-1, 1, 2), None, winSize=win,
                                          maxLevel=int(max_level), criteria=crit)
    back, st_b, _ = cv2.calcOpticalFlowPyrLK(nxt, prev, fwd, centres.reshape(-1, 1, 2).copy(), winSize=win,
                                             maxLevel=int(max_level), criteria=crit,
                                             flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    fwd, back = fwd.reshape(-1, 2).astype(np.float64), back.reshape(-1, 2).astype(np.float64)
    offsets = fwd - centres
    ok = (st.reshape(-1) == 1) & (st_b.reshape(-1) == 1) & np.isfinite(offsets).all(axis=1)
    with np.errstate(invalid="ignore"):
        ok &= np.hypot(*offsets.T) <= float(max_offset_px)
        ok &= np.hypot(*(back - centres).T) <= float(max_back_px)
    return ok, np.where(ok[:, None], offsets, 0.0)


def ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) zero-mean normalised cross-correlation of the (N, P, P) patches a and b (NaN: a flat patch)."""
    a = a.reshape(len(a), -1).astype(np.float64)
    b = b.reshape(len(b), -1).astype(np.float64)
    a, b = a - a.mean(axis=1, keepdims=True), b - b.mean(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sum(a * b, axis=1) / np.sqrt(np.sum(a * a, axis=1) * np.sum(b * b, axis=1))


def find_pairs(ring: KeyframeRing, poses: Mapping[int, np.ndarray], K: np.ndarray, points_world: np.ndarray,
               target: np.ndarray, source: np.ndarray, source_px: np.ndarray,
               config: RefindConfig) -> tuple[np.ndarray, np.ndarray]:
    """Each of the (N, 3) points looked for in its kept ``target`` keyframe (N,), from its kept ``source`` keyframe
    (N,) where it was seen at geometric ``source_px`` (N, 2) (module docstring; ``poses``: cam_from_world of both). A
    pair is searched when its two views are within the gates and the projection is ``border_px`` inside the image;
    the searches are batched (one Lucas-Kanade call for all pairs). Returns (rows of the pairs found (F,), the
    geometric pixels in their targets (F, 2))."""
    none = np.zeros(0, np.int64), np.zeros((0, 2))
    X = np.asarray(points_world, np.float64).reshape(-1, 3)
    target, source = np.asarray(target, np.int64).reshape(-1), np.asarray(source, np.int64).reshape(-1)
    source_px = np.asarray(source_px, np.float64).reshape(-1, 2)
    if len(X) == 0:
        return none
    K = np.asarray(K, np.float64)
    cy = float(K[1, 2])
    sources, which = np.unique(source, return_inverse=True)
    source_pose = np.stack([poses[s] for s in sources.tolist()])[which]
    # every pair at once: the target's projection, the view gates, the change of view's warp
    targets, t_which = np.unique(target, return_inverse=True)
    images = [ring.image(t) for t in targets.tolist()]
    if all(im is None for im in images):
        return none
    kept = np.array([im is not None for im in images])
    target_pose = np.stack([np.asarray(poses[t], np.float64) if im is not None else np.eye(4)
                            for t, im in zip(targets.tolist(), images)])[t_which]
    size = next(im for im in images if im is not None).pixels.shape[1::-1]
    rows = np.flatnonzero(kept[t_which])
    rows = rows[seen_alike(target_pose[rows], X[rows], source_pose[rows], config)]
    inside, uv = in_image(target_pose[rows], X[rows], K, size, config.border_px)
    rows = rows[inside]
    warps = affine_warps(target_pose[rows], source_pose[rows], X[rows], K)  # d(target pixel) / d(source pixel)
    with np.errstate(invalid="ignore"):
        det = np.linalg.det(warps)
    good = np.isfinite(det) & (np.abs(det) > 1e-6)
    rows, uv, warps = rows[good], uv[good], warps[good]
    if len(rows) == 0:
        return none
    order = np.argsort(target[rows], kind="stable")  # by target keyframe, then as given
    rows, uv, warps = rows[order], uv[order], warps[order]
    readout = np.array([0.0 if im is None else float(im.readout_s) for im in images])[t_which[rows]]
    velocity = np.stack([np.zeros(2) if im is None else np.asarray(im.velocity_px_s, np.float64).reshape(2)
                         for im in images])[t_which[rows]]
    raw = uv + readout_shift(uv, cy, size[1], readout, velocity)
    T, P = int(config.tile_px), int(config.patch_px)
    inverse = np.linalg.inv(warps)  # a target pixel offset o is the source offset inverse @ o
    src_tiles = np.empty((len(rows), T, T), np.uint8)
    tgt_tiles = np.empty((len(rows), T, T), np.uint8)
    for s in np.unique(source[rows]).tolist():
        sel = np.flatnonzero(source[rows] == s)
        im = ring.image(s)
        src_tiles[sel] = patch_at(im.pixels, im.raw_from_geometric(source_px[rows[sel]], cy), T, inverse[sel])
    for t in np.unique(target[rows]).tolist():
        sel = np.flatnonzero(target[rows] == t)
        tgt_tiles[sel] = patch_at(ring.image(t).pixels, raw[sel], T)
    ok, offsets = track_tiles(src_tiles, tgt_tiles, int(config.window_px), int(config.max_level), config.radius_px,
                              config.max_back_px)
    found = raw + offsets
    c0 = (T - P) // 2
    out_rows, out_px = [], []
    for t in np.unique(target[rows[ok]]).tolist():
        sel = np.flatnonzero(ok & (target[rows] == t))
        im = ring.image(t)
        with np.errstate(invalid="ignore"):
            good = ncc(src_tiles[sel, c0:c0 + P, c0:c0 + P], patch_at(im.pixels, found[sel], P)) >= float(config.min_ncc)
        out_rows.append(rows[sel[good]])
        out_px.append(im.geometric_from_raw(found[sel[good]], cy))
    if not out_rows:
        return none
    return np.concatenate(out_rows), np.vstack(out_px)
