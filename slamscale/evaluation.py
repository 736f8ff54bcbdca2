"""Trajectory evaluation: association, Sim(3)/SE(3) alignment, ATE, RPE, scale error and scale drift.

Every function takes a ground truth ``gt`` and an estimate ``est`` as :class:`~slamscale.trajectory.Trajectory`
(world_from_cam). Alignment maps the estimate onto the ground truth: ``gt_position ~ s * R @ est_position + t``.

Scale convention (tested): the Sim(3) scale ``s`` is the factor by which the *estimate* must be multiplied to match
the ground truth. An estimate that is 10 % too small (est = 0.9 * gt) has s = 1/0.9 = 1.111 and
``scale_error = s - 1 = +0.111``; one that is too large has a negative scale error.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from slamscale.validate import finite_array, positive_float
from slamscale.errors import InvalidInputError
from slamscale.geometry import invert_rigid
from slamscale.trajectory import Trajectory

__all__ = [
    "Alignment", "Association", "ErrorStats", "EvaluationResult", "RpeResult", "ScaleDriftResult",
    "ScaleDriftStatus", "align", "associate", "ate", "ate_rmse", "format_table", "matched", "rpe", "run_eval",
    "scale_drift", "scale_error", "umeyama_alignment",
]
logger = logging.getLogger(__name__)


def _jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


class _ToDict:
    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (arrays become lists, enums their values)."""
        return _jsonable(self)


# --- association -----------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)  # holds arrays: compare fields explicitly
class Association(_ToDict):
    """One-to-one matched pose indices: gt_indices (M,), est_indices (M,), both increasing."""

    gt_indices: np.ndarray
    est_indices: np.ndarray
    max_difference_s: float


_CHUNK = 1 << 16  # candidate pairs turned into Python objects at a time


def associate(gt: Trajectory, est: Trajectory, max_difference_s: float = 0.01) -> Association:
    """Match poses by nearest timestamp, one-to-one: the poses TUM's ``associate.py`` matches, paired in time order.

    TUM's tool takes all pairs with |t_gt - t_est| < max_difference_s as candidates and accepts them greedily,
    closest first (ties by gt index, then estimate index), each pose used at most once. When the tolerance spans
    several poses its pairs can cross in time (g1 with e2 and g2 with e1); the matched poses are then re-paired in
    time order (k-th matched gt pose with the k-th matched estimate pose), which on a line never increases the
    largest time difference, so every pair stays within the tolerance, and both index lists increase. Listing every candidate
    costs memory in proportion to (rate x tolerance) per pose (9 GB for 1e5 poses at 33 kHz); this does the same in
    O((N + M) log(N + M)) time and O(N + M) memory: on a time line the closest remaining pair is always *adjacent*
    among the poses not yet matched (a pose between them would be closer to one of them), so it suffices to keep
    the adjacent gt/estimate pairs in a priority queue and, after each match, add the one pair the removal makes
    adjacent. Raises InvalidInputError when no pair matches (no overlap in time).
    """
    import heapq

    max_d = positive_float("max_difference_s", max_difference_s)
    tg, te = gt.timestamps_s, est.timestamps_s
    ng, ne = len(tg), len(te)
    times = np.concatenate([tg, te])
    order = np.argsort(times, kind="stable")
    t_sorted = times[order]
    is_est = order >= ng
    own = np.where(is_est, order - ng, order)  # index within its own trajectory
    m = len(order)
    # the initial adjacent gt/estimate pairs within the tolerance, sorted by (difference, gt index, est index)
    left = np.flatnonzero((is_est[:-1] != is_est[1:]) & (t_sorted[1:] - t_sorted[:-1] < max_d))
    diff = t_sorted[left + 1] - t_sorted[left]
    gi = np.where(is_est[left], own[left + 1], own[left])
    ej = np.where(is_est[left], own[left], own[left + 1])
    first = np.lexsort((ej, gi, diff))
    left, diff, gi, ej = left[first], diff[first], gi[first], ej[first]
    del first

    prev = array("q", range(-1, m - 1))
    nxt = array("q", range(1, m + 1))
    alive = bytearray(b"\x01") * m
    est_flags = is_est.tobytes()
    t_list = t_sorted  # read element-wise only on the (few) new adjacencies
    own_list = own
    pairs_g, pairs_e = array("q"), array("q")
    pushed: list[tuple[float, int, int, int, int]] = []  # adjacencies created by matches

    def initial_entries():
        for start in range(0, len(left), _CHUNK):
            sl = slice(start, start + _CHUNK)
            lk = left[sl]
            yield from zip(diff[sl].tolist(), gi[sl].tolist(), ej[sl].tolist(), lk.tolist(), (lk + 1).tolist())

    stream = initial_entries()
    head = next(stream, None)
    while head is not None or pushed:
        if head is not None and (not pushed or head < pushed[0]):
            d, g, e, k, kr = head
            head = next(stream, None)
        else:
            d, g, e, k, kr = heapq.heappop(pushed)
        if not (alive[k] and alive[kr]):
            continue
        alive[k] = alive[kr] = 0
        pairs_g.append(g)
        pairs_e.append(e)
        p, n = prev[k], nxt[kr]
        if p >= 0:
            nxt[p] = n
        if n < m:
            prev[n] = p
        if p >= 0 and n < m and est_flags[p] != est_flags[n]:
            dn = float(t_list[n] - t_list[p])
            if dn < max_d:
                a, b = int(own_list[p]), int(own_list[n])
                heapq.heappush(pushed, (dn, b, a, p, n) if est_flags[p] else (dn, a, b, p, n))
    if not pairs_g:
        raise InvalidInputError(
            f"no timestamps match within {max_difference_s} s: ground truth spans "
            f"[{tg[0]:.6f}, {tg[-1]:.6f}] s, estimate [{te[0]:.6f}, {te[-1]:.6f}] s; check that both come from "
            "the same sequence and clock, or raise max_difference_s"
        )
    # re-pair the matched poses in time order (see the docstring): both index lists increase
    g_idx = np.sort(np.frombuffer(pairs_g, dtype=np.int64)).astype(np.intp)
    e_idx = np.sort(np.frombuffer(pairs_e, dtype=np.int64)).astype(np.intp)
    return Association(g_idx, e_idx, max_difference_s)


def matched(gt: Trajectory, est: Trajectory, max_difference_s: float = 0.01) -> tuple[Trajectory, Trajectory]:
    """The associated sub-trajectories (same length, pose k of one matches pose k of the other)."""
    a = associate(gt, est, max_difference_s)
    return gt.take(a.gt_indices), est.take(a.est_indices)


# --- alignment -------------------------------------------------------------------------------------------
def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity (Umeyama 1991): dst ~ s * R @ src + t.

    src, dst: (N, 3) corresponding points, N >= 3. Returns R (3, 3) with det +1, t (3,), s (1.0 if not
    with_scale). Raises InvalidInputError when src has no spread (all points equal).
    """
    x = finite_array("src", src, (None, 3))
    y = finite_array("dst", dst, (x.shape[0], 3))
    if x.shape[0] < 3:
        raise InvalidInputError(f"alignment needs at least 3 point pairs, got {x.shape[0]}")
    mu_x, mu_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mu_x, y - mu_y
    var_x = float(np.mean(np.sum(xc * xc, axis=1)))
    if var_x <= 1e-24 * max(1.0, float(np.abs(mu_x).max())) ** 2:
        raise InvalidInputError("cannot align: the source points do not move (zero spread)")
    u, d, vt = np.linalg.svd(yc.T @ xc / x.shape[0])
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2] = -1.0
    r = (u * sign) @ vt
    s = float(np.dot(d, sign) / var_x) if with_scale else 1.0
    t = mu_y - s * r @ mu_x
    return r, t, s


@dataclass(frozen=True, eq=False)  # holds arrays: compare fields explicitly
class Alignment(_ToDict):
    """gt ~ scale * rotation @ est + translation. rotation (3, 3), translation (3,)."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    method: str

    def apply(self, traj: Trajectory) -> Trajectory:
        """The trajectory moved into the ground-truth frame (positions scaled, orientations rotated)."""
        p = self.scale * traj.positions_m @ self.rotation.T + self.translation
        r = Rotation.from_matrix(self.rotation) * Rotation.from_quat(traj.quaternions_xyzw)
        return Trajectory(traj.timestamps_s, p, r.as_quat())


def align(gt: Trajectory, est: Trajectory, method: Literal["sim3", "se3"] = "sim3") -> Alignment:
    """Align the associated (equal-length) ``est`` to ``gt`` by positions: Sim(3) (with scale) or SE(3)."""
    if method not in ("sim3", "se3"):
        raise InvalidInputError(f"align method must be 'sim3' or 'se3', got {method!r}")
    if len(gt) != len(est):
        raise InvalidInputError(f"align needs matched trajectories, got {len(gt)} and {len(est)} poses; use matched()")
    r, t, s = umeyama_alignment(est.positions_m, gt.positions_m, with_scale=(method == "sim3"))
    return Alignment(r, t, s, method)


_align = align  # run_eval's keyword ``align`` shadows the function name


def scale_error(gt: Trajectory, est: Trajectory) -> float:
    """Sim(3) scale minus one of a METRIC estimate (matched trajectories). Positive: est is too small."""
    return align(gt, est, "sim3").scale - 1.0


# --- errors ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ErrorStats(_ToDict):
    """Summary of N error values (metres or degrees)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    count: int

    @classmethod
    def of(cls, errors: np.ndarray) -> "ErrorStats":
        e = np.asarray(errors, dtype=np.float64)
        if e.size == 0:
            raise InvalidInputError("no error values to summarise")
        return cls(float(np.sqrt(np.mean(e**2))), float(e.mean()), float(np.median(e)), float(e.std()),
                   float(e.min()), float(e.max()), int(e.size))


def ate(gt: Trajectory, est_aligned: Trajectory) -> ErrorStats:
    """Absolute trajectory error of matched, already-aligned trajectories: ||p_gt - p_est|| (metres)."""
    if len(gt) != len(est_aligned):
        raise InvalidInputError(f"ate needs matched trajectories, got {len(gt)} and {len(est_aligned)} poses")
    return ErrorStats.of(np.linalg.norm(gt.positions_m - est_aligned.positions_m, axis=1))


def ate_rmse(gt: Trajectory, est_aligned: Trajectory) -> float:
    return ate(gt, est_aligned).rmse


@dataclass(frozen=True)
class RpeResult(_ToDict):
    """Relative pose error over pose pairs ``delta`` apart (``delta_unit`` "frames" or "m")."""

    delta: float
    delta_unit: str
    translation_m: ErrorStats
    rotation_deg: ErrorStats


def _pairs(gt: Trajectory, delta: float, unit: str) -> tuple[np.ndarray, np.ndarray]:
    n = len(gt)
    if unit == "frames":
        k = int(delta)
        if k != delta or k < 1:
            raise InvalidInputError(f"delta in frames must be an integer >= 1, got {delta!r}")
        i = np.arange(max(n - k, 0))
        return i, i + k
    if unit == "m":
        positive_float("delta", delta)
        dist = gt.cumulative_distance_m()
        j = np.searchsorted(dist, dist + delta, side="left")
        keep = j < n
        return np.flatnonzero(keep), j[keep]
    raise InvalidInputError(f"delta_unit must be 'frames' or 'm', got {unit!r}")


def rpe(gt: Trajectory, est_aligned: Trajectory, delta: float = 1, delta_unit: str = "frames") -> RpeResult:
    """RPE of matched, aligned trajectories: E = (G_i^-1 G_j)^-1 (P_i^-1 P_j) for pose pairs delta apart
    (delta measured on the ground truth: in frames, or in metres travelled). Translation |t(E)|, rotation angle."""
    if len(gt) != len(est_aligned):
        raise InvalidInputError(f"rpe needs matched trajectories, got {len(gt)} and {len(est_aligned)} poses")
    i, j = _pairs(gt, delta, delta_unit)
    if i.size == 0:
        raise InvalidInputError(f"no pose pairs {delta} {delta_unit} apart in a trajectory of {len(gt)} poses")
    trans, angle = np.empty(i.size), np.empty(i.size)
    for start in range(0, i.size, _CHUNK):  # in chunks: memory stays bounded for a million poses
        sl = slice(start, start + _CHUNK)
        g_rel = invert_rigid(_world_from_cam(gt, i[sl])) @ _world_from_cam(gt, j[sl])
        p_rel = invert_rigid(_world_from_cam(est_aligned, i[sl])) @ _world_from_cam(est_aligned, j[sl])
        e = invert_rigid(g_rel) @ p_rel
        trans[sl] = np.linalg.norm(e[:, :3, 3], axis=1)
        cos = np.clip((np.trace(e[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
        angle[sl] = np.degrees(np.arccos(cos))
    return RpeResult(float(delta), delta_unit, ErrorStats.of(trans), ErrorStats.of(angle))


def _world_from_cam(traj: Trajectory, idx: np.ndarray) -> np.ndarray:
    """(len(idx), 4, 4) world_from_cam of the poses at ``idx``."""
    out = np.tile(np.eye(4), (len(idx), 1, 1))
    out[:, :3, :3] = Rotation.from_quat(traj.quaternions_xyzw[idx]).as_matrix()
    out[:, :3, 3] = traj.positions_m[idx]
    return out


# --- scale drift -----------------------------------------------------------------------------------------
class ScaleDriftStatus(enum.Enum):
    OK = "ok"
    TOO_FEW_WINDOWS = "too_few_windows"


@dataclass(frozen=True, eq=False)  # holds arrays: compare fields explicitly
class ScaleDriftResult(_ToDict):
    """Local Sim(3) scales over sliding windows and their linear trend against distance travelled.

    window_centres_m: (K,) mean ground-truth distance travelled in each window; scales: (K,) local Sim(3) scale
    (est -> gt). The fit is scale(d) = intercept + slope_per_m * d; drift_percent_per_m = 100 * slope / intercept
    (per cent of the initial scale, per metre travelled). NaN when status is not OK.
    """

    status: ScaleDriftStatus
    reason: str
    window: float
    window_unit: str
    window_centres_m: np.ndarray
    scales: np.ndarray
    slope_per_m: float
    intercept: float
    drift_percent_per_m: float


def scale_drift(gt: Trajectory, est: Trajectory, window: float, *, window_unit: str = "m",
                step: float | None = None, min_poses: int = 5) -> ScaleDriftResult:
    """Sim(3) scale of matched ``est`` to ``gt`` over sliding windows of ``window`` metres (ground-truth distance
    travelled, ``window_unit="m"``) or seconds (``"s"``), advanced by ``step`` (default window / 2)."""
    if len(gt) != len(est):
        raise InvalidInputError(f"scale_drift needs matched trajectories, got {len(gt)} and {len(est)} poses")
    window = positive_float("window", window)
    step = window / 2.0 if step is None else positive_float("step", step)
    if window_unit == "m":
        axis = gt.cumulative_distance_m()
    elif window_unit == "s":
        axis = gt.timestamps_s - gt.timestamps_s[0] if len(gt) else np.zeros(0)
    else:
        raise InvalidInputError(f"window_unit must be 'm' or 's', got {window_unit!r}")
    dist = gt.cumulative_distance_m()
    centres, scales = [], []
    start = 0.0
    while len(axis) and start + window <= axis[-1] + 1e-12:
        idx = np.flatnonzero((axis >= start) & (axis <= start + window))
        if idx.size >= max(min_poses, 3):
            try:
                _, _, s = umeyama_alignment(est.positions_m[idx], gt.positions_m[idx], with_scale=True)
            except InvalidInputError:
                s = None
            if s is not None:
                centres.append(float(dist[idx].mean()))
                scales.append(s)
        start += step
    c, s = np.asarray(centres), np.asarray(scales)
    if c.size < 2 or np.ptp(c) <= 0:
        return ScaleDriftResult(ScaleDriftStatus.TOO_FEW_WINDOWS,
                                f"{c.size} usable window(s) of {window} {window_unit}; need 2 (trajectory too short)",
                                window, window_unit, c, s, float("nan"), float("nan"), float("nan"))
    slope, intercept = np.polyfit(c, s, 1)
    return ScaleDriftResult(ScaleDriftStatus.OK, "", window, window_unit, c, s, float(slope), float(intercept),
                            float(100.0 * slope / intercept))


# --- one-call evaluation ---------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)  # holds arrays: compare fields explicitly
class EvaluationResult(_ToDict):
    """Everything ``slamscale eval GT EST`` reports. ``scale_error`` = sim3_scale - 1 (meaningful when the
    estimate claims to be metric); ATE and RPE use the ``align`` method's alignment."""

    gt_path: str
    est_path: str
    n_gt: int
    n_est: int
    n_matched: int
    max_difference_s: float
    align: str
    alignment: Alignment
    sim3_scale: float
    scale_error: float
    ate_m: ErrorStats
    rpe_1_frame: RpeResult
    scale_drift: ScaleDriftResult


def run_eval(gt_path: str | Path, est_path: str | Path, *, max_difference_s: float = 0.01,
             align: Literal["sim3", "se3"] = "sim3", scale_drift_window_m: float | None = None,
             duplicates: str = "error") -> EvaluationResult:
    """Read two TUM files, then :func:`evaluate` them.

    ``duplicates`` is passed to Trajectory.read_tum ("error" or "keep_first").
    """
    gt_all = Trajectory.read_tum(gt_path, duplicates=duplicates)
    est_all = Trajectory.read_tum(est_path, duplicates=duplicates)
    return evaluate(gt_all, est_all, max_difference_s=max_difference_s, align=align,
                    scale_drift_window_m=scale_drift_window_m, gt_name=str(gt_path), est_name=str(est_path))


def evaluate(gt_all: Trajectory, est_all: Trajectory, *, max_difference_s: float = 0.01,
             align: Literal["sim3", "se3"] = "sim3", scale_drift_window_m: float | None = None,
             gt_name: str = "ground truth", est_name: str = "estimate") -> EvaluationResult:
    """Associate, align and compute ATE, RPE (1 frame), scale error and scale drift.

    The drift window defaults to a quarter of the matched ground truth's path length (step: half a window).
    """
    gt, est = matched(gt_all, est_all, max_difference_s)
    alignment = _align(gt, est, align)
    sim3 = alignment if align == "sim3" else _align(gt, est, "sim3")
    est_aligned = alignment.apply(est)
    window = scale_drift_window_m if scale_drift_window_m is not None else max(gt.path_length_m() / 4.0, 1e-9)
    logger.info("matched %d of %d estimated poses", len(gt), len(est_all))
    return EvaluationResult(
        gt_name, est_name, len(gt_all), len(est_all), len(gt), max_difference_s, align, alignment,
        sim3.scale, sim3.scale - 1.0, ate(gt, est_aligned), rpe(gt, est_aligned, 1, "frames"),
        scale_drift(gt, est, window),
    )


def format_table(result: EvaluationResult) -> str:
    """A plain-text table of an EvaluationResult for the CLI."""
    a, r, d = result.ate_m, result.rpe_1_frame, result.scale_drift
    rows = [
        ("ground truth", f"{result.gt_path} ({result.n_gt} poses)"),
        ("estimate", f"{result.est_path} ({result.n_est} poses)"),
        ("matched poses", f"{result.n_matched} (within {result.max_difference_s * 1000:g} ms)"),
        ("alignment", result.align),
        ("Sim(3) scale", f"{result.sim3_scale:.6f}"),
        ("scale error (s-1)", f"{result.scale_error * 100:+.3f} %"),
        ("ATE RMSE", f"{a.rmse * 100:.3f} cm"),
        ("ATE mean/median/max", f"{a.mean * 100:.3f} / {a.median * 100:.3f} / {a.max * 100:.3f} cm"),
        ("RPE (1 frame) trans", f"{r.translation_m.rmse * 100:.3f} cm RMSE"),
        ("RPE (1 frame) rot", f"{r.rotation_deg.rmse:.3f} deg RMSE"),
    ]
    if d.status is ScaleDriftStatus.OK:
        rows.append(("scale drift", f"{d.drift_percent_per_m:+.3f} %/m ({d.scales.size} windows of {d.window:.3g} m)"))
    else:
        rows.append(("scale drift", f"n/a: {d.reason}"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)
