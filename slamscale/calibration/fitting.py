"""Fit a lens-position model to (distance_mm, position) samples; report residuals and relative depth errors.

Every least-squares fit works in position space (where the noise is: the AF's chosen lens position), starts from an
exact closed-form linear solution, and is refined by ``scipy.optimize.least_squares`` with a robust loss (default
``soft_l1``) whose ``f_scale`` is the stated ``position_sigma`` or, if none is stated, 1.4826 * MAD of the
closed-form residuals. A sample is counted as an outlier when its residual exceeds 3 * f_scale; outliers are left out
of the parameter sigmas but stay in the reported residuals.

Monotonicity (model-free, on all samples, also those a two-point model does not use; one sort, O(N log N)): after
sorting by distance, the per-distance median positions must move strictly in the model's direction; a step backwards
beyond the noise of the two medians (see ``_check_monotonic``; any step back if no sigma is stated) is a
CalibrationError naming the distances. With repeated samples per distance (the paper took 20)
the median absorbs a gross outlier; a lone sample that reverses the order is reported, not silently dropped.
A fit whose model is not valid over the samples (its infinity position among them: positions that run the wrong way
for the model) is refused with the largest position residual.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy.optimize import least_squares

from slamscale.validate import finite_array, positive_float
from slamscale.calibration._base import LensPositionModel, checked_range
from slamscale.calibration.models import (
    MODEL_NAMES,
    HyperbolicModel,
    HyperbolicOneStepModel,
    LinearDioptreModel,
    ThinLensActuatorModel,
    TwoPointThinLens,
)
from slamscale.errors import CalibrationError, InvalidInputError
from slamscale.stats import MAD_TO_STD

logger = logging.getLogger(__name__)

_LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")


@dataclass(frozen=True)
class CalibrationFit:
    """A fitted model and how well it explains its samples.

    distances_mm, positions, position_residuals, relative_depth_errors: (N,) float64, in the input order.
    position_residual = predicted position at the sample distance - observed position.
    relative_depth_error = (u predicted from the observed position - true u) / true u.
    parameter_sigmas: first-order standard errors from the inlier residuals (nan when there is no redundancy).
    """

    model: LensPositionModel
    distances_mm: np.ndarray
    positions: np.ndarray
    position_residuals: np.ndarray
    relative_depth_errors: np.ndarray
    rms_position_residual: float
    max_abs_relative_depth_error: float
    n_outliers: int
    parameter_sigmas: dict[str, float] = field(default_factory=dict)

    def report(self, max_rows: int = 40) -> str:
        """A small text table: parameters, then per distinct distance mean position, residual and depth error (at
        most ``max_rows`` distances, spread over the range)."""
        lines = [f"model {self.model.kind}: " + ", ".join(
            f"{k}={v}" for k, v in self.model.to_dict().items() if k != "model")]
        if self.parameter_sigmas:
            lines.append("sigmas: " + ", ".join(f"{k}={v:.3g}" for k, v in self.parameter_sigmas.items()))
        lines.append(f"{len(self.distances_mm)} samples, rms position residual {self.rms_position_residual:.4g}, "
                     f"max |relative depth error| {100 * self.max_abs_relative_depth_error:.3g} %, "
                     f"{self.n_outliers} outlier(s)")
        lines.append(f"{'distance_mm':>12} {'n':>3} {'position':>12} {'residual':>10} {'depth_err_%':>11}")
        dists, group = np.unique(self.distances_mm, return_inverse=True)
        counts = np.bincount(group)
        means = [np.bincount(group, weights=v) / counts
                 for v in (self.positions, self.position_residuals, self.relative_depth_errors)]
        shown = np.arange(dists.size)
        if dists.size > max_rows:
            shown = np.unique(np.linspace(0, dists.size - 1, max_rows).round().astype(int))
        for k in shown:
            lines.append(f"{dists[k]:12.2f} {int(counts[k]):3d} {means[0][k]:12.4f} {means[1][k]:10.4f} "
                         f"{100 * means[2][k]:11.3f}")
        if shown.size < dists.size:
            lines.append(f"({shown.size} of {dists.size} distinct distances shown, spread over the range)")
        return "\n".join(lines)


def _check_samples(distances_mm: Any, positions: Any) -> tuple[np.ndarray, np.ndarray]:
    u = finite_array("distances_mm", distances_mm, (None,))
    p = finite_array("positions", positions, (None,))
    if u.shape != p.shape:
        raise InvalidInputError(f"distances_mm {u.shape} and positions {p.shape} must have the same length")
    with np.errstate(divide="ignore", over="ignore"):
        bad = np.flatnonzero((u <= 0.0) | ~np.isfinite(1.0 / u))
    if bad.size:
        raise InvalidInputError(f"distances_mm must be > 0 (and not so small that 1/distance overflows); sample "
                                f"{bad[0]} is {float(u[bad[0]])!r}")
    return u.astype(np.float64), p.astype(np.float64)


def _require_samples(kind: str, u: np.ndarray, n_params: int, n_needed: int | None = None) -> None:
    """At least ``n_needed`` (default ``n_params``) distinct distances, else CalibrationError."""
    n_needed = n_params if n_needed is None else n_needed
    n_distinct = np.unique(u).size
    if n_distinct < n_needed:
        raise CalibrationError(
            f"{kind} has {n_params} parameters but got {u.size} sample(s) at {n_distinct} distinct distance(s); "
            f"need at least {n_needed} distinct distances"
        )


def _distance_medians(u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The distinct distances (increasing), the median of ``y`` at each and the sample counts: one sort,
    O(N log N)."""
    order = np.lexsort((y, u))
    us, ys = u[order], y[order]
    dists, start, counts = np.unique(us, return_index=True, return_counts=True)
    return dists, 0.5 * (ys[start + (counts - 1) // 2] + ys[start + counts // 2]), counts


def _check_monotonic(kind: str, u: np.ndarray, y: np.ndarray, direction: float, sigma: float | None) -> None:
    """``direction``: expected sign of dy/du. Raise CalibrationError on a step back beyond noise, naming the two
    distances and the size of the step (O(N log N) in the number of samples).

    With a stated ``sigma`` a step back is noise up to z times its own standard deviation (the two medians', each
    sigma / sqrt(n) times 1.25 for n >= 3 samples), with z = max(3, the normal quantile of 1 - 0.001 / K) for K
    steps: the whole check raises a false alarm on noise-only data with probability <= 0.1 % whether there are 10
    distances or a million. Without sigma any step back is refused.
    """
    dists, medians, counts = _distance_medians(u, y)
    steps = np.diff(medians) * direction
    if sigma:
        from scipy.special import ndtri

        spread = sigma / np.sqrt(counts) * np.where(counts >= 3, math.sqrt(math.pi / 2.0), 1.0)
        z = max(3.0, float(-ndtri(1e-3 / max(steps.size, 1))))  # the normal quantile of 1 - 0.001 / K
        tol = z * np.hypot(spread[:-1], spread[1:])
        bad = np.flatnonzero(steps <= -tol)
    else:
        tol = np.zeros(steps.size)
        bad = np.flatnonzero(steps <= 0.0)
    if bad.size:
        i = bad[0]
        raise CalibrationError(
            f"{kind}: lens positions are not monotonic in distance: median position {medians[i]:.6g} at "
            f"{dists[i]:.6g} mm, then {medians[i + 1]:.6g} at {dists[i + 1]:.6g} mm, a step of "
            f"{medians[i + 1] - medians[i]:+.3g} the wrong way (expected to {'grow' if direction > 0 else 'shrink'} "
            f"with distance, noise tolerance {tol[i]:.3g}; {bad.size} such step(s)); check the samples or state "
            "position_sigma if this is noise"
        )


def _refuse_misfit(kind: str, exc: CalibrationError, u: np.ndarray, resid: np.ndarray) -> CalibrationError:
    """A fitted model that is not valid over the samples (e.g. its infinity position falls among them): the samples
    run the wrong way for this model. The error shows the residuals that say so."""
    k = int(np.argmax(np.abs(resid)))
    return CalibrationError(
        f"{kind}: the samples do not follow this model: position residual {resid[k]:+.4g} at {u[k]:.6g} mm "
        f"(rms {float(np.sqrt(np.mean(resid ** 2))):.4g}), and the fitted model is not valid over them "
        f"({str(exc).split('; ')[0]}); "
        "check the distance and position columns, or choose another model"
    )


@dataclass(frozen=True)
class _Problem:
    """One least-squares problem in fit space: y_pred = predict(params, w) with y the (normalised) position."""

    names: tuple[str, ...]
    predict: Callable[[np.ndarray, np.ndarray], np.ndarray]
    initial: np.ndarray
    build: Callable[[np.ndarray, tuple[float, float]], LensPositionModel]


def _linear_init(w: np.ndarray, y: np.ndarray, basis: np.ndarray) -> np.ndarray:
    try:
        coef, *_ = np.linalg.lstsq(np.column_stack([basis, np.ones_like(w)]), y, rcond=None)
    except np.linalg.LinAlgError as exc:
        raise CalibrationError(f"the closed-form fit failed ({exc}); the samples span too wide a range of numbers") \
            from None
    return coef  # (slope, intercept)


def _extension(f: float, w: np.ndarray) -> np.ndarray:
    return f * f * w / (1.0 - f * w)


def _problem(kind: str, w: np.ndarray, y: np.ndarray, f: float | None, quadratic: bool,
             reference_distance_mm: float) -> _Problem:
    if kind == "hyperbolic":
        slope, icpt = _linear_init(w, y, w)
        return _Problem(("a", "b"), lambda x, w: x[0] * w + x[1], np.array([slope, icpt]),
                        lambda x, r: HyperbolicModel(x[0], x[1], r))
    if kind == "hyperbolic-one-step":
        slope, icpt = _linear_init(w, y, w)
        return _Problem(("a", "c"), lambda x, w: x[0] * w + x[1], np.array([slope, icpt]),
                        lambda x, r: HyperbolicOneStepModel(x[0], x[1], reference_distance_mm, r))
    if kind == "linear-dioptre":
        slope, icpt = _linear_init(w, y, w)
        if slope == 0.0:
            raise CalibrationError("linear-dioptre: positions do not change with distance")
        return _Problem(("gain_dioptres_per_position", "position_at_infinity"),
                        lambda x, w: x[1] + 1000.0 * w / x[0], np.array([1000.0 / slope, icpt]),
                        lambda x, r: LinearDioptreModel(x[0], x[1], r))
    if kind == "thin-lens-actuator":
        if f is None:
            raise InvalidInputError("thin-lens-actuator needs focal_length_mm (the lens focal length in mm)")
        if np.any(f * w >= 1.0):
            raise InvalidInputError(f"thin-lens-actuator: every distance must exceed focal_length_mm={f}")
        e = _extension(f, w)
        inv_gain, offset = _linear_init(w, y, e)
        if inv_gain == 0.0:
            raise CalibrationError("thin-lens-actuator: positions do not change with distance")
        x0 = np.array([1.0 / inv_gain, offset])
        if not quadratic:
            return _Problem(("gain_mm_per_position", "offset_position"), lambda x, w: x[1] + _extension(f, w) / x[0],
                            x0, lambda x, r: ThinLensActuatorModel(f, x[0], x[1], r))
        x0 = np.append(x0, 0.0)
        qa, qb, qc = np.polyfit(y, e, 2)  # e = A y^2 + B y + C: exact for the quadratic actuator
        disc = qb * qb - 4.0 * qa * qc
        if qa != 0.0 and disc >= 0.0:
            roots = (-qb + np.array([1.0, -1.0]) * math.sqrt(disc)) / (2.0 * qa)
            o = float(roots[np.argmin(np.abs(roots - offset))])
            x0 = np.array([qb + 2.0 * qa * o, o, qa])

        def predict(x: np.ndarray, w: np.ndarray) -> np.ndarray:
            ext = _extension(f, w)
            root = np.sqrt(np.maximum(x[0] * x[0] + 4.0 * x[2] * ext, 0.0))
            return x[1] + 2.0 * ext / (x[0] + np.copysign(root, x[0]))

        return _Problem(("gain_mm_per_position", "offset_position", "quadratic_mm_per_position2"), predict, x0,
                        lambda x, r: ThinLensActuatorModel(f, x[0], x[1], r, x[2]))
    raise InvalidInputError(f"unknown calibration model {kind!r}; choose one of {MODEL_NAMES}")


def _numeric_jacobian(problem: _Problem, x: np.ndarray, w: np.ndarray) -> np.ndarray:
    jac = np.empty((w.size, x.size))
    for j in range(x.size):
        h = 1e-6 * max(abs(x[j]), 1e-12)
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        jac[:, j] = (problem.predict(xp, w) - problem.predict(xm, w)) / (2.0 * h)
    return jac


#: the options that only some kinds take (every kind takes position_sigma and position_range)
_KIND_OPTIONS = {
    "two-point": ("near_distance_mm", "far_distance_mm"),
    "thin-lens-actuator": ("quadratic",),
    "hyperbolic-one-step": ("reference_positions", "reference_distance_mm"),
}


def fit_calibration(kind: str, distances_mm: Any, positions: Any, *, focal_length_mm: float | None = None,
                    position_sigma: float | None = None, loss: str = "soft_l1",
                    position_range: tuple[float, float] | None = None, quadratic: bool = False,
                    reference_positions: Any = None, reference_distance_mm: float | None = None,
                    near_distance_mm: float | None = None, far_distance_mm: float | None = None) -> CalibrationFit:
    """Fit model ``kind`` (one of MODEL_NAMES) to samples ``distances_mm`` (N,) and ``positions`` (N,).

    ``focal_length_mm`` is required by "two-point" and "thin-lens-actuator" and ignored by the others.
    Every kind: ``position_sigma`` (position noise, sets the robust f_scale and monotonicity tolerance),
    ``position_range`` (default: covers the inlier positions and the predictions at the nearest and farthest sample
    distances); every kind but "two-point": ``loss`` (least_squares loss, default "soft_l1"). Per kind:
    "hyperbolic-one-step": ``reference_positions`` (each sample's unit m_ref, (N,) or scalar; required) and
    ``reference_distance_mm`` (default 70); "thin-lens-actuator": ``quadratic`` (adds a q (p - offset)^2 actuator
    term; needs >= 4 distinct distances); "two-point": ``near_distance_mm``/``far_distance_mm`` to choose two of more
    distances. An option of another kind is an InvalidInputError.
    """
    if kind not in MODEL_NAMES:
        raise InvalidInputError(f"unknown calibration model {kind!r}; choose one of {MODEL_NAMES}")
    given = {"quadratic": quadratic or None, "reference_positions": reference_positions,
             "reference_distance_mm": reference_distance_mm, "near_distance_mm": near_distance_mm,
             "far_distance_mm": far_distance_mm}
    unknown = sorted(k for k, v in given.items() if v is not None and k not in _KIND_OPTIONS.get(kind, ()))
    if unknown:
        raise InvalidInputError(f"unknown option(s) for {kind}: {unknown}")
    u, p = _check_samples(distances_mm, positions)
    f = None if focal_length_mm is None else positive_float("focal_length_mm", focal_length_mm)
    if kind in ("two-point", "thin-lens-actuator") and f is None:
        raise InvalidInputError(f"{kind} needs focal_length_mm (the lens focal length in mm)")
    if kind not in ("two-point", "thin-lens-actuator") and f is not None:
        logger.debug("focal_length_mm=%s is not used by the %s model", f, kind)
    sigma = None if position_sigma is None else positive_float("position_sigma", position_sigma)
    rng = None if position_range is None else checked_range("position_range", position_range)
    if kind == "two-point":
        return _fit_two_point(u, p, f, sigma, near_distance_mm, far_distance_mm, rng)
    if loss not in _LOSSES:
        raise InvalidInputError(f"loss must be one of {_LOSSES}, got {loss!r}")
    y, ref_d = p, 70.0
    if kind == "hyperbolic-one-step":
        y, ref_d = _one_step_space(p, reference_positions, reference_distance_mm)
    n_params = 3 if quadratic else 2
    _require_samples(kind, u, n_params, n_params + 1 if quadratic else n_params)
    w = 1.0 / u
    problem = _problem(kind, w, y, f, quadratic, ref_d)
    x, y_pred, outlier, sigmas = _robust_fit(kind, problem, u, w, y, sigma, loss, n_params)
    if quadratic and not abs(x[2]) > 2.0 * sigmas.get("quadratic_mm_per_position2", math.nan):
        logger.warning("thin-lens-actuator: quadratic term %.3g is not significant (sigma %.3g); prefer the "
                       "two-parameter model", x[2], sigmas.get("quadratic_mm_per_position2", math.nan))
    if rng is None:  # the inlier positions and the predictions at the nearest and farthest distances
        cover = np.concatenate([y[~outlier], problem.predict(x, np.array([w.max(), w.min()]))])
        rng = (float(cover.min()), float(cover.max()))
    try:
        model = problem.build(x, rng)
    except CalibrationError as exc:
        raise _refuse_misfit(kind, exc, u, y_pred - y) from None
    return _summarise(model, u, p, y, y_pred, outlier, sigmas)


def _one_step_space(p: np.ndarray, reference_positions: Any, reference_distance_mm: float | None
                    ) -> tuple[np.ndarray, float]:
    """The one-step model's fit space: dm = m_ref - m (the paper's sign convention), and the reference distance."""
    if reference_positions is None:
        raise InvalidInputError("hyperbolic-one-step needs reference_positions (each sample's unit m_ref)")
    m_ref = finite_array("reference_positions", reference_positions)
    if m_ref.shape not in ((), p.shape):
        raise InvalidInputError(f"reference_positions must be a scalar or match positions {p.shape}, "
                                f"got shape {m_ref.shape}")
    ref_d = positive_float("reference_distance_mm", 70.0 if reference_distance_mm is None else reference_distance_mm)
    return m_ref - p, ref_d


def _robust_fit(kind: str, problem: _Problem, u: np.ndarray, w: np.ndarray, y: np.ndarray, sigma: float | None,
                loss: str, n_params: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, float]]:
    """The robust least-squares fit from the closed-form start: (parameters, prediction, outlier mask, parameter
    sigmas). Refuses samples that are not monotonic or that this model cannot follow (CalibrationError)."""
    r0 = problem.predict(problem.initial, w) - y
    if not np.all(np.isfinite(r0)):
        raise CalibrationError(f"{kind}: the closed-form initial fit is not finite; the samples do not fit this model")
    y_near, y_far = problem.predict(problem.initial, np.array([w.max(), w.min()]))
    _check_monotonic(kind, u, y, 1.0 if y_far > y_near else -1.0, sigma)
    span = float(np.ptp(y)) or 1.0
    mad = MAD_TO_STD * float(np.median(np.abs(r0 - np.median(r0))))
    f_scale = sigma if sigma is not None else max(mad, 1e-9 * span)
    try:
        result = least_squares(lambda x: problem.predict(x, w) - y, problem.initial, loss=loss, f_scale=f_scale,
                               x_scale="jac", ftol=1e-14, xtol=1e-14, gtol=1e-14, max_nfev=2000)
    except ValueError as exc:
        raise CalibrationError(f"{kind}: least-squares fit failed: {exc}") from None
    x = result.x
    y_pred = problem.predict(x, w)
    resid = y_pred - y
    outlier = np.abs(resid) > 3.0 * f_scale
    inl = ~outlier
    if inl.sum() < n_params or np.unique(u[inl]).size < n_params:
        raise CalibrationError(f"{kind}: {int(outlier.sum())} of {u.size} samples are outliers (|residual| > "
                               f"{3 * f_scale:.3g}); the samples do not follow this model")
    return x, y_pred, outlier, _parameter_sigmas(problem, x, w[inl], resid[inl], n_params)


def _parameter_sigmas(problem: _Problem, x: np.ndarray, w: np.ndarray, resid: np.ndarray,
                      n_params: int) -> dict[str, float]:
    """First-order parameter sigmas from the inliers' Jacobian and residual variance (NaN when singular)."""
    dof = resid.size - n_params
    jac = _numeric_jacobian(problem, x, w)
    try:
        cov = np.linalg.inv(jac.T @ jac) * (float(np.sum(resid ** 2)) / dof if dof > 0 else math.nan)
    except np.linalg.LinAlgError:
        return {n: math.nan for n in problem.names}
    return {n: float(math.sqrt(abs(cov[i, i]))) for i, n in enumerate(problem.names)}


def _fit_two_point(u: np.ndarray, p: np.ndarray, f: float | None, sigma: float | None, near: float | None,
                   far: float | None, position_range: tuple[float, float] | None) -> CalibrationFit:
    """The paper's mode 1 through two distances (each its median position); every sample is checked for
    monotonicity, not only the two the model goes through."""
    _require_samples("two-point", u, 2)
    dists = np.unique(u)
    if near is None and far is None:
        if dists.size != 2:
            raise CalibrationError(
                f"two-point uses exactly two calibration distances, got {dists.size} ({dists[:6]} ...); pass "
                "near_distance_mm= and far_distance_mm= to choose two of them"
            )
        near, far = dists
    chosen = []
    for name, d in (("near_distance_mm", near), ("far_distance_mm", far)):
        d = positive_float(name, d)
        sel = np.abs(u - d) <= 1e-9 * d
        if not sel.any():
            raise CalibrationError(f"two-point: no sample at {name}={d} mm; sample distances: {dists}")
        chosen.append((d, float(np.median(p[sel]))))
    model = TwoPointThinLens.from_two_focusings(f, chosen[0], chosen[1], position_range=position_range)
    y_pred = np.array([model._position_from_inverse_distance(wi) for wi in 1.0 / u])
    _check_monotonic("two-point", u, p, 1.0 if y_pred[np.argmax(u)] > y_pred[np.argmin(u)] else -1.0, sigma)
    return _summarise(model, u, p, p, y_pred, np.zeros(u.size, bool), {})


def _summarise(model: LensPositionModel, u: np.ndarray, p: np.ndarray, y: np.ndarray, y_pred: np.ndarray,
               outlier: np.ndarray, sigmas: dict[str, float]) -> CalibrationFit:
    """Residuals from fit-space ``y`` (positions, or dm = m_ref - m for one-step) and its prediction ``y_pred``."""
    if isinstance(model, HyperbolicOneStepModel):
        resid = y - y_pred  # position residual = (m_ref - dm_pred) - (m_ref - dm_obs)
        w_obs = (y - model.c) / model.a
    else:
        resid = y_pred - y
        w_obs = np.array([model._inverse_distance(float(pi)) for pi in p])
    with np.errstate(divide="ignore"):
        u_obs = np.where(w_obs > 0, 1.0 / np.where(w_obs > 0, w_obs, 1.0), np.inf)
    rel = (u_obs - u) / u
    return CalibrationFit(
        model=model,
        distances_mm=u.copy(),
        positions=p.copy(),
        position_residuals=resid,
        relative_depth_errors=rel,
        rms_position_residual=float(np.sqrt(np.mean(resid ** 2))),
        max_abs_relative_depth_error=float(np.max(np.abs(rel))),
        n_outliers=int(outlier.sum()),
        parameter_sigmas=sigmas,
    )


def per_unit_reference_positions(distances_mm: Any, positions: Any, unit_ids: Any, *,
                                 reference_distance_mm: float = 70.0) -> np.ndarray:
    """Each sample's unit m_ref: the mean position of that unit's samples at ``reference_distance_mm``. (N,)."""
    u, p = _check_samples(distances_mm, positions)
    ids = np.asarray(unit_ids)
    if ids.shape != u.shape:
        raise InvalidInputError(f"unit_ids {ids.shape} must match distances_mm {u.shape}")
    ref = positive_float("reference_distance_mm", reference_distance_mm)
    out = np.empty_like(p)
    for unit in np.unique(ids):
        mine = ids == unit
        at_ref = mine & (np.abs(u - ref) <= 1e-9 * ref)
        if not at_ref.any():
            raise CalibrationError(f"unit {unit!r} has no sample at the reference distance {ref} mm")
        out[mine] = float(np.mean(p[at_ref]))
    return out
