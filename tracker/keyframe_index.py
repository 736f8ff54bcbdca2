"""Every keyframe of a map, indexed for re-localisation (and, later, loop closure): PTAM 2's small blurry images to
pick the keyframes that look like a frame, and ORB descriptors of each keyframe's map-point observations to match it.

A keyframe is added once, when the tracker makes it: its thumbnail (the image shrunk to ``thumbnail_px``, Gaussian
blurred, zero mean, as float32) and the ORB descriptors (opencv-contrib's ORB, computed at the tracked pixels of its
map points, upright: a hand-held AR camera rolls little, and the tracked corners have no ORB orientation (oriented
ORB, with the intensity-centroid angle computed at the corners, found half as many of the map search's points on
the rendered long session as upright); points within ``orb_edge_px`` of the border are left out) with their point
ids. Memory is about thumbnail (4.8 kB) + 40 bytes per observation per keyframe: ~15 MB for a 300 s session's ~1300
keyframes.

``candidates(image)`` ranks keyframes by the sum of squared differences of the zero-mean thumbnails (PTAM 2);
``match(keyframe_id, frame)`` pairs its descriptors with a frame's (``frame_features``: ORB descriptors at the frame's
corners from the tracker's own detector; Lowe's ratio test, a Hamming limit), giving map-point ids and frame pixels
for a PnP. Each map point also keeps the descriptor of its latest keyframe observation, at ``point_levels`` ORB
octaves, and that keyframe (``point_descriptors``), for the search of the map's points by projection
(``tracker.map_search``). Nothing here knows poses: the caller checks the geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from slamscale.errors import InvalidInputError
from tracker.features import box_around
from tracker.id_arrays import IdArray, IdRows
from tracker.matching import nearest_descriptor, one_to_one, pairs_within
from tracker.patch_search import patch_at


@dataclass(frozen=True)
class KeyframeIndexConfig:
    thumbnail_px: tuple[int, int] = (40, 30)  # (width, height), PTAM 2's size
    thumbnail_blur_sigma: float = 2.5  # pixels of the thumbnail
    orb_patch_px: int = 31
    # no descriptor closer to the border than this: the upright pattern reaches 15 px from its centre, ORB's 7 x 7
    # blur 3 more (ORB's default, the patch size, left 21 % of a 640 x 480 frame undescribed)
    orb_edge_px: int = 19
    max_hamming: int = 64  # of 256 bits
    ratio: float = 0.8  # best / second-best Hamming distance
    candidates: int = 3  # keyframes whose matches are pooled per frame while lost
    search_radius_px: float = 10.0  # the guided search around the points projected with a first pose

    def __post_init__(self) -> None:
        w, h = self.thumbnail_px
        if int(w) < 4 or int(h) < 4:
            raise InvalidInputError(f"KeyframeIndexConfig.thumbnail_px must be at least (4, 4), got {self.thumbnail_px}")
        if not 0.0 < float(self.ratio) <= 1.0:
            raise InvalidInputError(f"KeyframeIndexConfig.ratio must be in (0, 1], got {self.ratio!r}")
        if not float(self.search_radius_px) > 0:
            raise InvalidInputError(f"KeyframeIndexConfig.search_radius_px must be > 0, got {self.search_radius_px!r}")
        if int(self.orb_edge_px) < int(self.orb_patch_px) // 2 + 3:
            raise InvalidInputError(f"KeyframeIndexConfig.orb_edge_px must be at least orb_patch_px // 2 + 3 (ORB's "
                                    f"pattern and blur), got {self.orb_edge_px!r}")
        for name in ("candidates", "max_hamming", "orb_patch_px"):
            if int(getattr(self, name)) < 1:
                raise InvalidInputError(f"KeyframeIndexConfig.{name} must be >= 1, got {getattr(self, name)!r}")


@dataclass(frozen=True, eq=False)
class FrameFeatures:
    """ORB features of a frame: pixels (N, 2) float64 and descriptors (N, 32) uint8."""

    px: np.ndarray
    descriptors: np.ndarray


@dataclass(frozen=True, eq=False)
class _Entry:
    thumbnail: np.ndarray  # (h, w) float32, zero mean
    point_ids: np.ndarray  # (M,) int64
    descriptors: np.ndarray  # (M, 32) uint8


def match_by_projection(projected_px: np.ndarray, descriptors: np.ndarray, frame_px: np.ndarray,
                        frame_descriptors: np.ndarray, radius_px: float, max_hamming: int) -> tuple[np.ndarray, np.ndarray]:
    """Guided matching: each of K points projected at ``projected_px`` (K, 2) with ``descriptors`` (K, 32) takes the
    frame feature within ``radius_px`` whose descriptor is nearest in Hamming distance (at most ``max_hamming``); a
    feature claimed by two points goes to neither. Returns (rows into the points, rows into the frame features)."""
    point, feature = pairs_within(projected_px, frame_px, radius_px)
    if len(point) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    dist = np.unpackbits(frame_descriptors[feature] ^ descriptors[point], axis=1).sum(axis=1)
    return one_to_one(*(a.tolist() for a in nearest_descriptor(point, feature, dist, max_hamming)))


ORB_SCALE = 1.2  # OpenCV ORB's default scale factor between octaves (the index's ORB keeps it)


def thumbnail(image: np.ndarray, config: KeyframeIndexConfig = KeyframeIndexConfig()) -> np.ndarray:
    """PTAM 2's small blurry image of a (H, W) uint8 frame: (h, w) float32, zero mean."""
    small = cv2.resize(image, tuple(int(v) for v in config.thumbnail_px), interpolation=cv2.INTER_AREA)
    blurred = cv2.GaussianBlur(small.astype(np.float32), (0, 0), float(config.thumbnail_blur_sigma))
    return blurred - np.float32(blurred.mean())


class KeyframeIndex:
    """The keyframes of one map (ids as the tracker's map gives them)."""

    def __init__(self, config: KeyframeIndexConfig = KeyframeIndexConfig(), point_levels: int = 1,
                 point_patch_px: int = 0) -> None:
        """point_levels: each map point keeps its latest descriptor at this many ORB octaves (scale factor
        ``ORB_SCALE``: octave l describes the keyframe shrunk by ORB_SCALE ** l), so that the map search can match a
        point seen from farther away than then; point_patch_px: and, if > 0, the patch of that side around it in
        the same keyframe (``tracker.patch_search``; point_patch_px ** 2 bytes per point)."""
        if int(point_levels) < 1:
            raise InvalidInputError(f"KeyframeIndex point_levels must be >= 1, got {point_levels!r}")
        if int(point_patch_px) < 0:
            raise InvalidInputError(f"KeyframeIndex point_patch_px must be >= 0, got {point_patch_px!r}")
        self.config = config
        self.point_levels = int(point_levels)
        self._orb = cv2.ORB_create(patchSize=int(config.orb_patch_px), edgeThreshold=int(config.orb_edge_px))
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._entries: dict[int, _Entry] = {}
        self._ids: list[int] = []
        self._stacked: np.ndarray | None = None  # the thumbnails as one (K, h, w) array, rebuilt after adds
        # of the latest keyframe observation, at each octave
        self._point_descriptor = IdArray((self.point_levels, 32), fill=0, dtype=np.uint8)
        self._point_keyframe = IdArray((), fill=-1, dtype=np.int64)  # that keyframe (-1: never described)
        self.point_patch_px = int(point_patch_px)
        self._point_patch = IdRows((self.point_patch_px,) * 2) if point_patch_px else None  # only map points'

    def __len__(self) -> int:
        return len(self._entries)

    def add(self, keyframe_id: int, image: np.ndarray, point_ids: np.ndarray, points_px: np.ndarray) -> None:
        """Index keyframe ``keyframe_id``: its (H, W) uint8 image, the map points it tracks and their pixels."""
        ids = np.asarray(point_ids, np.int64).reshape(-1)
        rows, desc = self.describe_levels(image, points_px, self.point_levels)
        self._entries[int(keyframe_id)] = _Entry(thumbnail(image, self.config), ids[rows], desc[:, 0])
        self._ids.append(int(keyframe_id))
        self._stacked = None
        self._point_descriptor.set(ids[rows], desc)
        self._point_keyframe.set(ids[rows], int(keyframe_id))
        if self._point_patch is not None:
            px = np.asarray(points_px, np.float64).reshape(-1, 2)[rows]
            self._point_patch.set(ids[rows], patch_at(image, px, self.point_patch_px))

    def point_descriptors(self, point_ids) -> tuple[np.ndarray, np.ndarray]:
        """(descriptors (N, point_levels, 32) uint8, keyframe ids (N,)) of the points' latest keyframe
        observations, octave 0 first; keyframe -1 (and zero descriptors) for a point no keyframe has described."""
        return self._point_descriptor.get(point_ids), self._point_keyframe.get(point_ids)

    def point_patches(self, point_ids) -> np.ndarray:
        """(N, point_patch_px, point_patch_px) uint8: each point's patch in the keyframe of ``point_descriptors``
        (zeros for a point no keyframe has described)."""
        if self._point_patch is None:
            raise InvalidInputError("this KeyframeIndex keeps no point patches (point_patch_px = 0)")
        return self._point_patch.get(point_ids)

    def describe(self, image: np.ndarray, points_px: np.ndarray, octave: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(rows of ``points_px`` (N, 2) that ORB could describe, their (K, 32) uint8 descriptors), upright, at ORB
        octave ``octave`` (the image shrunk by ORB_SCALE ** octave). At octave 0 ORB is given only the part of the
        image around the points (its pyramid and blur cost as much as the image is large; the descriptors are the
        same: every pixel they read is inside it)."""
        px = np.asarray(points_px, np.float64).reshape(-1, 2)
        x0 = y0 = 0
        if int(octave) == 0 and len(px):
            h, w = image.shape[:2]
            x0, y0, x1, y1 = box_around(px, int(self.config.orb_edge_px) + 2, (w, h))
            image = image[y0:y1, x0:x1]
        rows, desc = self.describe_levels(image, px - (x0, y0), 1, first_octave=octave)
        return rows, desc[:, 0]

    def describe_levels(self, image: np.ndarray, points_px: np.ndarray, levels: int,
                        first_octave: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(rows of ``points_px`` (N, 2) that ORB could describe, their (K, levels, 32) uint8 descriptors at the
        octaves first_octave .. first_octave + levels - 1), upright, in one ORB call."""
        px = np.asarray(points_px, np.float64).reshape(-1, 2)
        size = float(self.config.orb_patch_px)
        # ORB drops keypoints within its edge threshold of the border: leave them out first, so that the rows of
        # the descriptors are known without a class id per keypoint
        # (ORB tests the rounded float32 pixel: with the 19 px edge, 18.99 stays and 620.99 goes in a 640 px row)
        h, w = image.shape[:2]
        edge = int(self.config.orb_edge_px)
        px32 = px.astype(np.float32)
        r = np.rint(px32)
        rows = np.flatnonzero((r[:, 0] >= edge) & (r[:, 0] < w - edge) & (r[:, 1] >= edge) & (r[:, 1] < h - edge))
        if len(rows) == 0:
            return np.zeros(0, np.int64), np.zeros((0, int(levels), 32), np.uint8)
        octaves = range(int(first_octave), int(first_octave) + int(levels))
        # ORB takes each keypoint's octave from the keypoint and returns them grouped by octave, in order
        keypoints = [k for o in octaves for k in cv2.KeyPoint.convert(px32[rows], size, 0.0, o)]
        kept, desc = self._orb.compute(image, keypoints)
        if desc is None or len(kept) != len(keypoints):
            return self._describe_each(image, px, octaves)
        return rows.astype(np.int64), desc.reshape(len(octaves), len(rows), 32).transpose(1, 0, 2)

    def _describe_each(self, image: np.ndarray, px: np.ndarray, octaves: range) -> tuple[np.ndarray, np.ndarray]:
        size = float(self.config.orb_patch_px)
        found = []
        for o in octaves:
            keypoints = [cv2.KeyPoint(x, y, size, 0.0, 0, o, k) for k, (x, y) in enumerate(px.tolist())]
            kept, desc = self._orb.compute(image, keypoints) if keypoints else ((), None)
            if desc is None or not kept:
                return np.zeros(0, np.int64), np.zeros((0, len(octaves), 32), np.uint8)
            found.append(dict(zip((k.class_id for k in kept), desc)))
        rows = sorted(set.intersection(*(set(f) for f in found)))
        desc = np.array([[f[r] for f in found] for r in rows], np.uint8).reshape(len(rows), len(octaves), 32)
        return np.array(rows, dtype=np.int64), desc

    def candidates(self, image: np.ndarray, n: int | None = None) -> list[int]:
        """The ``n`` (default ``config.candidates``) keyframe ids whose thumbnails are closest to the frame's."""
        if not self._ids:
            return []
        n = int(self.config.candidates if n is None else n)
        if self._stacked is None:
            self._stacked = np.stack([self._entries[k].thumbnail for k in self._ids])
        ssd = np.sum((self._stacked - thumbnail(image, self.config)) ** 2, axis=(1, 2))
        best = np.argsort(ssd, kind="stable")[:n]
        return [self._ids[i] for i in best]

    def frame_features(self, image: np.ndarray, corners_px: np.ndarray) -> FrameFeatures:
        """ORB descriptors of a frame at its (N, 2) corners (the tracker's own detector, as at the keyframes: the
        same corners come back, which ORB's FAST keypoints often miss)."""
        rows, desc = self.describe(image, corners_px)
        return FrameFeatures(np.asarray(corners_px, np.float64).reshape(-1, 2)[rows], desc)

    def match(self, keyframe_id: int, frame: FrameFeatures) -> tuple[np.ndarray, np.ndarray]:
        """(point ids (K,), frame pixels (K, 2)) of the keyframe's observations matched in ``frame``: each
        observation's best frame feature within ``max_hamming`` and clearly better than its second best; a frame
        feature claimed by two observations is dropped for both."""
        entry = self._entries[int(keyframe_id)]
        if len(entry.descriptors) == 0 or len(frame.descriptors) < 2:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        pairs = self._matcher.knnMatch(entry.descriptors, frame.descriptors, k=2)
        rows, cols = [], []
        for m in pairs:
            if len(m) == 2 and m[0].distance <= self.config.max_hamming and \
                    m[0].distance < self.config.ratio * m[1].distance:
                rows.append(m[0].queryIdx)
                cols.append(m[0].trainIdx)
        rows, cols = one_to_one(rows, cols)
        return entry.point_ids[rows], frame.px[cols]

    def observations(self, keyframe_ids) -> tuple[np.ndarray, np.ndarray]:
        """(point ids (K,), descriptors (K, 32)) of these keyframes' observations, one per point (the first)."""
        entries = [self._entries[int(k)] for k in keyframe_ids]
        if not entries:
            return np.zeros(0, np.int64), np.zeros((0, 32), np.uint8)
        ids = np.concatenate([e.point_ids for e in entries])
        desc = np.concatenate([e.descriptors for e in entries])
        ids, first = np.unique(ids, return_index=True)
        return ids, desc[first]

    def match_projected(self, point_ids: np.ndarray, descriptors: np.ndarray, projected_px: np.ndarray,
                        frame: FrameFeatures) -> tuple[np.ndarray, np.ndarray]:
        """Guided matching: each point (projected at ``projected_px`` (K, 2) by a pose estimate) takes the frame
        corner within ``search_radius_px`` with the smallest Hamming distance (at most ``max_hamming``); a corner
        claimed by two points goes to neither. Returns (point ids, frame pixels)."""
        rows, cols = match_by_projection(projected_px, descriptors, frame.px, frame.descriptors,
                                         self.config.search_radius_px, self.config.max_hamming)
        return np.asarray(point_ids, np.int64)[rows], frame.px[cols]
