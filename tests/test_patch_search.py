"""The warped-patch search (tracker.patch_search): a textured plane facing a keyframe, seen from a frame rotated
40 degrees about the vertical and moved, rendered exactly by the plane's homography."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tracker.patch_search import affine_warps, patch_at, search_patches, warp_patches

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
DEPTH = 2.0  # the plane z = 2 of the keyframe camera (the world frame)


def _pose(yaw_deg: float, t) -> np.ndarray:
    a = np.radians(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = t
    return T


def _texture(seed: int = 0) -> np.ndarray:
    noise = np.random.default_rng(seed).uniform(0, 255, (480, 640)).astype(np.float32)
    img = cv2.GaussianBlur(noise, (0, 0), 2.0)
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return img.astype(np.uint8)


def _homography(frame_from_world: np.ndarray) -> np.ndarray:
    """Keyframe pixel -> frame pixel for the plane z = DEPTH (normal (0, 0, 1) in the keyframe)."""
    R, t = frame_from_world[:3, :3], frame_from_world[:3, 3]
    return K @ (R + np.outer(t, [0, 0, 1.0]) / DEPTH) @ np.linalg.inv(K)


def _apply(H, px):
    p = np.c_[px, np.ones(len(px))] @ H.T
    return p[:, :2] / p[:, 2:]


def zncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a.reshape(len(a), -1) - a.reshape(len(a), -1).mean(axis=1, keepdims=True)
    b = b.reshape(len(b), -1) - b.reshape(len(b), -1).mean(axis=1, keepdims=True)
    return np.sum(a * b, axis=1) / np.sqrt(np.sum(a * a, axis=1) * np.sum(b * b, axis=1))


def _scene(yaw_deg=40.0, t=(-1.6, 0.05, 1.2)):
    keyframe = _texture()
    frame_from_world = _pose(yaw_deg, t)
    H = _homography(frame_from_world)
    frame = cv2.warpPerspective(keyframe, H, (640, 480), flags=cv2.INTER_LINEAR)
    px_k = np.array([[300.3, 200.6], [350.0, 260.2], [280.7, 250.1]])
    X = np.c_[(px_k - K[:2, 2]) / K[0, 0] * DEPTH, np.full(len(px_k), DEPTH)]
    return keyframe, frame, frame_from_world, H, px_k, X


def test_the_warp_is_the_derivative_of_the_planes_homography():
    _, _, frame_from_world, H, px_k, X = _scene()
    A = affine_warps(frame_from_world, np.tile(np.eye(4), (len(X), 1, 1)), X, K)
    e = 1e-3
    for k, p in enumerate(px_k):
        numeric = np.stack([(_apply(H, p[None] + d) - _apply(H, p[None] - d))[0] / (2 * e)
                            for d in (np.array([e, 0]), np.array([0, e]))], axis=1)
        np.testing.assert_allclose(A[k], numeric, rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(np.linalg.det(A)) < 0.95)  # 40 degrees away and farther: the patch looks smaller


def test_the_warped_patch_predicts_the_view_and_is_found_where_the_point_is():
    keyframe, frame, frame_from_world, H, px_k, X = _scene()
    truth = _apply(H, px_k)
    A = affine_warps(frame_from_world, np.tile(np.eye(4), (len(X), 1, 1)), X, K)
    predicted, ok = warp_patches(patch_at(keyframe, px_k, 20), A, 8)
    assert ok.all()
    seen = patch_at(frame, truth, 8).astype(np.float32)
    unwarped = patch_at(keyframe, px_k, 8).astype(np.float32)
    assert zncc(predicted, seen).min() > 0.95
    assert zncc(unwarped, seen).max() < 0.9  # the warp is what makes them alike
    projected = truth + np.array([3.0, -2.0])  # a pose a few pixels off
    rows, found = search_patches(frame, predicted, projected, 6.0, 0.8, 0.05, 4.0)
    assert rows.tolist() == [0, 1, 2]
    np.testing.assert_allclose(found, truth, atol=0.25)  # sub-pixel, from a pose 3.6 px off
    # the keyframe's patch, unwarped, finds them less often and less precisely
    rows, found = search_patches(frame, unwarped, projected, 6.0, 0.8, 0.05, 4.0)
    assert len(rows) < 3 or np.abs(found - truth[rows]).max() > 0.25


def test_a_point_that_looks_too_small_is_not_predicted_and_a_flat_patch_not_searched():
    keyframe, frame, frame_from_world, H, px_k, X = _scene()
    A = affine_warps(frame_from_world, np.tile(np.eye(4), (len(X), 1, 1)), X, K) / 3.0  # three times smaller
    _, ok = warp_patches(patch_at(keyframe, px_k, 20), A, 8)
    assert not ok.any()
    flat = np.full((1, 8, 8), 128.0, np.float32)
    rows, _ = search_patches(frame, flat, px_k[:1], 6.0, -1.0, 0.0, 4.0)
    assert len(rows) == 0


def test_an_edge_has_no_single_peak_and_is_not_found():
    edge = np.zeros((480, 640), np.uint8)
    edge[:, 320:] = 200
    edge = cv2.GaussianBlur(edge, (0, 0), 1.0) + np.random.default_rng(3).integers(0, 3, (480, 640)).astype(np.uint8)
    template = patch_at(edge, np.array([[320.0, 240.0]]), 8).astype(np.float32)
    rows, _ = search_patches(edge, template, np.array([[321.0, 242.0]]), 6.0, 0.8, 0.05, 4.0)
    assert len(rows) == 0  # the edge matches all along its length
    rows, _ = search_patches(edge, template, np.array([[321.0, 242.0]]), 6.0, 0.8, 0.0, 4.0)
    assert len(rows) == 1  # without the margin it would be taken


def test_patches_are_centred_on_their_sub_pixel_point():
    img = np.tile(np.arange(640, dtype=np.float64) % 256, (480, 1)).astype(np.uint8)
    p = patch_at(img, np.array([[100.5, 50.0]]), 4)
    np.testing.assert_allclose(p[0, 0], [99, 100, 101, 102], atol=1)  # offsets -1.5 .. 1.5 around 100.5


@pytest.mark.parametrize("n", [0, 2000])
def test_patch_at_handles_none_and_many(n):
    px = np.random.default_rng(1).uniform(20, 400, (n, 2))
    assert patch_at(_texture(), px, 20).shape == (n, 20, 20)
