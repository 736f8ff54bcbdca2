"""The tracking <-> mapping protocol: messages in order, queued keyframes merged, the worker process, its failures.

Keyframe messages are made from a simulated geometric session (true poses with noise, noisy pixels): keyframe 1
carries the two-view points, later keyframes are relative to the previous one.
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import replace

import numpy as np
import pytest

from slamscale.geometry import invert_rigid
from slamscale.sim.geometric import initial_map_estimate, simulate_session
from tracker.local_mapping import BackendKind, LocalMapping, LocalMappingConfig
from tracker.mapping_worker import MappingSpec, ProcessMapping, SynchronousMapping
from tracker.messages import KeyframeMessage, MapperStatus
from slamscale.errors import InvalidInputError


def _messages(n_keyframes: int = 10, seed: int = 3) -> tuple[list[KeyframeMessage], object]:
    rng = np.random.default_rng(seed)
    session = simulate_session(rng, n_keyframes=n_keyframes, pixel_sigma_px=0.3, baseline_m=0.15)
    poses, points = initial_map_estimate(session, rng, map_scale=0.37)
    out = []
    for k in range(session.n_keyframes):
        ids = np.array(sorted(session.observations[k]), dtype=np.int64)
        px = np.array([session.observations[k][i] for i in ids])
        rel = poses[k] @ invert_rigid(poses[k - 1]) if k else np.eye(4)
        new = None
        if k == 1:  # the two-view initialisation's points: those seen in both keyframes
            both = np.array([i for i in ids if i in session.observations[0]], dtype=np.int64)
            new = (both, points[both])
        out.append(KeyframeMessage(0, k, k, 0.1 * k, k - 1, rel, 0, ids, px, new))
    return out, session


def _final_points(updates) -> dict[int, np.ndarray]:
    points: dict[int, np.ndarray] = {}
    for u in updates:
        points.update(zip(u.point_ids.tolist(), u.points_world))
        for pid in u.removed_point_ids.tolist():
            points.pop(pid, None)
    return points


def _check_protocol(updates) -> None:
    versions = [u.version for u in updates]
    assert versions == list(range(versions[0], versions[0] + len(versions))), versions
    done = [u.keyframes_done for u in updates]
    assert done == sorted(done)
    assert all(u.status is MapperStatus.OK for u in updates)
    assert updates[-1].complete


def test_deterministic_transport_maps_each_keyframe_at_once():
    messages, _ = _messages()
    mapping = SynchronousMapping(MappingSpec(messages[0] and _camera()))
    updates = []
    for msg in messages:
        mapping.submit(msg)
        got = mapping.poll()
        assert got and got[-1].keyframes_done == msg.keyframe_id  # mapped before tracking goes on
        updates += got
    updates += mapping.finish()
    _check_protocol(updates)
    assert max(u.n_keyframes_merged for u in updates) == 1


def _camera():
    return simulate_session(np.random.default_rng(0), n_keyframes=2).camera


def test_queued_keyframes_are_merged_into_one_optimisation_with_the_same_map():
    messages, session = _messages()
    one_by_one = LocalMapping(session.camera)
    updates_1 = [u for m in messages for u in one_by_one.process([m])] + [one_by_one.finish()]
    merged = LocalMapping(session.camera)
    updates_m = [*merged.process(messages[:2]), *merged.process(messages[2:]), merged.finish()]
    # one optimisation for the 8 queued keyframes (before it, an update with the new points when there are any)
    solved = [u for u in updates_m if u.n_keyframes_merged == len(messages) - 2]
    assert len(solved) == 1 and solved[0].keyframes_done == messages[-1].keyframe_id
    assert len(updates_m) <= 5
    _check_protocol(updates_1)
    _check_protocol(updates_m)
    a, b = _final_points(updates_1), _final_points(updates_m)
    common = sorted(set(a) & set(b))
    assert len(common) > 0.9 * max(len(a), len(b))
    diff = np.linalg.norm(np.array([a[i] - b[i] for i in common]), axis=1)
    assert np.median(diff) < 1e-3 * session.plane_depth_m * 0.37  # the same map, to well below a pixel


def test_new_points_leave_before_the_solve():
    """The worker sends each update as ``process`` yields it: the new points of a batch must be yielded before the
    (possibly long) solve starts, so the tracker can track them while the mapper optimises."""
    messages, session = _messages()
    mapping = LocalMapping(session.camera)
    list(mapping.process(messages[:1]))  # the first keyframe; the second brings the initial map's points
    yielded: list = []
    solve = mapping.backend.solve

    def solve_after_the_points():
        assert yielded and len(yielded[0].point_ids) > 0, "the solve ran before the new points were handed out"
        solve()

    mapping.backend.solve = solve_after_the_points
    for update in mapping.process(messages[1:]):
        yielded.append(update)
    assert len(yielded) == 2 and yielded[1].n_keyframes_merged == len(messages) - 1


def test_parallel_transport_gives_the_deterministic_map():
    messages, session = _messages()
    mapping = ProcessMapping(MappingSpec(session.camera))
    try:
        for msg in messages:
            mapping.submit(msg)
        updates = mapping.poll() + mapping.finish()
    finally:
        mapping.close()
    _check_protocol(updates)
    reference = LocalMapping(session.camera)
    ref_updates = [u for m in messages for u in reference.process([m])] + [reference.finish()]
    a, b = _final_points(updates), _final_points(ref_updates)
    common = sorted(set(a) & set(b))
    assert len(common) > 0.9 * max(len(a), len(b))
    diff = np.linalg.norm(np.array([a[i] - b[i] for i in common]), axis=1)
    # the worker's batches depend on timing, and iSAM2's answer on its linearisation points: the same map up to
    # a fraction of the pixel noise (0.3 px, i.e. ~0.06 % of the depth per view), not bit for bit
    assert np.median(diff) < 5e-3 * session.plane_depth_m * 0.37


def test_a_killed_worker_is_a_failed_status_not_a_hang():
    messages, session = _messages()
    mapping = ProcessMapping(MappingSpec(session.camera))
    try:
        mapping.submit(messages[0])
        os.kill(mapping._process.pid, signal.SIGKILL)
        for msg in messages[1:]:
            mapping.submit(msg)  # never blocks, also with the worker gone
        t0 = time.perf_counter()
        updates = mapping.poll() + mapping.finish()
        assert time.perf_counter() - t0 < 10.0
    finally:
        mapping.close()
    failed = [u for u in updates if u.status is MapperStatus.FAILED]
    assert len(failed) == 1 and "died (killed by SIGKILL)" in failed[0].reason


@pytest.mark.parametrize("transport", [SynchronousMapping, ProcessMapping])
def test_an_exception_in_the_mapper_is_reported_with_its_reason(transport):
    messages, session = _messages()
    bad = KeyframeMessage(0, 2, 2, 0.2, 1, messages[2].cam_from_reference, 0, messages[2].track_ids,
                          messages[2].points_px[:-5])  # 5 pixels short: a corrupt message
    mapping = transport(MappingSpec(session.camera))
    try:
        for msg in (messages[0], messages[1], bad, messages[3]):
            mapping.submit(msg)
        updates = mapping.poll() + mapping.finish()
    finally:
        mapping.close()
    failed = [u for u in updates if u.status is MapperStatus.FAILED]
    assert len(failed) == 1 and "keyframe 2" in failed[0].reason and "IndexError" in failed[0].reason
    assert all(u.status is MapperStatus.OK for u in updates[:updates.index(failed[0])])


def test_a_new_generation_starts_a_new_map():
    messages, session = _messages()
    mapping = LocalMapping(session.camera, LocalMappingConfig(backend=BackendKind.NONE))
    for m in messages[:4]:
        list(mapping.process([m]))
    restart = [KeyframeMessage(1, 100 + m.keyframe_id, m.frame_index, m.timestamp_s,
                               -1 if m.keyframe_id == 0 else 100 + m.reference_keyframe_id, m.cam_from_reference, 0,
                               m.track_ids + 10_000, m.points_px,
                               None if m.new_points_world is None else (m.new_points_world[0] + 10_000,
                                                                        m.new_points_world[1]))
               for m in messages[:3]]
    updates = [u for m in restart for u in mapping.process([m])]
    assert mapping.generation == 1 and all(u.generation == 1 for u in updates)
    assert mapping.backend.n_keyframes == 3
    assert min(_final_points(updates)) >= 10_000


def test_only_a_mapper_without_optimisation_can_be_seeded():
    messages, session = _messages()
    with pytest.raises(InvalidInputError, match="without optimisation"):
        LocalMapping(session.camera).seed(0, 5, {}, np.zeros(0, np.int64), np.zeros((0, 3)), False)


def test_a_seeded_stand_in_goes_on_in_the_map_it_was_given():
    """Seeded with a mapper's first five keyframes and its points (the tracker's map when its mapper failed), a
    stand-in without optimisation places the later keyframes where a mapper that saw every keyframe places them, in
    the same unit, and keeps the metric flag it was given."""
    messages, session = _messages()
    cfg = LocalMappingConfig(backend=BackendKind.NONE)
    full = LocalMapping(session.camera, cfg)
    for m in messages[:5]:
        list(full.process([m]))
    seed = full.finish()  # every pose and point
    for m in messages[5:]:
        list(full.process([m]))
    reference = full.finish()
    stand_in = LocalMapping(session.camera, cfg)
    stand_in.seed(0, 7, dict(zip(seed.keyframe_ids.tolist(), seed.cam_from_world)), seed.point_ids,
                  seed.points_world, True)
    later = [replace(m, map_version=7) for m in messages[5:]]  # what the tracker sends after update 7
    updates = [u for m in later for u in stand_in.process([m])] + [stand_in.finish()]
    assert [u.version for u in updates] == list(range(8, 8 + len(updates)))
    assert all(u.is_metric and u.unit_change == 1.0 and u.status is MapperStatus.OK for u in updates)
    got = dict(zip(updates[-1].keyframe_ids.tolist(), updates[-1].cam_from_world))
    want = dict(zip(reference.keyframe_ids.tolist(), reference.cam_from_world))
    assert sorted(got) == sorted(want)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], atol=1e-9)


class _Counts:
    """A back end stand-in for the graph's observation counts (no frozen points)."""

    def __init__(self, counts):
        self.counts = np.asarray(counts)

    def is_frozen(self, ids):
        return np.zeros(len(ids), bool)

    def observation_counts(self, ids):
        return self.counts[np.asarray(ids)]


@pytest.mark.parametrize("seen_by_fresh, full_taken", [(1, 30), (3, 0)])
def test_a_keyframe_is_tied_to_points_other_keyframes_fix(seen_by_fresh, full_taken):
    """150 points seen by fewer keyframes than the per-point cap, 150 seen by more: when the first are seen once
    only (they fix nothing: the keyframe's baseline to the one other view is free in scale), the keyframe also
    observes min_tied_observations_per_keyframe of the others; when they are seen three times, they are enough."""
    _, session = _messages()
    cfg = LocalMappingConfig(max_observations_per_point=5, min_observations_per_keyframe=80,
                             min_tied_observations_per_keyframe=30, max_observations_per_keyframe=250)
    mapping = LocalMapping(session.camera, cfg)
    counts = np.r_[np.full(150, seen_by_fresh), np.full(150, 6)]
    mapping.backend = _Counts(counts)
    rng = np.random.default_rng(0)
    px = rng.uniform([0, 0], [session.camera.width_px, session.camera.height_px], (300, 2))
    take = mapping._graph_observations(np.arange(300), px, np.arange(300), 0)
    assert np.sum(take < 150) == 150
    assert np.sum(take >= 150) == full_taken


def test_late_observations_are_taken_in_when_the_keyframe_carrying_them_is_redundant(monkeypatch):
    """Late observations are of an earlier keyframe: a redundant keyframe (kept out of the graph) that carries them
    still delivers them (they were dropped with it before)."""
    messages, session = _messages(8)
    mapping = LocalMapping(session.camera, LocalMappingConfig(max_observations_per_point=0))  # no cap on views
    for m in messages[:5]:
        list(mapping.process([m]))
    kf = 5
    ids = messages[kf].track_ids
    pid = next(int(i) for i in ids.tolist() if mapping.backend.has_point(int(i)))
    keep = ids != pid  # keyframe 5 does not track it: the search finds it there later
    list(mapping.process([replace(messages[kf], track_ids=ids[keep], points_px=messages[kf].points_px[keep])]))
    before = int(mapping.backend.observation_counts([pid])[0])
    px = messages[kf].points_px[~keep]
    monkeypatch.setattr(LocalMapping, "_redundant", lambda self, *a: True)
    list(mapping.process([replace(messages[6], late_observations=(kf, np.array([pid]), px))]))
    assert 6 in mapping._culled  # the carrier itself stayed out of the graph
    assert int(mapping.backend.observation_counts([pid])[0]) == before + 1
