"""The map's points found again by their image patch warped into the frame (PTAM's search by projection).

Each map point keeps a small patch of the keyframe its latest descriptor comes from (``patch_at``, stored by
``tracker.keyframe_index.KeyframeIndex`` when it is given ``point_patch_px``). To look for the point in a frame, the
patch is warped by the affine map that the change of view induces on a small plane through the point facing that
keyframe (``affine_warps``: the derivative of the frame's pixel with respect to the keyframe's pixel at the point),
which gives how the point should look now (``warp_patches``: foreshortened, scaled and rotated as the camera moved),
and that prediction is matched by zero-mean normalised cross-correlation at every pixel of a window around the
point's projection (``search_patches``, OpenCV's ``matchTemplate``), the peak refined to a sub-pixel position.
Unlike upright ORB, which is matched only within ~30 degrees and ~1.75x of the view it was taken from, the warp
follows the view change, and the dense window does not need a corner detector to put a corner where the point is.

Frames and units: ``cam_from_world`` (4, 4) maps world points (map units) into the camera (x right, y down,
z forward); ``K`` (3, 3) is the undistorted camera matrix; pixels are undistorted, (x, y) with the centre of the
top-left pixel at (0, 0). A patch of side ``n`` is centred at its point: patch pixel ((n - 1) / 2, (n - 1) / 2) is
the point's pixel.
"""

from __future__ import annotations

import cv2
import numpy as np

from slamscale.geometry import transform_points_each


def patch_at(image: np.ndarray, px: np.ndarray, size: int, warps: np.ndarray | None = None) -> np.ndarray:
    """(N, size, size) uint8 patches of the (H, W) uint8 image centred at the (N, 2) sub-pixel positions (bilinear;
    outside the image: the border pixel repeated). ``warps`` (N, 2, 2): patch pixel offset o samples the image at
    px + warps[n] o (default: the identity)."""
    px = np.asarray(px, np.float64).reshape(-1, 2)
    if len(px) == 0:
        return np.zeros((0, size, size), np.uint8)
    o = np.arange(size, dtype=np.float32) - np.float32((size - 1) / 2.0)
    ox, oy = np.meshgrid(o, o)  # (size, size): x along columns, y along rows
    out = np.empty((len(px), size, size), np.uint8)
    step = max(1, 30000 // size)  # cv2.remap's maps have fewer than 32767 rows
    for a in range(0, len(px), step):
        p = px[a:a + step].astype(np.float32)[:, :, None, None]
        if warps is None:
            map_x, map_y = p[:, 0] + ox, p[:, 1] + oy
        else:
            w = np.asarray(warps[a:a + step], np.float32)[:, :, :, None, None]
            map_x = p[:, 0] + w[:, 0, 0] * ox + w[:, 0, 1] * oy
            map_y = p[:, 1] + w[:, 1, 0] * ox + w[:, 1, 1] * oy
        out[a:a + step] = cv2.remap(image, map_x.reshape(-1, size), map_y.reshape(-1, size), cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REPLICATE).reshape(len(p), size, size)
    return out


def affine_warps(cam_from_world: np.ndarray, described_from_world: np.ndarray, points_world: np.ndarray,
                 K: np.ndarray) -> np.ndarray:
    """(N, 2, 2) A: d(pixel in the frame) / d(pixel in the keyframe) at each of the (N, 3) points, for a small plane
    through the point parallel to the keyframe's image plane (PTAM's assumption: a surface facing the camera that
    made the point). ``described_from_world`` (N, 4, 4): each point's keyframe. A keyframe pixel offset (du, dv)
    at depth z_k is the camera offset (du z_k / fx, dv z_k / fy, 0) there; it moves the frame's pixel by the
    projection's Jacobian times that offset rotated into the frame. ``cam_from_world``: the frame (4, 4), or a
    frame per point (N, 4, 4)."""
    X = np.asarray(points_world, np.float64).reshape(-1, 3)
    described = np.asarray(described_from_world, np.float64).reshape(-1, 4, 4)
    K = np.asarray(K, np.float64)
    fx, fy = K[0, 0], K[1, 1]
    z_k = np.einsum("nij,nj->ni", described[:, :3, :3], X)[:, 2] + described[:, 2, 3]
    pc = transform_points_each(cam_from_world, X)
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    J = np.zeros((len(X), 2, 3))
    J[:, 0, 0] = fx / z
    J[:, 0, 2] = -fx * x / z ** 2
    J[:, 1, 1] = fy / z
    J[:, 1, 2] = -fy * y / z ** 2
    R_ck = np.asarray(cam_from_world, np.float64)[..., :3, :3] @ np.transpose(described[:, :3, :3], (0, 2, 1))
    offsets = R_ck[:, :, :2] * np.stack([z_k / fx, z_k / fy], axis=1)[:, None, :]
    return J @ offsets


def warp_patches(patches: np.ndarray, warps: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(predicted (N, size, size) float32, ok (N,) bool): each stored (N, S, S) patch as it should look in the
    frame through its (N, 2, 2) warp (frame pixel offset o is keyframe offset A^-1 o), bilinear. A patch the warp
    shrinks is blurred first (Gaussian, sigma 0.5 sqrt(1 / s^2 - 1) for an area scale s^2 = |det A|), so that it is
    not aliased against the frame's. ``ok``: the warp is invertible and every sample lies inside the stored patch
    (a point that looks much smaller now than then is not predicted)."""
    patches = np.asarray(patches)
    n, S = len(patches), patches.shape[-1] if patches.ndim == 3 else 0
    out = np.zeros((n, size, size), np.float32)
    ok = np.zeros(n, dtype=bool)
    if n == 0:
        return out, ok
    det = np.linalg.det(warps)
    good = np.isfinite(det) & (np.abs(det) > 1e-6)
    inv = np.zeros_like(warps)
    inv[good] = np.linalg.inv(warps[good])
    o = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    ox, oy = np.meshgrid(o, o)  # (size, size): x along columns, y along rows
    centre = (S - 1) / 2.0
    sx = centre + inv[:, 0, 0, None, None] * ox + inv[:, 0, 1, None, None] * oy
    sy = centre + inv[:, 1, 0, None, None] * ox + inv[:, 1, 1, None, None] * oy
    inside = (sx >= 0) & (sx <= S - 1) & (sy >= 0) & (sy <= S - 1)
    ok = good & inside.reshape(n, -1).all(axis=1)
    src = patches.astype(np.float32)
    for k in np.flatnonzero(ok & (np.abs(det) < 1.0)).tolist():
        sigma = 0.5 * np.sqrt(1.0 / abs(det[k]) - 1.0)
        if sigma > 0.2:
            src[k] = cv2.GaussianBlur(src[k], (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    rows = np.flatnonzero(ok)
    x, y = sx[rows], sy[rows]
    x0 = np.clip(np.floor(x).astype(np.int64), 0, S - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, S - 2)
    ax, ay = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    p = src[rows]
    i = np.arange(len(rows))[:, None, None]
    out[rows] = ((1 - ay) * ((1 - ax) * p[i, y0, x0] + ax * p[i, y0, x0 + 1])
                 + ay * ((1 - ax) * p[i, y0 + 1, x0] + ax * p[i, y0 + 1, x0 + 1]))
    return out, ok


def _parabola_peaks(left: np.ndarray, centre: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Offsets (-0.5 .. 0.5) of the peaks of the parabolas through three equally spaced samples (0: no peak)."""
    denom = left - 2.0 * centre + right
    with np.errstate(invalid="ignore", divide="ignore"):
        offset = np.where(denom < 0, 0.5 * (left - right) / np.where(denom < 0, denom, -1.0), 0.0)
    return np.clip(offset, -0.5, 0.5)


def search_patches(image: np.ndarray, predicted: np.ndarray, projected_px: np.ndarray, radius_px: float,
                   min_ncc: float, min_margin: float, min_contrast: float) -> tuple[np.ndarray, np.ndarray]:
    """Each predicted (N, P, P) patch looked for at every pixel within ``radius_px`` of its (N, 2) projection in the
    (H, W) uint8 ``image`` by zero-mean normalised cross-correlation (``cv2.matchTemplate``'s TM_CCOEFF_NORMED).
    A point is found where the correlation peaks at ``min_ncc`` or more,
    not on the window's edge (the peak may lie beyond it), and beats the best score more than 2 px from the peak by
    ``min_margin`` (on an edge or a repeated texture there is no single peak); the peak is refined to a sub-pixel
    position by a parabola through its neighbours in x and in y. A prediction with a standard deviation below
    ``min_contrast`` grey levels, or a window not inside the image, is not looked for. Returns (rows of the points
    found (K,), their pixels (K, 2))."""
    img = np.asarray(image)
    h, w = img.shape[:2]
    projected_px = np.asarray(projected_px, np.float64).reshape(-1, 2)
    none = np.zeros(0, np.int64), np.zeros((0, 2))
    if len(projected_px) == 0:
        return none
    P = int(predicted.shape[-1])
    r = int(np.ceil(radius_px))
    half = (P - 1) / 2.0
    n_off = 2 * r + 1
    x0 = np.rint(projected_px[:, 0] - half).astype(np.int64) - r
    y0 = np.rint(projected_px[:, 1] - half).astype(np.int64) - r
    template = np.asarray(predicted, np.float64).reshape(len(predicted), -1)
    template = template - template.mean(axis=1, keepdims=True)
    t_norm = np.sqrt(np.sum(template ** 2, axis=1))
    rows = np.flatnonzero((t_norm / P >= float(min_contrast)) & (x0 >= 0) & (y0 >= 0)
                          & (x0 + n_off + P - 1 <= w) & (y0 + n_off + P - 1 <= h))
    if len(rows) == 0:
        return none
    score = np.empty((len(rows), n_off, n_off), np.float32)
    predicted32 = np.asarray(predicted, np.float32)
    for i, k in enumerate(rows.tolist()):
        window = img[y0[k]:y0[k] + n_off + P - 1, x0[k]:x0[k] + n_off + P - 1]
        score[i] = cv2.matchTemplate(window.astype(np.float32), predicted32[k], cv2.TM_CCOEFF_NORMED)
    score = np.where(np.isfinite(score), score, -1.0)
    flat = score.reshape(len(rows), -1)
    peak = np.argmax(flat, axis=1)
    by, bx = np.divmod(peak, n_off)
    best = flat[np.arange(len(rows)), peak]
    yy, xx = np.divmod(np.arange(n_off * n_off), n_off)
    far = (xx[None] - bx[:, None]) ** 2 + (yy[None] - by[:, None]) ** 2 > 4
    runner_up = np.where(far, flat, -np.inf).max(axis=1)
    inner = (bx > 0) & (bx < n_off - 1) & (by > 0) & (by < n_off - 1)
    ok = (best >= float(min_ncc)) & inner & (best - runner_up >= float(min_margin))
    k, bx, by, best = np.flatnonzero(ok), bx[ok], by[ok], best[ok]
    dx = _parabola_peaks(score[k, by, bx - 1], best, score[k, by, bx + 1])
    dy = _parabola_peaks(score[k, by - 1, bx], best, score[k, by + 1, bx])
    found = np.stack([x0[rows[k]] + bx + dx + half, y0[rows[k]] + by + dy + half], axis=1)
    near = np.hypot(*(found - projected_px[rows[k]]).T) <= radius_px
    return rows[k][near], found[near]
