"""The search of the map's points by projection (PTAM's tracking against the map, ORB-SLAM's search by projection):
map points the tracker no longer follows are projected with a frame's pose and matched to the frame's features
around their projections, so that a point seen again gains an observation instead of being
made again as a new point, and a new point found where an old one projects is merged into it.

The search runs once per keyframe, spread over the tracked frames after it, one vertical band of the image in each
(the keyframe's own frame already detects corners and sends the keyframe; this keeps each frame's latency
bounded): the points found become tracks, which KLT carries on and the next keyframe sends to the mapper as
observations (and the finds are traced back into the keyframe just made, as its late observations); optionally
(``reserve_unfound``) the next keyframe starts no new candidate where a visible point that was not found projects.
Its features are the frame's live tracks and *search corners* (``search_corners``: Shi-Tomasi corners near the
projections, dense and without the detector's per-cell quota, away from the tracks: a point lost
long ago is rarely where the quota-limited detector would put a new corner), described by the keyframe index's ORB
(``tracker.keyframe_index``) at the octave at which the point looks as large as when it was described (a point
seen from 1.44x farther is matched by its descriptor taken at octave 2 of its keyframe; one seen from closer by the
frame's descriptor at the octave that shrinks it back). A point is looked for only where it looks as it did in the
keyframe whose descriptor it carries (``in_image``: in front and inside the image; ``seen_alike``: from a similar
distance and direction).

Frames: ``cam_from_world`` (4, 4) takes world points (map units) into the camera (x right, y down, z forward);
pixels are undistorted. What a match means (``classify_matches``): a search corner becomes a track with the point's
id (the point is *found again*); a candidate track (not a map point yet) takes it too (the candidate was the point,
made again); a map point tracked within ``merge_radius_px`` of the projection is a *duplicate* of the older point
and is merged into it (the tracker follows the older id from then on; the mapper ties the two in its graph).
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from slamscale.errors import InvalidInputError
from slamscale.geometry import camera_centres, transform_points, transform_points_each
from tracker.features import box_around, exclusion_mask
from tracker.matching import nearest_descriptor, one_to_one, pairs_within


class SearchMatcher(enum.Enum):
    """How a map point is recognised near its projection."""

    ORB = "orb"  # its upright ORB descriptor against the search corners' (within the view gates below)
    PATCH = "patch"  # its keyframe patch warped into the frame, by correlation at every pixel (tracker.patch_search)


@dataclass(frozen=True)
class MapSearchConfig:
    """enabled: search after every keyframe; radius_px: around each projection (the keyframe's pose is a PnP estimate:
    a few pixels); max_hamming: of ORB's 256 bits (stricter than re-localisation's: the search has no ratio test);
    merge_duplicates: merge duplicates (below); off by default: on the rendered sessions merging added no views per
    point (12.72 against 12.74 on the 30 s session) and, even with the 3D check, moved that session's final scale
    error with a reading at every refocus from -0.7 to +2.5 %;
    merge_radius_px: a tracked map point this close to an older point's projection, with a matching descriptor, is
    a duplicate of it if the two are also within ``max_merge_distance_ratio`` of its depth of each other in 3D (on
    the rendered long sessions a merge without this check, of points a pixel apart in the image but apart in
    depth, drove the scale drift of two of six runs from 0.33 to 1.6 and 0.56 to 2.1 %/m); max_depth_ratio: the
    point's depth now against its depth in the keyframe of its descriptor, either way (beyond it, even the nearest
    ORB octave is more than ~1.2x off the scale it was computed at); scale_levels: ORB octaves (factor 1.2) each
    point's descriptor is kept at and the frame is described at, so that a point seen from up to
    1.2 ** (scale_levels - 1) times farther or closer is matched at its own scale (``octave_shift``,
    ``match_at_octaves``); max_view_angle_deg: the angle between the rays to the point from the two cameras;
    border_px: ORB's patch must fit in the image;
    max_points: points searched for per keyframe at most (spread over an 8 x 6 grid, the oldest first in each cell:
    they tie the keyframe to the oldest part of the map; the cost of a keyframe stays bounded as the map grows);
    search_corners / search_quality / search_min_distance_px: the dense corners the points are searched among
    (cv2.goodFeaturesToTrack at full resolution in discs around the projections), kept ``search_min_distance_px``
    from the tracks;
    cull_after_searches / cull_min_found_ratio: a point searched for at least this many times and found less than
    this fraction of them is removed from the map (PTAM's bad-point rule: occluded, or a bad point);
    bands: the search after a keyframe is spread over the next ``bands`` tracked frames, each searching the points
    that project into one vertical band of the image (``image_band``; its corners are detected in that band only),
    the bands taken in turn across keyframes: no frame pays for the whole search (on the rendered
    60 s session a frame with the whole search took ~36 ms, the others ~12 ms); max_points is shared between them;
    reserve_unfound: where a visible point was not found, the next keyframe starts no new candidate (the map
    already has a point there: it is either found later or culled by the rule before). Off by default: it made ~7 %
    fewer points but left the map too sparse for the Metre's support (3 points within 25 px) on a 3 s session.
    matcher: ``SearchMatcher.ORB`` or ``PATCH`` (PTAM's warped patches, ``tracker.patch_search``: ``patch_px`` the
    side of the compared patch, ``stored_patch_px`` of the one each point keeps; ``min_ncc``, ``min_margin``,
    ``min_contrast`` of ``search_patches``); with the patch matcher the view gates above still apply (give them
    wider limits: the warp follows the change of view)."""

    # opt in (README): on 60 s sessions the drift halved in 5 of 10 runs and worsened in 3; with ORB the 300 s p95 is
    # over 25 ms in parallel mode; with patches KITTI b is 0.54 % of its path (0.40 without)
    enabled: bool = False
    radius_px: float = 6.0
    max_hamming: int = 50
    merge_duplicates: bool = False
    merge_radius_px: float = 2.0
    max_merge_distance_ratio: float = 0.02
    max_depth_ratio: float = 1.75
    max_view_angle_deg: float = 30.0
    border_px: float = 16.0
    max_points: int = 400
    search_corners: int = 1500
    search_quality: float = 0.001
    search_min_distance_px: float = 4.0
    cull_after_searches: int = 10
    cull_min_found_ratio: float = 0.1
    reserve_unfound: bool = False
    scale_levels: int = 3
    bands: int = 3
    matcher: SearchMatcher = SearchMatcher.ORB
    patch_px: int = 8
    stored_patch_px: int = 20
    min_ncc: float = 0.8
    min_margin: float = 0.05
    min_contrast: float = 4.0

    def __post_init__(self) -> None:
        for name in ("radius_px", "merge_radius_px", "border_px", "search_min_distance_px"):
            if not float(getattr(self, name)) > 0:
                raise InvalidInputError(f"MapSearchConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if float(self.merge_radius_px) > float(self.radius_px):
            raise InvalidInputError(f"MapSearchConfig.merge_radius_px ({self.merge_radius_px}) must not exceed "
                                    f"radius_px ({self.radius_px})")
        if not float(self.max_merge_distance_ratio) >= 0.0:
            raise InvalidInputError(f"MapSearchConfig.max_merge_distance_ratio must be >= 0, got "
                                    f"{self.max_merge_distance_ratio!r}")
        if not float(self.max_depth_ratio) >= 1.0:
            raise InvalidInputError(f"MapSearchConfig.max_depth_ratio must be >= 1, got {self.max_depth_ratio!r}")
        if not 0.0 < float(self.max_view_angle_deg) <= 90.0:
            raise InvalidInputError(f"MapSearchConfig.max_view_angle_deg must be in (0, 90], got "
                                    f"{self.max_view_angle_deg!r}")
        if isinstance(self.bands, bool) or not isinstance(self.bands, int) or self.bands < 1:
            raise InvalidInputError(f"MapSearchConfig.bands must be an integer >= 1, got {self.bands!r}")
        if int(self.scale_levels) < 1:
            raise InvalidInputError(f"MapSearchConfig.scale_levels must be >= 1, got {self.scale_levels!r}")
        if int(self.max_points) < 1:
            raise InvalidInputError(f"MapSearchConfig.max_points must be >= 1, got {self.max_points!r}")
        if int(self.cull_after_searches) < 1 or not 0.0 <= float(self.cull_min_found_ratio) <= 1.0:
            raise InvalidInputError(f"MapSearchConfig.cull_after_searches must be >= 1 and cull_min_found_ratio in "
                                    f"[0, 1], got {self.cull_after_searches!r}, {self.cull_min_found_ratio!r}")
        if int(self.search_corners) < 0 or not 0.0 < float(self.search_quality) < 1.0:
            raise InvalidInputError(f"MapSearchConfig.search_corners must be >= 0 and search_quality in (0, 1), got "
                                    f"{self.search_corners!r}, {self.search_quality!r}")
        if not isinstance(self.matcher, SearchMatcher):
            raise InvalidInputError(f"MapSearchConfig.matcher must be a SearchMatcher, got {self.matcher!r}")
        if int(self.patch_px) < 3 or int(self.stored_patch_px) < int(self.patch_px):
            raise InvalidInputError(f"MapSearchConfig.patch_px must be >= 3 and stored_patch_px >= patch_px, got "
                                    f"{self.patch_px!r}, {self.stored_patch_px!r}")
        if not -1.0 <= float(self.min_ncc) <= 1.0 or not float(self.min_margin) >= 0 \
                or not float(self.min_contrast) >= 0:
            raise InvalidInputError(f"MapSearchConfig.min_ncc must be in [-1, 1], min_margin and min_contrast >= 0, "
                                    f"got {self.min_ncc!r}, {self.min_margin!r}, {self.min_contrast!r}")
        if not 0 < int(self.max_hamming) <= 256:
            raise InvalidInputError(f"MapSearchConfig.max_hamming must be in 1..256, got {self.max_hamming!r}")


def image_band(px: np.ndarray, band: int, bands: int, width: int) -> np.ndarray:
    """(N,) bool: the (N, 2) pixels in vertical band ``band`` of ``bands`` equal bands of an image ``width`` wide
    (each pixel is in exactly one band; those left or right of the image in the first or the last)."""
    px = np.asarray(px, np.float64).reshape(-1, 2)
    which = np.clip(np.floor(px[:, 0] * int(bands) / float(width)), 0, int(bands) - 1)
    return which == int(band)


def search_corners(image: np.ndarray, exclude_px: np.ndarray, near_px: np.ndarray,
                   config: MapSearchConfig) -> np.ndarray:
    """(N, 2) dense corners of a (H, W) uint8 frame to search the map's points among: Shi-Tomasi corners at full
    resolution with the detector's 5 px block, only inside discs of ``radius_px`` + 1 around the projections
    ``near_px`` (M, 2) (so that the ``search_corners`` budget is spent where points are looked for), at whole
    pixels (``refine_corners`` refines those a point is found at), at least ``search_min_distance_px`` from
    ``exclude_px`` (the tracks) and ``border_px`` from the border. (Half resolution, over the whole frame, found a
    corner with a matching descriptor within 6 px for 28 % of the points searched for, this 45 %: the
    half-resolution corners sit a pixel or two off the full-resolution corner the point was made at.) The corner
    measure is computed over the whole image it is given, mask or not: it is given the box around the discs only
    (one band of the image, ``image_band``, is a third of it), so the quality threshold is relative to the best
    corner within the discs."""
    near_px = np.asarray(near_px, np.float64).reshape(-1, 2)
    if int(config.search_corners) == 0 or len(near_px) == 0:
        return np.zeros((0, 2))
    h, w = image.shape[:2]
    r = int(np.ceil(config.radius_px)) + 1
    reach = r + 3  # the discs, and the measure's 5 px block and 3 px Sobel around them
    x0, y0, x1, y1 = box_around(near_px, reach, (w, h))
    exclude = np.asarray(exclude_px, np.float64).reshape(-1, 2) - (x0, y0)
    d = float(config.search_min_distance_px)
    exclude = exclude[np.all((exclude >= -d - 1) & (exclude <= (x1 - x0 + d, y1 - y0 + d)), axis=1)]
    mask = exclusion_mask((y1 - y0, x1 - x0), exclude, d, 0)
    b = int(np.ceil(config.border_px))
    mask[:, : max(0, b - x0)] = 0
    mask[: max(0, b - y0)] = 0
    mask[:, max(0, w - b - x0):] = 0
    mask[max(0, h - b - y0):] = 0
    windows = np.zeros_like(mask)
    for x, y in (np.rint(near_px).astype(np.int64) - (x0, y0)).tolist():
        cv2.circle(windows, (x, y), r, 255, -1)
    corners = cv2.goodFeaturesToTrack(np.ascontiguousarray(image[y0:y1, x0:x1]), int(config.search_corners),
                                      float(config.search_quality), d, mask=cv2.bitwise_and(mask, windows),
                                      blockSize=5)
    if corners is None:
        return np.zeros((0, 2))
    return corners.reshape(-1, 2).astype(np.float64) + (x0, y0)


def refine_corners(image: np.ndarray, px: np.ndarray) -> np.ndarray:
    """(N, 2) sub-pixel positions of the (N, 2) corners of ``search_corners`` (as the detector's): only the corners
    a point was found at are refined (the search matches at whole pixels, as ORB describes them)."""
    px = np.asarray(px, np.float64).reshape(-1, 2)
    if len(px) == 0:
        return px
    refined = cv2.cornerSubPix(image, px.astype(np.float32).reshape(-1, 1, 2), (3, 3), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 10, 0.05))
    return np.asarray(refined, np.float64).reshape(-1, 2)


def spread(px: np.ndarray, n: int, size: tuple[int, int], cols: int = 8, rows: int = 6) -> np.ndarray:
    """Sorted indices of at most ``n`` of the (N, 2) pixels, taken round-robin over a cols x rows grid of the
    (width, height) image, lowest index first within a cell."""
    px = np.asarray(px, np.float64).reshape(-1, 2)
    if len(px) <= n:
        return np.arange(len(px))
    w, h = size
    cell = (np.clip((px[:, 1] * rows / h).astype(int), 0, rows - 1) * cols
            + np.clip((px[:, 0] * cols / w).astype(int), 0, cols - 1))
    order = np.lexsort((np.arange(len(px)), cell))
    sorted_cells = cell[order]
    rank = np.arange(len(px)) - np.searchsorted(sorted_cells, sorted_cells, side="left")
    return np.sort(order[np.lexsort((sorted_cells, rank))][:n])


def in_image(cam_from_world: np.ndarray, points_world: np.ndarray, K: np.ndarray, size: tuple[int, int],
             border_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(mask (N,), projected pixels (M, 2) of the kept points): the (N, 3) points in front of the camera and
    projected at least ``border_px`` inside the (width, height) image (``cam_from_world`` (4, 4), or (N, 4, 4): a
    camera per point)."""
    X = np.asarray(points_world, np.float64).reshape(-1, 3)
    pc = transform_points_each(cam_from_world, X)
    z = pc[:, 2]
    keep = np.isfinite(pc).all(axis=1) & (z > 1e-9)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc @ np.asarray(K, np.float64).T)[:, :2] / z[:, None]
    w, h = size
    b = float(border_px)
    keep &= (uv[:, 0] >= b) & (uv[:, 0] < w - b) & (uv[:, 1] >= b) & (uv[:, 1] < h - b)
    return keep, uv[keep]


def seen_alike(cam_from_world: np.ndarray, points_world: np.ndarray, described_from_world: np.ndarray,
               config) -> np.ndarray:
    """(N,) bool: each point is seen from the camera as from the keyframe its descriptor comes from
    (``described_from_world`` (N, 4, 4), NaN: none): in front of both, depth ratio within ``max_depth_ratio``, rays
    within ``max_view_angle_deg`` (``config``: a ``MapSearchConfig``, or ``tracker.refind.RefindConfig``: the
    mapper's re-find applies the same gates; ``cam_from_world`` (4, 4), or (N, 4, 4): a camera per point)."""
    X = np.asarray(points_world, np.float64).reshape(-1, 3)
    described = np.asarray(described_from_world, np.float64).reshape(-1, 4, 4)
    ok = np.isfinite(described[:, 3, 3])
    z_now = transform_points_each(cam_from_world, X)[:, 2]
    with np.errstate(invalid="ignore"):
        z_then = np.einsum("nij,nj->ni", described[:, :3, :3], X)[:, 2] + described[:, 2, 3]
        ratio = z_now / np.where(z_then > 0, z_then, np.nan)
        ok &= (z_then > 0) & (ratio <= config.max_depth_ratio) & (ratio >= 1.0 / config.max_depth_ratio)
        now = np.asarray(cam_from_world, np.float64)
        ray_now = X - (camera_centres(now[None])[0] if now.ndim == 2 else camera_centres(now))
        ray_then = X - camera_centres(np.where(np.isfinite(described), described, 0.0))
        cos = np.sum(ray_now * ray_then, axis=1) / np.maximum(
            np.linalg.norm(ray_now, axis=1) * np.linalg.norm(ray_then, axis=1), 1e-300)
    return ok & (cos >= np.cos(np.radians(config.max_view_angle_deg)))


def octave_shift(cam_from_world: np.ndarray, points_world: np.ndarray, described_from_world: np.ndarray,
                 levels: int, scale: float) -> np.ndarray:
    """(N,) int: how many ORB octaves (factor ``scale``) larger each point looks now than in the keyframe its
    descriptor comes from (its depth then over its depth now), rounded and clipped to +-(levels - 1). A positive
    shift is matched by describing the frame at that octave against the point's octave-0 descriptor; a negative one
    by the point's descriptor at octave -shift against the frame's octave 0."""
    X = np.asarray(points_world, np.float64).reshape(-1, 3)
    described = np.asarray(described_from_world, np.float64).reshape(-1, 4, 4)
    z_now = transform_points(cam_from_world, X)[:, 2]
    z_then = np.einsum("nij,nj->ni", described[:, :3, :3], X)[:, 2] + described[:, 2, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        shift = np.rint(np.log(z_then / z_now) / np.log(float(scale)))
    shift = np.where(np.isfinite(shift), shift, 0.0)
    return np.clip(shift, -(int(levels) - 1), int(levels) - 1).astype(np.int64)


def match_at_octaves(projected_px: np.ndarray, point_descriptors: np.ndarray, shift: np.ndarray,
                     frame_px: np.ndarray, describe, radius_px: float,
                     max_hamming: int) -> tuple[np.ndarray, np.ndarray]:
    """Guided matching across scales: point k (projected at ``projected_px[k]``, descriptors (K, L, 32) at L
    octaves, ``shift[k]`` from ``octave_shift``) takes the frame feature within ``radius_px`` nearest in Hamming
    distance (at most ``max_hamming``), its descriptor at octave max(-shift, 0) against the frame's at octave
    max(shift, 0); ``describe(px (M, 2), octave)`` gives (rows of px it described, their (R, 32) descriptors). A
    feature claimed by two points goes to neither. Returns (rows into the points, rows into ``frame_px``)."""
    shift = np.asarray(shift, np.int64)
    frame_px = np.asarray(frame_px, np.float64).reshape(-1, 2)
    if len(shift) == 0 or len(frame_px) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    query = np.asarray(point_descriptors)[np.arange(len(shift)), np.maximum(-shift, 0)]
    point, feature = pairs_within(projected_px, frame_px, radius_px)
    frame_octave = np.maximum(shift, 0)[point]
    rows, cols = [], []
    for octave in np.unique(frame_octave).tolist():
        pairs = frame_octave == octave
        features, pair_feature = np.unique(feature[pairs], return_inverse=True)
        described, desc = describe(frame_px[features], octave)
        row_of = np.full(len(features), -1)
        row_of[described] = np.arange(len(described))
        ok = row_of[pair_feature] >= 0
        p, f, d = point[pairs][ok], features[pair_feature[ok]], desc[row_of[pair_feature[ok]]]
        r, c = nearest_descriptor(p, f, np.unpackbits(d ^ query[p], axis=1).sum(axis=1), max_hamming)
        rows.append(r)
        cols.append(c)
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return one_to_one(np.concatenate(rows).tolist(), np.concatenate(cols).tolist())


@dataclass(frozen=True, eq=False)
class SearchMatches:
    """What the search found, in the keyframe's feature order (its live tracks, then the search corners).

    track_ids (T,): the tracks' ids after the search (a candidate found to be an old point, or a duplicate map
    point, now carries the old point's id); search_rows (F,) / search_ids (F,): the search corners (rows among them)
    where a point was found, and its id; merged (M, 2) int64: (duplicate, kept) point ids; n_found: points found
    again (on candidates and search corners)."""

    track_ids: np.ndarray
    search_rows: np.ndarray
    search_ids: np.ndarray
    merged: np.ndarray
    n_found: int


def classify_matches(point_ids: np.ndarray, projected_px: np.ndarray, match_rows: np.ndarray,
                     match_cols: np.ndarray, track_ids: np.ndarray, track_is_point: np.ndarray,
                     track_px: np.ndarray, merge_radius_px: float,
                     same_point: Callable[[int, int], bool] | None = None) -> SearchMatches:
    """Turn (point row, feature col) matches into id changes. Features 0..T-1 are the live tracks (ids
    ``track_ids``, ``track_is_point`` says which are map points, pixels ``track_px``), T.. the search corners.
    ``same_point(track col, point row)``: whether a tracked map point matched to a point close to its projection is
    where that point is in 3D too (it is merged only then; default: always)."""
    tids = np.asarray(track_ids, np.int64).copy()
    n_tracks = len(tids)
    search_rows: list[int] = []
    search_ids: list[int] = []
    merged: list[tuple[int, int]] = []
    found = 0
    for r, c in zip(np.asarray(match_rows).tolist(), np.asarray(match_cols).tolist()):
        pid = int(point_ids[r])
        if c >= n_tracks:
            search_rows.append(c - n_tracks)
            search_ids.append(pid)
            found += 1
        elif not track_is_point[c]:
            tids[c] = pid
            found += 1
        elif (np.linalg.norm(np.asarray(track_px[c]) - projected_px[r]) <= merge_radius_px and tids[c] != pid
              and (same_point is None or same_point(c, r))):
            merged.append((int(tids[c]), pid))
            tids[c] = pid
    return SearchMatches(tids, np.asarray(search_rows, np.int64), np.asarray(search_ids, np.int64),
                         np.asarray(merged, np.int64).reshape(-1, 2), found)
