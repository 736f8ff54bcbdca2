"""Two-view initialisation: homography vs essential matrix, chosen as ORB-SLAM does (Mur-Artal et al. 2015).

Both models are fitted robustly (cv2.findHomography RANSAC; five-point cv2.findEssentialMat, USAC_ACCURATE) and scored by the symmetric
transfer error with chi-square gates (S_H: 5.991 in both images; S_F: 3.841 on point-to-epipolar-line distance,
scored against 5.991). R_H = S_H / (S_H + S_F) > 0.45 selects the homography. Every decomposition of the chosen
model is triangulated; the one with most points passing cheirality and reprojection wins, and is accepted only if it
is clearly better than the runner-up, has enough parallax and enough points. The map is normalised to median depth 1
(map units) in the first camera, which is the world frame.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np

from slamscale.validate import finite_array
from slamscale.errors import InvalidInputError
from tracker.triangulation import TriangulationConfig, triangulate

logger = logging.getLogger(__name__)

CHI2_1DOF_95 = 3.841  # statistical constants, not tunables
CHI2_2DOF_95 = 5.991


class InitStatus(Enum):
    OK = "ok"
    TOO_FEW_TRACKS = "too_few_tracks"
    PURE_ROTATION = "pure_rotation"
    TOO_LITTLE_PARALLAX = "too_little_parallax"
    AMBIGUOUS = "ambiguous"


class TwoViewModel(Enum):
    NONE = "none"
    HOMOGRAPHY = "homography"
    ESSENTIAL = "essential"


@dataclass(frozen=True)
class TwoViewConfig:
    """Model selection and acceptance for the two-view initialisation."""

    min_tracks: int = 80  # correspondences needed to try at all
    min_triangulated: int = 50  # well-triangulated points needed to accept
    min_good_fraction: float = 0.9  # of the chosen model's inliers that must triangulate (ORB-SLAM: 0.9)
    min_median_parallax_deg: float = 1.0
    sigma_px: float = 1.0  # pixel noise assumed by the chi-square gates
    homography_ratio_threshold: float = 0.45  # R_H above this selects the homography (ORB-SLAM)
    ambiguity_ratio: float = 0.75  # runner-up / best good-point count at or above this is AMBIGUOUS
    rotation_residual_px: float = 1.0  # median residual of a rotation-only fit below this means PURE_ROTATION
    ransac_confidence: float = 0.999
    ransac_iterations: int = 2000
    triangulation: TriangulationConfig = TriangulationConfig()

    def __post_init__(self) -> None:
        if int(self.min_triangulated) < 8 or int(self.min_tracks) < 8:
            raise InvalidInputError(f"min_tracks and min_triangulated must be >= 8, got {self}")
        if not 0.0 < float(self.sigma_px):
            raise InvalidInputError(f"sigma_px must be > 0, got {self.sigma_px!r}")


@dataclass(frozen=True)
class TwoViewResult:
    """Outcome of a two-view initialisation.

    cam2_from_cam1: (4, 4) or None; points_world: (N, 3) in the first camera's frame, map units (rows where
    ``good`` is False are meaningless); good: (N,) bool into the input correspondences; score_h, score_f,
    homography_ratio: ORB-SLAM's S_H, S_F, R_H; median_parallax_deg over the good points.
    """

    status: InitStatus
    reason: str
    model: TwoViewModel = TwoViewModel.NONE
    cam2_from_cam1: np.ndarray | None = None
    points_world: np.ndarray | None = None
    good: np.ndarray | None = None
    score_h: float = 0.0
    score_f: float = 0.0
    homography_ratio: float = float("nan")
    median_parallax_deg: float = 0.0
    n_good: int = 0


def _to_h(p: np.ndarray) -> np.ndarray:
    return np.column_stack([p, np.ones(len(p))])


def score_homography(H21: np.ndarray, p1: np.ndarray, p2: np.ndarray, sigma_px: float) -> tuple[float, np.ndarray]:
    """ORB-SLAM's S_H: sum over both transfer directions of (5.991 - chi2) for chi2 below 5.991; and inliers (N,)."""
    H12 = np.linalg.inv(H21)
    score = np.zeros(len(p1))
    inl = np.ones(len(p1), dtype=bool)
    for H, src, dst in ((H21, p1, p2), (H12, p2, p1)):
        q = _to_h(src) @ H.T
        with np.errstate(divide="ignore", invalid="ignore"):
            chi2 = np.sum((q[:, :2] / q[:, 2:3] - dst) ** 2, axis=1) / sigma_px**2
        chi2 = np.where(np.isfinite(chi2), chi2, np.inf)
        ok = chi2 < CHI2_2DOF_95
        score += np.where(ok, CHI2_2DOF_95 - chi2, 0.0)
        inl &= ok
    return float(score.sum()), inl


def score_fundamental(F21: np.ndarray, p1: np.ndarray, p2: np.ndarray, sigma_px: float) -> tuple[float, np.ndarray]:
    """ORB-SLAM's S_F: point-to-epipolar-line chi2 gated at 3.841, scored as 5.991 - chi2, both images."""
    x1, x2 = _to_h(p1), _to_h(p2)
    score = np.zeros(len(p1))
    inl = np.ones(len(p1), dtype=bool)
    for lines, pts in ((x1 @ F21.T, x2), (x2 @ F21, x1)):  # l2 = F x1 in image 2; l1 = F^T x2 in image 1
        num = np.sum(lines * pts, axis=1) ** 2
        chi2 = num / np.maximum(lines[:, 0] ** 2 + lines[:, 1] ** 2, 1e-300) / sigma_px**2
        ok = chi2 < CHI2_1DOF_95
        score += np.where(ok, CHI2_2DOF_95 - chi2, 0.0)
        inl &= ok
    return float(score.sum()), inl


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).ravel()
    return T


def rotation_only_residual_px(K: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> tuple[float, np.ndarray]:
    """Best rotation R2_from_1 aligning the bearing vectors (Kabsch/SVD); median pixel residual of x2 ~ K R K^-1 x1."""
    Kinv = np.linalg.inv(K)
    b1 = _to_h(p1) @ Kinv.T
    b2 = _to_h(p2) @ Kinv.T
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 /= np.linalg.norm(b2, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(b2.T @ b1)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    q = b1 @ (K @ R).T
    with np.errstate(divide="ignore", invalid="ignore"):
        res = np.linalg.norm(q[:, :2] / q[:, 2:3] - p2, axis=1)
    return float(np.median(res)), R


def _candidates(model: TwoViewModel, M: np.ndarray, K: np.ndarray, p1: np.ndarray, p2: np.ndarray,
                mask: np.ndarray) -> list[np.ndarray]:
    """Pose hypotheses cam2_from_cam1 (translation up to scale) from a homography or an essential matrix."""
    if model is TwoViewModel.HOMOGRAPHY:
        _, Rs, ts, _ = cv2.decomposeHomographyMat(M, K)
        return [_pose(R, t / np.linalg.norm(t)) for R, t in zip(Rs, ts)
                if np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and np.linalg.norm(t) > 1e-9]
    R1, R2, t = cv2.decomposeEssentialMat(M)
    hyps = [_pose(R1, t), _pose(R1, -t), _pose(R2, t), _pose(R2, -t)]
    # recoverPose's cheirality choice goes first, so that it wins ties
    _, R, t_rp, _ = cv2.recoverPose(M, p1[mask], p2[mask], K)
    chosen = _pose(R, t_rp)
    rest = [h for h in hyps if not np.allclose(h, chosen, atol=1e-9)]
    return [chosen] + rest


def initialise_two_view(points1_px: np.ndarray, points2_px: np.ndarray, K: np.ndarray,
                        config: TwoViewConfig = TwoViewConfig(), seed: int = 0) -> TwoViewResult:
    """Relative pose and an up-to-scale map from N correspondences (undistorted pixels (N, 2)) of two frames.

    K: (3, 3). seed: OpenCV's RNG seed for RANSAC, so results are repeatable. The returned cam2_from_cam1 has the
    map scaled to median depth 1 in camera 1. The steps: fit and score both models (refusing a pure rotation),
    choose one by R_H, triangulate its decompositions and pick the best, check parallax and ambiguity, normalise.
    """
    p1 = finite_array("points1_px", points1_px, (None, 2))
    p2 = finite_array("points2_px", points2_px, (None, 2))
    if p1.shape != p2.shape:
        raise InvalidInputError(f"points1_px {p1.shape} and points2_px {p2.shape} must have the same shape")
    K = finite_array("K", K, (3, 3))
    if len(p1) < config.min_tracks:
        return TwoViewResult(InitStatus.TOO_FEW_TRACKS, f"{len(p1)} correspondences, need >= {config.min_tracks}")
    cv2.setRNGSeed(int(seed))
    fits = _fit_models(p1, p2, K, config)
    if isinstance(fits, TwoViewResult):
        return fits
    if fits.score_h + fits.score_f <= 0:
        return TwoViewResult(InitStatus.TOO_FEW_TRACKS, "neither model has inliers", score_h=fits.score_h,
                             score_f=fits.score_f)
    r_h = fits.score_h / (fits.score_h + fits.score_f)
    common = dict(score_h=fits.score_h, score_f=fits.score_f, homography_ratio=r_h)
    if r_h > config.homography_ratio_threshold:
        model, M, inl = TwoViewModel.HOMOGRAPHY, fits.H, fits.inliers_h
    else:
        model, M, inl = TwoViewModel.ESSENTIAL, fits.E, fits.inliers_f
    if M is None or inl.sum() < config.min_triangulated:
        return TwoViewResult(InitStatus.TOO_FEW_TRACKS, f"{model.value}: {int(inl.sum())} inliers, need >= "
                             f"{config.min_triangulated}", model=model, **common)
    hyps = _candidates(model, M, K, p1, p2, inl)
    if not hyps and model is TwoViewModel.HOMOGRAPHY and fits.E is not None \
            and fits.inliers_f.sum() >= config.min_triangulated:
        # OpenCV's homography decomposition returns NaN in some near-degenerate cases; the five-point model
        # still handles planar scenes, so fall back to it rather than refuse
        logger.debug("homography decomposition failed; falling back to the essential matrix")
        model, M, inl = TwoViewModel.ESSENTIAL, fits.E, fits.inliers_f
        hyps = _candidates(model, M, K, p1, p2, inl)
    return _accepted_decomposition(model, hyps, K, p1, p2, inl, config, common)


@dataclass(frozen=True, eq=False)
class _ModelFits:
    """Both models fitted and scored: the homography and the best essential matrix (None when none was found),
    each with its score and (N,) inlier mask."""

    H: np.ndarray | None
    score_h: float
    inliers_h: np.ndarray
    E: np.ndarray | None
    score_f: float
    inliers_f: np.ndarray


def _fit_models(p1: np.ndarray, p2: np.ndarray, K: np.ndarray, config: TwoViewConfig) -> _ModelFits | TwoViewResult:
    """Fit the homography (RANSAC) and the essential matrix (five-point, USAC_ACCURATE) and score both, or the
    PURE_ROTATION result when a rotation alone explains the homography's inliers."""
    n = len(p1)
    gate_h = float(np.sqrt(CHI2_2DOF_95)) * config.sigma_px
    gate_f = float(np.sqrt(CHI2_1DOF_95)) * config.sigma_px
    H, _ = cv2.findHomography(p1, p2, cv2.RANSAC, gate_h, maxIters=config.ransac_iterations,
                              confidence=config.ransac_confidence)
    s_h, inl_h = score_homography(H, p1, p2, config.sigma_px) if H is not None else (0.0, np.zeros(n, bool))
    if inl_h.sum() >= config.min_tracks:  # before the five-point solver, which is degenerate under pure rotation
        resid, _ = rotation_only_residual_px(K, p1[inl_h], p2[inl_h])
        if resid < config.rotation_residual_px:
            return TwoViewResult(InitStatus.PURE_ROTATION, f"a rotation alone explains the motion (median residual "
                                 f"{resid:.2f} px < {config.rotation_residual_px} px)", score_h=s_h)
    try:  # USAC_ACCURATE (LO-RANSAC, non-minimal refit): ~10x smaller pose error than plain RANSAC at 0.5 px noise
        E, _ = cv2.findEssentialMat(p1, p2, K, cv2.USAC_ACCURATE, config.ransac_confidence, gate_f,
                                    maxIters=config.ransac_iterations)
    except cv2.error as exc:  # degenerate configurations make OpenCV's polynomial solver assert
        logger.debug("findEssentialMat failed: %s", exc)
        E = None
    Kinv = np.linalg.inv(K)
    best_e, s_f, inl_f = None, 0.0, np.zeros(n, bool)
    if E is not None:
        for i in range(0, E.shape[0] // 3 * 3, 3):  # the five-point solver may return several solutions
            Ei = E[i : i + 3]
            s, inl = score_fundamental(Kinv.T @ Ei @ Kinv, p1, p2, config.sigma_px)
            if s > s_f:
                best_e, s_f, inl_f = Ei, s, inl
    return _ModelFits(H, s_h, inl_h, best_e, s_f, inl_f)


def _accepted_decomposition(model: TwoViewModel, hyps: list[np.ndarray], K: np.ndarray, p1: np.ndarray,
                            p2: np.ndarray, inl: np.ndarray, config: TwoViewConfig, common: dict) -> TwoViewResult:
    """Triangulate every decomposition of the chosen model, take the one with the most valid points, and accept it
    when its parallax is enough, it is clearly better than the runner-up and enough points triangulate well."""
    tri_cfg = config.triangulation
    evaluated = []
    for T21 in hyps:
        tri = triangulate(K, np.eye(4), T21, p1, p2, tri_cfg)
        evaluated.append((int((tri.valid & inl).sum()), T21, tri))
    if not evaluated:
        return TwoViewResult(InitStatus.AMBIGUOUS, f"{model.value}: no decomposition", model=model, **common)
    order = sorted(range(len(evaluated)), key=lambda i: -evaluated[i][0])
    n_best, T21, tri = evaluated[order[0]]
    n_second = evaluated[order[1]][0] if len(order) > 1 else 0
    valid = tri.valid & inl
    par = float(np.median(tri.parallax_deg[valid])) if valid.any() else 0.0
    common = dict(common, model=model, median_parallax_deg=par)
    if par < config.min_median_parallax_deg:
        return TwoViewResult(InitStatus.TOO_LITTLE_PARALLAX, f"median parallax {par:.2f} deg < "
                             f"{config.min_median_parallax_deg} deg", **common)
    if n_second >= config.ambiguity_ratio * n_best:
        return TwoViewResult(InitStatus.AMBIGUOUS, f"{model.value}: runner-up decomposition triangulates {n_second}"
                             f" points vs best {n_best} (ratio >= {config.ambiguity_ratio})", **common)
    T21, points_world, good = _normalised(T21, float(np.median(tri.depth_1[valid])), K, p1, p2, inl, tri_cfg)
    n_good = int(good.sum())
    need = max(config.min_triangulated, int(np.ceil(config.min_good_fraction * inl.sum())))
    if n_good < config.min_triangulated or n_best < config.min_good_fraction * inl.sum():
        return TwoViewResult(InitStatus.TOO_FEW_TRACKS, f"{model.value}: {n_good} well-triangulated points of "
                             f"{int(inl.sum())} inliers (valid {n_best}), need >= {need}", n_good=n_good, **common)
    logger.debug("two-view init: %s, R_H=%.2f, %d points, parallax %.2f deg", model.value,
                 common["homography_ratio"], n_good, par)
    return TwoViewResult(InitStatus.OK, f"{model.value} with {n_good} points", cam2_from_cam1=T21,
                         points_world=points_world, good=good, n_good=n_good, **common)


def _normalised(T21: np.ndarray, median_depth: float, K: np.ndarray, p1: np.ndarray, p2: np.ndarray,
                inl: np.ndarray, tri_cfg: TriangulationConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cam2_from_cam1, points_world, good mask) with the map at median depth 1 in camera 1: rescaled, then
    re-triangulated so good/valid refer to the final scale, then exactly 1 over the points returned (triangulation is
    linear in scale)."""
    T21 = T21.copy()
    T21[:3, 3] /= median_depth
    tri = triangulate(K, np.eye(4), T21, p1, p2, tri_cfg)
    good = tri.good & inl
    points_world = tri.points_world
    if good.any():
        d_good = float(np.median(tri.depth_1[good]))
        T21[:3, 3] /= d_good
        points_world = points_world / d_good
    return T21, points_world, good
