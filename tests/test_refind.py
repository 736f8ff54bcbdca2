"""The mapper's re-find of map points in its kept keyframes (tracker.refind): the search on an exactly rendered
textured plane, the ring's bookkeeping, and the tracker and mapper with it on a rendered session."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from benchmarks import refind_accuracy
from slamscale.errors import InvalidInputError
from slamscale.geometry import invert_rigid
from slamscale.sequences import read_session
from slamscale.session_sim import simulate_session
from tracker.local_mapping import BackendKind, LocalMappingConfig
from tracker.mapping_worker import MappingSpec, ProcessMapping, SynchronousMapping
from tracker.refind import KeyframeImage, KeyframeRing, RefindConfig, find_pairs, track_tiles
from tracker.tracker import Tracker, TrackerConfig

K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
PLANE_Z = 2.0  # the textured plane z = 2 m of the world; world = camera 0
TEXTURE_M_PER_PX = 0.002


def _texture(rng) -> np.ndarray:
    """A 2000 x 2000 texture: blurred noise with rectangles on it, a uniform square at its centre."""
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (2000, 2000)).astype(np.float32), (0, 0), 3.0)
    tex = (tex - tex.mean()) * 4.0 + 128.0
    for _ in range(400):
        x, y = rng.integers(0, 1950, 2)
        w, h = rng.integers(8, 50, 2)
        cv2.rectangle(tex, (int(x), int(y)), (int(x + w), int(y + h)), float(rng.uniform(0, 255)), -1)
    tex[900:1100, 900:1100] = 128.0
    return np.clip(tex, 0, 255).astype(np.uint8)


def _render(texture: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """The camera's exact image of the plane: each pixel's ray met with z = PLANE_Z, read from the texture."""
    w, h = SIZE
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    world_from_cam = invert_rigid(cam_from_world)
    d = rays @ world_from_cam[:3, :3].T
    c = world_from_cam[:3, 3]
    s = (PLANE_Z - c[2]) / d[..., 2]
    X = c + s[..., None] * d
    tx = X[..., 0] / TEXTURE_M_PER_PX + texture.shape[1] / 2.0
    ty = X[..., 1] / TEXTURE_M_PER_PX + texture.shape[0] / 2.0
    return cv2.remap(texture, tx.astype(np.float32), ty.astype(np.float32), cv2.INTER_LINEAR)


def _pose(yaw_deg: float, t) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.array([0.0, np.radians(yaw_deg), 0.0]))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _project(cam_from_world: np.ndarray, X: np.ndarray) -> np.ndarray:
    pc = X @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    return (pc @ K.T)[:, :2] / pc[:, 2:3]


@pytest.fixture(scope="module")
def plane():
    """Keyframe 0 (the world frame) and keyframe 1 (moved 0.3 m sideways and 0.2 m forward, turned by 8 degrees)
    over the plane; corners of keyframe 0's image lifted onto it (their exact world points); a ring with both."""
    rng = np.random.default_rng(7)
    texture = _texture(rng)
    poses = {0: np.eye(4), 1: _pose(-8.0, [-0.3, 0.02, -0.2])}
    images = {k: _render(texture, p) for k, p in poses.items()}
    corners = cv2.goodFeaturesToTrack(images[0], 400, 0.01, 10, blockSize=5).reshape(-1, 2).astype(np.float64)
    X = np.column_stack([(corners - K[:2, 2]) / np.diag(K)[:2] * PLANE_Z, np.full(len(corners), PLANE_Z)])
    ring = KeyframeRing(4)
    ids = np.arange(len(X))
    ring.add(0, KeyframeImage(images[0]), ids, corners)
    ring.add(1, KeyframeImage(images[1]), np.zeros(0, np.int64), np.zeros((0, 2)))
    return poses, images, ring, ids, X, corners


def test_points_are_found_where_the_other_keyframe_sees_them(plane):
    """From keyframe 0's pixels, through the change of view's warp and Lucas-Kanade, the points are found in keyframe
    1 at their exact projections (the rendering is exact: the error is the search's)."""
    poses, _, ring, ids, X, corners = plane
    truth = _project(poses[1], X)
    inside = np.all((truth > 20) & (truth < np.array(SIZE) - 20), axis=1)
    rows, px = find_pairs(ring, poses, K, X, np.ones(len(X), np.int64), np.zeros(len(X), np.int64), corners,
                          RefindConfig(enabled=True))
    err = np.hypot(*(px - truth[rows]).T)
    # measured: 212 of the 207 points 20 px inside found (the gate is 16 px), median 0.03 px, 90 % 0.40, max 0.72
    assert len(rows) > 0.8 * inside.sum(), (len(rows), inside.sum())
    assert np.median(err) < 0.1 and np.max(err) < 1.0, np.percentile(err, [50, 90, 100])


def test_a_point_that_is_not_where_it_projects_is_not_found(plane):
    """A point placed 12 px off its true projection (beyond radius_px) is not found, even where Lucas-Kanade would
    converge to it; a point on the texture's uniform square has nothing to find."""
    poses, images, ring, ids, X, corners = plane
    shifted = X.copy()
    shifted[:, 0] += 12 * PLANE_Z / K[0, 0] * (poses[1][2, 3] + PLANE_Z) / PLANE_Z  # ~12 px in keyframe 1
    rows, _ = find_pairs(ring, poses, K, shifted, np.ones(len(X), np.int64), np.zeros(len(X), np.int64), corners,
                         RefindConfig(enabled=True))
    assert len(rows) < 0.05 * len(X), len(rows)  # measured: 3 of 400 (10.4-15.4 px off)
    # the uniform square: texture pixels 900..1100 -> world x, y in (-0.2, 0.2) m
    flat = np.array([[0.0, 0.0, PLANE_Z], [0.05, -0.05, PLANE_Z], [-0.08, 0.06, PLANE_Z]])
    flat_px = _project(poses[0], flat)
    rows, _ = find_pairs(ring, poses, K, flat, np.ones(3, np.int64), np.zeros(3, np.int64), flat_px,
                         RefindConfig(enabled=True))
    assert len(rows) == 0


def test_pairs_outside_the_view_gates_or_the_image_are_not_searched(plane):
    poses, _, ring, ids, X, corners = plane
    far = {**poses, 1: _pose(-70.0, [-2.0, 0.0, 1.0])}  # 70 degrees away: beyond max_view_angle_deg
    rows, _ = find_pairs(ring, far, K, X, np.ones(len(X), np.int64), np.zeros(len(X), np.int64), corners,
                         RefindConfig(enabled=True))
    assert len(rows) == 0


def test_tiles_are_tracked_in_one_call_with_the_forward_backward_check():
    """Each tile's centre is followed into its own target tile (shifted by a known sub-pixel offset), whatever the
    tiles beside it do; a target tile with no relation to its source fails the checks."""
    rng = np.random.default_rng(3)
    big = cv2.GaussianBlur(rng.uniform(0, 255, (400, 400)).astype(np.float32), (0, 0), 2.0)
    big = np.clip((big - big.mean()) * 5 + 128, 0, 255).astype(np.uint8)
    offsets = rng.uniform(-3, 3, (20, 2))
    centres = rng.uniform(60, 340, (20, 2))
    from tracker.patch_search import patch_at
    src = patch_at(big, centres, 31)
    tgt = patch_at(big, centres + offsets, 31)
    tgt[7] = patch_at(big, centres[7:8] + 60.0, 31)[0]  # elsewhere
    ok, found = track_tiles(src, tgt, 11, 1, 4.0, 0.5)
    assert not ok[7]
    keep = np.arange(20) != 7
    assert ok[keep].all()
    np.testing.assert_allclose(found[keep], -offsets[keep], atol=0.1)


def test_the_ring_keeps_the_newest_keyframes_and_sources_from_the_tracks_only():
    ring = KeyframeRing(2)
    img = KeyframeImage(np.zeros((10, 10), np.uint8))
    ring.add(3, img, [5, 1], [[1.0, 1.0], [2.0, 2.0]])
    ring.add(4, img, [1, 2], [[3.0, 3.0], [4.0, 4.0]])
    ring.add_finds(4, [5])
    assert ring.observes(4, [5, 1, 2, 9]).tolist() == [True, True, True, False]
    source, px = ring.sources([5, 1, 2, 9])
    assert source.tolist() == [3, 3, 4, -1]  # the earliest track's; a find (5 in 4) is no source
    np.testing.assert_allclose(px[:3], [[1, 1], [2, 2], [4, 4]])
    ring.add(6, img, [2], [[0.0, 0.0]])
    assert ring.ids() == [4, 6] and ring.image(3) is None
    assert ring.sources([5])[0].tolist() == [-1]
    ring.add_observations(4, [1, 7], [[9.0, 9.0], [7.0, 7.0]])  # 1 keeps its pixel
    np.testing.assert_allclose(ring.sources([1, 7])[1], [[3, 3], [7, 7]])


def test_raw_and_geometric_pixels_convert_both_ways():
    """A rolling shutter's row at v is exposed (v - cy) / height x readout after the centre row: the raw pixel is
    the geometric one moved by the image velocity meanwhile (TrackerConfig.rolling_shutter_readout_s)."""
    im = KeyframeImage(np.zeros((480, 640), np.uint8), 0.03, np.array([100.0, -50.0]))
    geo = np.array([[100.0, 400.0], [300.0, 239.5]])
    raw = im.raw_from_geometric(geo, 239.5)
    np.testing.assert_allclose(raw[1], geo[1])  # the centre row
    np.testing.assert_allclose(raw[0], geo[0] + np.array([100.0, -50.0]) * (400 - 239.5) / 480 * 0.03)
    np.testing.assert_allclose(im.geometric_from_raw(raw, 239.5), geo, atol=0.02)
    still = KeyframeImage(np.zeros((4, 4), np.uint8))
    np.testing.assert_array_equal(still.raw_from_geometric(geo, 2.0), geo)


@pytest.mark.parametrize("bad", [dict(keyframes=0), dict(radius_px=0.0), dict(tile_px=15), dict(min_ncc=1.5),
                                 dict(max_view_angle_deg=0.0), dict(max_depth_ratio=0.5), dict(max_in_graph=-1),
                                 dict(window_px=2), dict(keyframes=True)])
def test_bad_refind_config_is_refused(bad):
    with pytest.raises(InvalidInputError):
        RefindConfig(**bad)


# ---- the tracker and the mapper ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    out = tmp_path_factory.mktemp("refind") / "orbit"
    simulate_session(out, trajectory="orbit", duration_s=5.0, seed=5)
    return read_session(out)


def _run(orbit, refind: bool, parallel: bool = False) -> Tracker:
    """The tracker over the orbit with iSAM2, the mapper's re-find on or off."""
    camera = orbit.camera.without_distortion()
    spec = MappingSpec(camera, LocalMappingConfig(refind=RefindConfig(enabled=refind)))
    tracker = Tracker(camera, TrackerConfig(), ProcessMapping(spec) if parallel else SynchronousMapping(spec))
    for i in range(len(orbit)):
        tracker.process(orbit.image(i), float(orbit.timestamps_s[i]))
    tracker.finish()
    tracker.close()
    return tracker


@pytest.fixture(scope="module")
def runs(orbit):
    """Without the re-find, and with it (``benchmarks.refind_accuracy.run``: its finds recorded)."""
    return _run(orbit, False), refind_accuracy.run(orbit)


def test_the_mapper_refinds_points_in_its_keyframes(runs):
    """On a 5 s rendered orbit (iSAM2): with the re-find each map point is observed by more keyframes. (The points
    made: 1015 without, 1101 with; on the rendered 60 s sessions fewer: ``benchmarks.map_search``.)"""
    off, on = runs
    a, b = off.mapping_stats, on["stats"]
    assert len(on["finds"]) > 500
    # measured: 6.25 -> 11.09 views per point
    assert b.observations_per_point > 1.3 * a.observations_per_point, (a.observations_per_point,
                                                                       b.observations_per_point)


def test_the_refound_points_are_where_they_really_are(orbit, runs):
    """Each find against the point's true pixel (``benchmarks.refind_accuracy``: its source pixel, or its first
    observation, lifted by the rendered depth and moved by the true poses); the tracker's own observations measured
    against the first observation are the control."""
    errors = refind_accuracy._errors(orbit, runs[1])
    source = np.concatenate([errors["forward_vs_source"], errors["backward_vs_source"]])
    # measured: forward 1480 finds, median 0.40 px, 96.0 % within 1.5 px; backward 3932, 0.28 px, 98.7 %; against
    # the first observation 0.41 / 0.28 px, the tracker's own observations 0.56 px
    assert len(source) > 400 and np.median(source) < 0.4 and np.mean(source <= 1.5) > 0.9, \
        np.percentile(source, [50, 90, 99])
    for where in ("forward", "backward"):  # no worse than the tracker's own tracks, where the point is
        e = errors[f"{where}_vs_first"]
        assert len(e) > 100 and np.median(e) < np.median(errors["tracker_vs_first"]) + 0.2, \
            (where, np.median(e), np.median(errors["tracker_vs_first"]))


def test_the_refind_runs_in_the_mapping_worker(orbit, runs):
    """In parallel mode the keyframes' images go to the worker process with their messages."""
    off, _ = runs
    parallel = _run(orbit, True, parallel=True)
    # measured: 11.62 views per point (6.25 without the re-find)
    assert parallel.mapping_stats.observations_per_point > 1.3 * off.mapping_stats.observations_per_point


def test_a_candidate_found_to_be_an_old_point_is_followed_as_that_point(orbit):
    """Where the forward re-find finds an old point on a candidate track, the tracker follows the track as the old
    point from the next update on, and the candidate never becomes a map point of its own (no duplicate)."""
    camera = orbit.camera.without_distortion()
    relabelled = []
    mapping = SynchronousMapping(MappingSpec(camera, LocalMappingConfig(refind=RefindConfig(enabled=True))))
    original = Tracker._relabel

    def relabel(self, pairs):
        before = set(self._tracks.track_id.tolist())
        original(self, pairs)
        after = set(self._tracks.track_id.tolist())
        relabelled.extend((c, p, c in before, p in after) for c, p in np.asarray(pairs).reshape(-1, 2).tolist())

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Tracker, "_relabel", relabel)
        tracker = Tracker(camera, TrackerConfig(), mapping)
        for i in range(len(orbit)):
            tracker.process(orbit.image(i), float(orbit.timestamps_s[i]))
        tracker.finish()
    assert len(relabelled) > 20  # measured: 92
    c, p, tracked, following = (np.array(x) for x in zip(*relabelled))
    assert not tracker.map.was_point(c).any()
    assert tracker.map.was_point(p).all()
    assert np.mean(following[tracked]) > 0.9  # the tracked candidates are followed as their points


def test_no_image_is_sent_when_the_mapper_does_not_refind(orbit):
    camera = orbit.camera.without_distortion()
    sent = []
    mapping = SynchronousMapping(MappingSpec(camera, LocalMappingConfig()))
    original = mapping.submit
    mapping.submit = lambda msg: (sent.append(msg.image), original(msg))[1]
    tracker = Tracker(camera, TrackerConfig(), mapping)
    for i in range(40):
        tracker.process(orbit.image(i), float(orbit.timestamps_s[i]))
    assert sent and all(im is None for im in sent)
    refinding = SynchronousMapping(MappingSpec(camera, LocalMappingConfig(refind=RefindConfig(enabled=True))))
    assert refinding.refinds and not mapping.refinds
    unoptimised = LocalMappingConfig(backend=BackendKind.NONE, refind=RefindConfig(enabled=True))
    assert not SynchronousMapping(MappingSpec(camera, unoptimised)).refinds  # nothing to add the finds to


def test_a_waiting_keyframe_comes_before_the_refind(orbit):
    """PTAM's priority: a re-find step runs only for the last keyframe of a batch and only while no other keyframe
    waits; skipped steps are counted, never silently lost. The keyframe messages of a deterministic run, replayed
    into fresh mappers: one at a time with nothing waiting (every step runs, the same updates as the run), with a
    keyframe always waiting (no step runs, nothing is re-found), and two at a time."""
    camera = orbit.camera.without_distortion()
    spec = MappingSpec(camera, LocalMappingConfig(refind=RefindConfig(enabled=True)))
    mapping = SynchronousMapping(spec)
    messages = []
    original = mapping.submit
    mapping.submit = lambda msg: (messages.append(msg), original(msg))[1]
    refound = []
    poll = mapping.poll
    mapping.poll = lambda: [refound.append(len(u.refound_point_ids)) or u for u in poll()]
    tracker = Tracker(camera, TrackerConfig(), mapping)
    for i in range(len(orbit)):
        tracker.process(orbit.image(i), float(orbit.timestamps_s[i]))
    tracker.finish()
    done, skipped = tracker.mapping_stats.refind_steps
    assert done > len(messages) and skipped == 0, (done, skipped, len(messages))  # measured: 36 steps, 25 keyframes

    def replay(batches, waiting):
        core = spec.build()
        updates = [u for batch in batches for u in core.process(batch, keyframe_waiting=waiting)]
        return updates[-1].refind_steps, sum(len(u.refound_point_ids) for u in updates)

    assert replay([[m] for m in messages], lambda: False) == ((done, 0), sum(refound))
    (d, s), refound = replay([[m] for m in messages], lambda: True)
    assert d == 0 and s > len(messages) and refound == 0
    (d, s), refound = replay([messages[i:i + 2] for i in range(0, len(messages), 2)], lambda: False)
    assert 0 < d < done and s > 0.3 * len(messages) and refound > 0, (d, s, refound)
