"""The search of the map's points by projection at keyframes (tracker.map_search): which points are looked for,
how matches are classified, the tracker finding old points again (fewer points made, more views per point), and the
back ends taking a re-observed frozen point (anchored) and a merge (tied)."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from benchmarks.map_search_accuracy import PATCH, find_errors
from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError
from slamscale.sequences import read_session
from slamscale.session_sim import simulate_session
from tracker.features import exclusion_mask
from tracker.interfaces import KeyframeData, MapPointData
from tracker.local_mapping import LocalMappingConfig
from tracker.mapping_worker import MappingSpec, SynchronousMapping
from tracker.keyframe_index import ORB_SCALE, KeyframeIndex, KeyframeIndexConfig, match_by_projection
from tracker.map import TrackerMap
from tracker.map_search import (MapSearchConfig, classify_matches, image_band, in_image, match_at_octaves,
                                octave_shift, search_corners, seen_alike, spread)
from tracker.mapping import BatchMapper, BatchMapperConfig, IncrementalMapper, IncrementalMapperConfig, MapperConfig
from tracker.tracker import Tracker, TrackerConfig
from test_mapping import exploring_session

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
SIZE = (640, 480)


def _look_from(centre) -> np.ndarray:
    """cam_from_world of a camera at ``centre`` looking along +z (no rotation)."""
    T = np.eye(4)
    T[:3, 3] = -np.asarray(centre, float)
    return T


def test_points_in_view_and_seen_alike_are_searched_for():
    cam = _look_from([0, 0, 0])
    X = np.array([[0.0, 0.0, 1.0],     # straight ahead, described from the same place: kept
                  [0.0, 0.0, -1.0],    # behind
                  [5.0, 0.0, 1.0],     # outside the image
                  [0.0, 0.0, 1.0],     # described from twice as far: depth ratio 2 > 1.4
                  [0.0, 0.0, 1.0],     # described from 45 degrees aside: view angle > 30
                  [0.1, 0.05, 1.0]])   # never described (NaN pose)
    described = np.stack([_look_from([0, 0, 0]), _look_from([0, 0, 0]), _look_from([0, 0, 0]),
                          _look_from([0, 0, -1.0]), _look_from([1.0, 0, 0]), np.full((4, 4), np.nan)])
    inside, uv = in_image(cam, X, K, SIZE, 16.0)
    assert inside.tolist() == [True, False, False, True, True, True]
    np.testing.assert_allclose(uv[0], [320.0, 240.0])
    assert seen_alike(cam, X, described, MapSearchConfig()).tolist() == [True, False, True, False, False, False]
    wide = MapSearchConfig(max_depth_ratio=2.5, max_view_angle_deg=50)
    assert seen_alike(cam, X, described, wide)[[0, 3, 4, 5]].tolist() == [True, True, True, False]


def test_spread_takes_points_round_robin_over_the_grid_oldest_first():
    px = np.array([[10.0, 10.0], [12.0, 10.0], [14.0, 10.0], [630.0, 470.0], [631.0, 470.0]])
    assert spread(px, 2, SIZE).tolist() == [0, 3]
    assert spread(px, 3, SIZE).tolist() == [0, 1, 3]
    assert spread(px, 10, SIZE).tolist() == [0, 1, 2, 3, 4]


def test_match_by_projection_takes_the_nearest_descriptor_within_the_radius_one_to_one():
    rng = np.random.default_rng(0)
    desc = rng.integers(0, 256, (3, 32), dtype=np.uint8)
    frame_desc = np.stack([desc[0], desc[1] ^ 1, desc[2], desc[2]])  # point 2's descriptor twice (ambiguous)
    frame_px = np.array([[100.0, 100.0], [200.0, 200.0], [300.0, 300.0], [303.0, 300.0]])
    projected = np.array([[102.0, 101.0], [200.0, 230.0], [301.0, 300.0]])
    rows, cols = match_by_projection(projected, desc, frame_px, frame_desc, 6.0, 50)
    # point 0 found; point 1 projects 30 px away; point 2 takes the nearer descriptor tie by index (feature 2)
    assert dict(zip(rows.tolist(), cols.tolist())) == {0: 0, 2: 2}
    # two points claiming one feature: neither keeps it
    rows, cols = match_by_projection(np.array([[100.0, 100.0], [101.0, 100.0]]), np.stack([desc[0], desc[0]]),
                                     frame_px[:1], frame_desc[:1], 6.0, 50)
    assert len(rows) == 0
    # too far in Hamming distance
    rows, _ = match_by_projection(projected[:1], desc[:1], frame_px[:1], ~frame_desc[:1], 6.0, 50)
    assert len(rows) == 0


def test_classify_matches_finds_relabels_and_merges():
    track_ids = np.array([10, 11, 12])
    is_point = np.array([True, False, True])
    track_px = np.array([[50.0, 50.0], [60.0, 60.0], [70.0, 70.0]])
    point_ids = np.array([1, 2, 3, 4])
    projected = np.array([[50.5, 50.0], [60.0, 61.0], [75.0, 70.0], [90.0, 90.0]])
    # point 1 -> track 0 (a map point 0.5 px away: a duplicate), point 2 -> candidate track 1, point 3 -> map
    # point track 2 but 5 px away (another point: left alone), point 4 -> search corner 0
    found = classify_matches(point_ids, projected, np.array([0, 1, 2, 3]), np.array([0, 1, 2, 3]), track_ids,
                             is_point, track_px, 2.0)
    assert found.track_ids.tolist() == [1, 2, 12]
    assert found.merged.tolist() == [[10, 1]]
    assert found.search_rows.tolist() == [0] and found.search_ids.tolist() == [4]
    assert found.n_found == 2
    # the duplicate is elsewhere in 3D (same_point says no): not merged, the track keeps its own id
    apart = classify_matches(point_ids, projected, np.array([0, 1, 2, 3]), np.array([0, 1, 2, 3]), track_ids,
                             is_point, track_px, 2.0, same_point=lambda col, row: False)
    assert apart.track_ids.tolist() == [10, 2, 12] and len(apart.merged) == 0


@pytest.mark.parametrize("bad", [dict(radius_px=0), dict(merge_radius_px=8.0), dict(max_depth_ratio=0.9),
                                 dict(max_view_angle_deg=0), dict(max_hamming=0), dict(cull_after_searches=0),
                                 dict(search_quality=1.0), dict(max_points=0)])
def test_bad_search_config_is_refused(bad):
    with pytest.raises(InvalidInputError):
        MapSearchConfig(**bad)


def test_points_searched_and_seldom_found_are_culled():
    m = TrackerMap()
    ids = m.new_ids(3)
    m.set_points(ids, np.ones((3, 3)))
    for found in ([True, False, False], [True, False, True], [True, False, False]):
        assert len(m.record_search(ids, np.array(found), 4, 0.3)) == 0
    culled = m.record_search(ids, np.array([True, False, False]), 4, 0.3)
    assert culled.tolist() == [ids[1], ids[2]]  # 0 of 4 and 1 of 4 found
    assert m.is_point(ids).tolist() == [True, False, False]


def test_orb_description_keeps_the_rows_it_describes(monkeypatch):
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (480, 640), dtype=np.uint8)
    edge = KeyframeIndexConfig().orb_edge_px
    px = np.vstack([rng.uniform([0, 0], [640, 480], (500, 2)), [[edge, 100.0], [edge - 0.01, 100.0],
                                                                [640 - edge - 0.01, 50.0], [640 - edge - 1e-7, 60.0]]])
    index = KeyframeIndex(point_levels=3)
    rows, desc = index.describe_levels(image, px, 3)
    each_rows, each_desc = index._describe_each(image, px, range(3))
    np.testing.assert_array_equal(rows, each_rows)
    np.testing.assert_array_equal(desc, each_desc)
    assert desc.shape == (len(rows), 3, 32)
    np.testing.assert_array_equal(index.describe(image, px, octave=2)[1], desc[:, 2])
    # the border test agrees with ORB's (float32 pixels): no keypoint is dropped behind its back
    monkeypatch.setattr(KeyframeIndex, "_describe_each", lambda *a: pytest.fail("ORB dropped a keypoint"))
    index.describe(image, px)


def _texture(seed: int, size=(480, 640)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur((rng.random(size) * 255).astype(np.float32), (0, 0), 2.0).clip(0, 255).astype(np.uint8)


def test_orb_octaves_describe_the_image_shrunk():
    image = _texture(3)
    index = KeyframeIndex(point_levels=2)
    px = np.random.default_rng(4).uniform(60, 400, (200, 2))
    rows, desc = index.describe_levels(image, px, 2)
    small = cv2.resize(image, None, fx=1 / ORB_SCALE, fy=1 / ORB_SCALE, interpolation=cv2.INTER_AREA)
    small_rows, small_desc = index.describe(small, px[rows] / ORB_SCALE)
    same_scale = np.unpackbits(small_desc ^ desc[small_rows, 1], axis=1).sum(axis=1)
    other_scale = np.unpackbits(small_desc ^ desc[small_rows, 0], axis=1).sum(axis=1)
    assert np.median(same_scale) < 25 < np.median(other_scale)


def test_a_point_seen_from_farther_is_matched_at_its_octave():
    """A keyframe described a patch; the frame sees it 1.44x smaller (from 1.44x farther): only the point's octave-2
    descriptor matches the frame's octave 0; from 1.44x closer the frame's octave 2 matches the point's octave 0."""
    near = _texture(5, (960, 1280))
    far = cv2.resize(near, None, fx=1 / ORB_SCALE ** 2, fy=1 / ORB_SCALE ** 2, interpolation=cv2.INTER_AREA)
    index = KeyframeIndex(point_levels=3)
    pts_near = np.random.default_rng(6).uniform(200, 600, (80, 2))
    pts_far = pts_near / ORB_SCALE ** 2
    rows, point_desc = index.describe_levels(near, pts_near, 3)
    frame_px = pts_far[rows] + np.random.default_rng(7).normal(0, 0.3, (len(rows), 2))
    projected = pts_far[rows] + 2.0
    describe = lambda p, o: index.describe(far, p, o)
    cam = np.eye(4)
    X = np.column_stack([np.zeros((len(rows), 2)), np.full(len(rows), 1.44)])
    then = np.tile(np.eye(4), (len(rows), 1, 1))
    then[:, 2, 3] = 1.0 - 1.44  # the keyframe was 1.44x closer: depth 1.0 there, 1.44 now
    shift = octave_shift(cam, X, then, 3, ORB_SCALE)
    assert np.all(shift == -2)
    r, c = match_at_octaves(projected, point_desc, shift, frame_px, describe, 6.0, 50)
    assert len(r) >= 0.8 * len(rows) and np.array_equal(r, c)
    r0, _ = match_at_octaves(projected, point_desc, np.zeros_like(shift), frame_px, describe, 6.0, 50)
    assert len(r0) < 0.3 * len(rows)
    # the other way round: the keyframe saw the far image, the frame the near one
    rows_far, far_desc = index.describe_levels(far, pts_far, 3)
    inside = rows_far[np.all((pts_near[rows_far] > 40) & (pts_near[rows_far] < [1240, 920]), axis=1)]
    keep = np.isin(rows_far, inside)
    describe_near = lambda p, o: index.describe(near, p, o)
    r, c = match_at_octaves(pts_near[rows_far][keep] + 2.0, far_desc[keep], np.full(keep.sum(), 2),
                            pts_near[rows_far][keep], describe_near, 6.0, 50)
    assert len(r) >= 0.8 * keep.sum() and np.array_equal(r, c)


def test_search_corners_stay_near_the_projections_and_away_from_the_tracks():
    rng = np.random.default_rng(2)
    image = (rng.random((480, 640)) * 255).astype(np.uint8)
    near = np.array([[200.0, 200.0], [400.0, 300.0]])
    tracks = np.array([[200.0, 200.0]])
    corners = search_corners(image, tracks, near, MapSearchConfig())
    assert len(corners) > 0
    d_near = np.min(np.linalg.norm(corners[:, None] - near[None], axis=2), axis=1)
    assert np.all(d_near <= MapSearchConfig().radius_px + 4.0)
    assert np.all(np.linalg.norm(corners - tracks, axis=1) >= 1.0)
    assert len(search_corners(image, tracks, np.zeros((0, 2)), MapSearchConfig())) == 0


def test_octave_0_described_on_the_part_around_the_points_is_the_whole_image_description():
    image = _texture(8)
    index = KeyframeIndex(point_levels=1)
    px = np.random.default_rng(9).uniform([150, 100], [260, 220], (60, 2))
    px = np.vstack([px, [[KeyframeIndexConfig().orb_edge_px, 160.0]]])  # one at the image's edge
    rows, desc = index.describe(image, px)
    whole_rows, whole_desc = index.describe_levels(image, px, 1)
    np.testing.assert_array_equal(rows, whole_rows)
    np.testing.assert_array_equal(desc, whole_desc[:, 0])


def test_search_corners_in_a_band_are_those_of_the_whole_frame():
    """The corner measure is computed on the box around the discs only: the same corners as a masked
    goodFeaturesToTrack over the whole frame (the quality threshold is relative to the best corner in the discs)."""
    image = _texture(10)
    rng = np.random.default_rng(11)
    near = rng.uniform([30, 30], [200, 450], (40, 2))
    tracks = rng.uniform([0, 0], [640, 480], (300, 2))
    cfg = MapSearchConfig()
    corners = search_corners(image, tracks, near, cfg)
    mask = exclusion_mask(image.shape, tracks, cfg.search_min_distance_px, int(np.ceil(cfg.border_px)))
    windows = np.zeros_like(mask)
    for x, y in np.rint(near).astype(int).tolist():
        cv2.circle(windows, (x, y), int(np.ceil(cfg.radius_px)) + 1, 255, -1)
    whole = cv2.goodFeaturesToTrack(image, cfg.search_corners, cfg.search_quality, cfg.search_min_distance_px,
                                    mask=cv2.bitwise_and(mask, windows), blockSize=5).reshape(-1, 2)
    assert len(corners) > 50
    np.testing.assert_array_equal(corners[np.lexsort(corners.T)], whole[np.lexsort(whole.T)])


def test_image_bands_partition_the_image():
    px = np.array([[-3.0, 0], [0, 0], [213.3, 0], [213.4, 5], [426.6, 1], [426.7, 1], [639.9, 2], [650.0, 2]])
    which = np.stack([image_band(px, b, 3, 640) for b in range(3)])
    assert np.all(which.sum(axis=0) == 1)
    np.testing.assert_array_equal(which.argmax(axis=0), [0, 0, 0, 1, 1, 2, 2, 2])


# ---- the tracker ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    out = tmp_path_factory.mktemp("search") / "orbit"
    simulate_session(out, trajectory="orbit", duration_s=6.0, seed=3)
    return read_session(out)


def _track(orbit, enabled: bool, optimised: bool = True, **search):
    config = TrackerConfig()
    camera = orbit.camera.without_distortion()
    mapping = SynchronousMapping(MappingSpec(camera, LocalMappingConfig())) if optimised else None
    tracker = Tracker(camera, replace(config, map_search=replace(config.map_search, enabled=enabled, **search)),
                      mapping)
    for i in range(len(orbit)):
        tracker.process(orbit.image(i), float(orbit.timestamps_s[i]))
    tracker.finish()
    return tracker


@pytest.fixture(scope="module")
def searched(orbit):
    """The tracker with the search (default parameters) on the orbit, and the keyframe work it did in each frame:
    (frame, "keyframe" | "index" | "band B")."""
    work: list[tuple[int, str]] = []

    def record(name, original):
        def wrapped(self, *args):
            if name != "index" or self._index_due is not None:
                work.append((self._frame_index, name if name != "search" else f"band {args[-1]}"))
            return original(self, *args)
        return wrapped

    with pytest.MonkeyPatch.context() as patch:
        for name, method in (("index", "_index_keyframe"), ("search", "_search_map"),
                             ("keyframe", "_create_keyframe")):
            patch.setattr(Tracker, method, record(name, getattr(Tracker, method)))
        tracker = _track(orbit, True)
    return tracker, work


def test_the_tracker_finds_old_points_again_instead_of_making_new_ones(orbit, searched):
    """On a 6 s rendered orbit (iSAM2 mapping) the camera comes back over what it saw: with the search, old points
    are found again after the keyframes (their ids come back into the tracks), no more points are made (a 6 s orbit
    revisits little) and each is seen by more keyframes; without it, none is found."""
    on, off = searched[0].mapping_stats, _track(orbit, False).mapping_stats
    assert off.points_found_again == 0 and off.points_merged == 0
    assert on.points_found_again > 100
    assert on.points_made <= off.points_made
    assert on.observations_per_point > 1.05 * off.observations_per_point
    assert on.points_merged == 0  # merging duplicates is off by default


def test_the_search_is_spread_over_the_frames_after_each_keyframe(searched):
    """The keyframe's own frame neither indexes it nor searches; the frame after indexes it, the next ones search
    one band each (MapSearchConfig.bands, 3), the bands in turn."""
    work = searched[1]
    frames = [f for f, _ in work]
    assert len(frames) == len(set(frames))  # one piece of work a frame
    bands = [int(w.split()[1]) for _, w in work if w.startswith("band")]
    assert MapSearchConfig().bands == 3
    assert len(bands) > 30 and bands == [i % 3 for i in range(len(bands))]
    after = dict(work)
    keyframes = [f for f, w in work if w == "keyframe"]
    assert all(after.get(f + 1) in ("index", "keyframe") for f in keyframes[:-1])


def test_the_tracker_merges_duplicates_when_asked(orbit):
    merging = _track(orbit, True, merge_duplicates=True).mapping_stats
    assert merging.points_merged > 0 and merging.points_found_again > 100


def test_the_patch_matcher_finds_the_points_where_they_are(orbit):
    """The warped-patch matcher puts a found point at its true pixel (``benchmarks.map_search_accuracy``: rendered
    depth, true poses): on the 6 s orbit most finds within 1.5 px, median under a pixel. The ORB matcher's finds lie
    several times farther from it: the search corners are seldom at the point (a corner detected near its projection is most often a
    neighbouring one), and a 31 px descriptor matches a corner a few pixels off as well as the point's own."""
    patch, tracked = find_errors(orbit, PATCH)
    orb, _ = find_errors(orbit, {})
    assert np.median(tracked) < 0.3  # the measure itself: tracked points lie where it says they are
    assert len(patch) > 40 and len(orb) > 40, (len(patch), len(orb))
    # measured: patch 60 finds, median 0.61 px, 73 % within 1.5 px; ORB 761, median 2.77 px, 23 %
    assert np.median(patch) < 1.0 and np.mean(patch <= 1.5) > 0.65, np.percentile(patch, [50, 80, 90])
    assert np.median(patch) < 0.5 * np.median(orb) and np.mean(patch <= 1.5) > 2 * np.mean(orb <= 1.5)


def test_the_tracker_without_optimisation_does_not_search(orbit):
    """Without a back end nothing would reconcile an old point's drifted position with the view that finds it."""
    assert _track(orbit, True, optimised=False).mapping_stats.points_found_again == 0


# ---- the back ends ----------------------------------------------------------------------------------------------
CAMERA = PinholeCamera(640, 480, 500.0, 500.0, 319.5, 239.5)


@pytest.mark.parametrize("mapper_cls,config_cls", [(BatchMapper, BatchMapperConfig),
                                                    (IncrementalMapper, IncrementalMapperConfig)])
def test_a_frozen_point_seen_again_anchors_the_keyframe_that_sees_it(mapper_cls, config_cls):
    """Keyframe 0's points froze with it; a new keyframe back at keyframe 0's place, started 2 cm off, that sees
    only frozen points: they re-enter the graph held where they were frozen, and pull the keyframe to its true pose
    (without them it would see nothing the optimiser could use)."""
    mapper = mapper_cls(CAMERA, config_cls(mapper=MapperConfig(active_keyframes=10, freeze_every=5)))
    session, truth = exploring_session(mapper, np.random.default_rng(4))
    ids = np.array(sorted(session.observations[0]))
    ids = ids[mapper.is_frozen(ids)]  # (a few are still seen by active keyframes)
    assert len(ids) >= 30
    obs0 = {int(i): session.observations[0][int(i)] for i in ids}
    before = {int(i): mapper.point_position(int(i)) for i in ids}
    start = truth[0].copy()
    start[:3, 3] += [0.02, 0.0, 0.0]
    k = session.n_keyframes
    state = mapper.add_keyframe(KeyframeData(k, k, 0.2 * k, start, obs0))
    assert not mapper.is_frozen(ids).any()
    centre = lambda T: -T[:3, :3].T @ T[:3, 3]  # noqa: E731
    assert np.linalg.norm(centre(state.cam_from_world[k]) - centre(truth[0])) < 1e-3
    moved = max(np.linalg.norm(state.points_world[int(i)] - before[int(i)]) for i in ids)
    assert moved < 1e-5


def _duplicate_run(mapper, merge: bool) -> float:
    """Point 100 duplicates point 0: seen by keyframes 1 and 2 with pixels 1 px off (a track of the same corner made
    again), then keyframe 3 merges it into 0 (or not). Returns the distance between the two estimates."""
    rng = np.random.default_rng(3)
    points = {i: np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(1.5, 2.5)]) for i in range(60)}
    poses = [_look_from([0.1 * k, 0.0, 0.0]) for k in range(4)]

    def observe(k, ids):
        out = {}
        for i in ids:
            p = K @ (poses[k][:3, :3] @ points[i] + poses[k][:3, 3])
            out[i] = (float(p[0] / p[2]), float(p[1] / p[2]))
        return out

    for k in range(3):
        obs = observe(k, range(60))
        new = [MapPointData(i, points[i]) for i in obs] if k == 0 else []
        if k >= 1:
            obs[100] = (obs[0][0] + 1.0, obs[0][1] - 1.0)
            new += [MapPointData(100, points[0] + 0.005)] if k == 1 else []
        mapper.add_keyframe(KeyframeData(k, k, 0.1 * k, poses[k], obs), new)
    state = mapper.add_keyframe(KeyframeData(3, 3, 0.3, poses[3], observe(3, range(60)), {100: 0} if merge else {}))
    return float(np.linalg.norm(state.points_world[100] - state.points_world[0]))


@pytest.mark.parametrize("mapper_cls", [BatchMapper, IncrementalMapper])
def test_a_merged_duplicate_is_tied_to_the_point_it_duplicates(mapper_cls):
    assert _duplicate_run(mapper_cls(CAMERA), merge=False) > 1e-3
    assert _duplicate_run(mapper_cls(CAMERA), merge=True) < 2e-4


@pytest.mark.parametrize("mapper_cls", [BatchMapper, IncrementalMapper])
def test_late_observations_join_a_keyframe_already_in_the_graph(mapper_cls):
    """Observations found after a keyframe was sent are added to it: the point they see gains a factor of that
    keyframe, and a frozen one is thawed for it."""
    mapper = mapper_cls(CAMERA, (BatchMapperConfig if mapper_cls is BatchMapper else IncrementalMapperConfig)(
        mapper=MapperConfig(active_keyframes=10, freeze_every=5)))
    session, truth = exploring_session(mapper, np.random.default_rng(4))
    last = session.n_keyframes - 1
    ids = np.array(sorted(session.observations[0]))
    frozen = [int(i) for i in ids[mapper.is_frozen(ids)]][:10]
    before = mapper.observation_counts(frozen)
    P = truth[last]
    obs = {}
    for i in frozen:
        pc = P[:3, :3] @ session.landmarks_world[i] + P[:3, 3]
        obs[i] = (float(CAMERA.fx_px * pc[0] / pc[2] + CAMERA.cx_px), float(CAMERA.fy_px * pc[1] / pc[2] + CAMERA.cy_px))
    mapper.add_observations(last, obs)
    mapper.solve()
    assert not mapper.is_frozen(frozen).any()
    assert np.all(mapper.observation_counts(frozen) == 1)  # only the new keyframe's factor: the old ones froze
    assert np.all(before > 1000)  # (frozen points count as seen enough)
