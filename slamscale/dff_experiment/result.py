"""Summaries of the study: relative depth error per distance / range / phone, sigma honesty, scale-unit error (eq. 2)
with and without the focus-breathing correction, and the frozen result with ``to_dict`` and ``table``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from slamscale.config import to_mapping
from slamscale.dff import scale_unit_mm_per_px, scale_unit_breathing_error
from slamscale.lens import Sensor, ThinLens

__all__ = ["MethodResult", "DffExperimentResult", "summarise_method", "range_key"]


def range_key(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g}mm"


def _stat(x: np.ndarray, fn) -> float | None:
    x = x[np.isfinite(x)]
    return None if x.size == 0 else float(fn(x))


def _pct(x: float | None) -> float | None:
    return None if x is None else round(100.0 * x, 4)


@dataclass(frozen=True)
class MethodResult:
    """One method's errors. relative_errors: (N,) (estimate - u) / u, NaN when rejected; summary: JSON-ready."""

    key: str
    label: str
    calibration: str
    notes: tuple[str, ...]
    models: tuple[dict, ...]
    relative_errors: np.ndarray
    summary: dict


def _scale_errors(d_est: np.ndarray, u: np.ndarray, lens: ThinLens, sensor: Sensor, corrected: bool) -> np.ndarray:
    """Relative error of eq. (2)'s scale unit from the estimated distance vs the true s = u * pitch / v_true."""
    f = lens.focal_length_mm
    out = np.full(len(u), math.nan)
    for i, (d, ui) in enumerate(zip(d_est, u)):
        if math.isfinite(d) and d > f:
            s = scale_unit_mm_per_px(float(d), lens, sensor, breathing_corrected=corrected)
            s_true = ui * sensor.pixel_pitch_mm / lens.image_distance_mm(float(ui))
            out[i] = s / s_true - 1.0
    return out


def summarise_method(readout, u: np.ndarray, phones: np.ndarray, n_phones: int, ranges, lens: ThinLens,
                     sensor: Sensor) -> MethodResult:
    """Per-distance, per-phone and per-range statistics of one method (errors in percent in the summary)."""
    d = readout.distances_mm
    rel = (d - u) / u
    absr = np.abs(rel)
    per_distance = []
    for dist in np.unique(u):
        sel = u == dist
        phones_rows = []
        for ph in range(n_phones):
            s = sel & (phones == ph)
            phones_rows.append({"phone": ph, "mean_abs_rel_error_pct": _pct(_stat(absr[s], np.mean)),
                                "mean_rel_error_pct": _pct(_stat(rel[s], np.mean)),
                                "max_abs_rel_error_pct": _pct(_stat(absr[s], np.max))})
        per_distance.append({"distance_mm": float(dist), "n": int(sel.sum()),
                             "n_rejected": int((sel & ~np.isfinite(rel)).sum()),
                             "max_abs_rel_error_pct": _pct(_stat(absr[sel], np.max)),
                             "median_abs_rel_error_pct": _pct(_stat(absr[sel], np.median)),
                             "mean_rel_error_pct": _pct(_stat(rel[sel], np.mean)),
                             "per_phone": phones_rows})
    s_corr = _scale_errors(d, u, lens, sensor, True)
    s_paper = _scale_errors(d, u, lens, sensor, False)
    by_range = {}
    for lo, hi in ranges:
        sel = (u >= lo) & (u <= hi)
        phone_means = [abs(r["mean_abs_rel_error_pct"] or 0.0) for row in per_distance if lo <= row["distance_mm"] <= hi
                       for r in row["per_phone"] if r["mean_abs_rel_error_pct"] is not None]
        entry = {"n": int(sel.sum()), "n_rejected": int((sel & ~np.isfinite(rel)).sum()),
                 "max_abs_rel_error_pct": _pct(_stat(absr[sel], np.max)),
                 "median_abs_rel_error_pct": _pct(_stat(absr[sel], np.median)),
                 "p95_abs_rel_error_pct": _pct(_stat(absr[sel], lambda x: np.percentile(x, 95))),
                 "max_phone_mean_abs_rel_error_pct": max(phone_means) if phone_means else None,
                 "per_phone_max_abs_rel_error_pct": [_pct(_stat(absr[sel & (phones == ph)], np.max))
                                                     for ph in range(n_phones)],
                 "scale_unit_breathing_corrected": {
                     "max_abs_rel_error_pct": _pct(_stat(np.abs(s_corr[sel]), np.max)),
                     "median_abs_rel_error_pct": _pct(_stat(np.abs(s_corr[sel]), np.median))},
                 "scale_unit_paper_infinity_fov": {
                     "max_abs_rel_error_pct": _pct(_stat(np.abs(s_paper[sel]), np.max)),
                     "median_abs_rel_error_pct": _pct(_stat(np.abs(s_paper[sel]), np.median))}}
        by_range[range_key(lo, hi)] = entry
    summary: dict[str, Any] = {"ranges": by_range, "per_distance": per_distance}
    sig = readout.sigmas_mm
    if np.isfinite(sig).any():
        z = (d - u) / sig
        z = z[np.isfinite(z)]
        summary["sigma_honesty"] = {"n": int(z.size), "fraction_within_1_sigma": round(float(np.mean(np.abs(z) < 1)), 4),
                                    "fraction_within_2_sigma": round(float(np.mean(np.abs(z) < 2)), 4),
                                    "z_score_std": round(float(np.std(z)), 4),
                                    "median_relative_sigma_pct": _pct(_stat(sig / d, np.median)),
                                    "ideal": "0.683 within 1 sigma, 0.954 within 2, z std 1"}
    return MethodResult(readout.key, readout.label, readout.calibration, readout.notes, readout.models, rel, summary)


@dataclass(frozen=True)
class DffExperimentResult:
    """The whole study. test_distances_mm / test_phones: (N,) of the test measurements (the order of every
    method's ``relative_errors``). lens_curves: the Figure-2 data (JSON-ready); counts/timing: bookkeeping."""

    config: Any
    focal_length_mm: float
    test_distances_mm: np.ndarray
    test_phones: np.ndarray
    methods: tuple[MethodResult, ...]
    lens_curves: dict
    breathing: dict
    counts: dict
    timing_s: dict

    def method(self, key: str) -> MethodResult:
        for m in self.methods:
            if m.key == key:
                return m
        raise KeyError(f"no method {key!r}; have {[m.key for m in self.methods]}")

    def to_dict(self) -> dict:
        return {"config": to_mapping(self.config), "focal_length_mm": self.focal_length_mm,
                "methods": {m.key: {"label": m.label, "calibration_data": m.calibration, "notes": list(m.notes),
                                    "models": list(m.models), **m.summary} for m in self.methods},
                "lens_curves": self.lens_curves, "breathing": self.breathing, "counts": self.counts,
                "timing_s": self.timing_s}

    def table(self) -> str:
        """Per-range max / median |relative depth error| (%) per method, as the CLI prints it."""
        keys = list(self.methods[0].summary["ranges"])
        head = f"{'method':<48}" + "".join(f" {k + ' max':>14} {'median':>7} {'phone-mean max':>14}" for k in keys)
        lines = [head + f" {'rejected':>8}", "-" * (len(head) + 9)]
        for m in self.methods:
            row = f"{m.label:<48}"
            rej = 0
            for k in keys:
                r = m.summary["ranges"][k]
                f = lambda v: "   n/a" if v is None else f"{v:6.2f}"  # noqa: E731
                row += f" {f(r['max_abs_rel_error_pct']):>14} {f(r['median_abs_rel_error_pct']):>7} " \
                       f"{f(r['max_phone_mean_abs_rel_error_pct']):>14}"
            rej = int(np.sum(~np.isfinite(m.relative_errors)))
            lines.append(row + f" {rej:>8d}")
        lines.append("max: over every test measurement; median: of |error|; phone-mean max: the paper's Figure-3 "
                     "statistic (per phone and distance the mean |error|, max over both). Errors in %.")
        honest = [m for m in self.methods if "sigma_honesty" in m.summary]
        for m in honest:
            h = m.summary["sigma_honesty"]
            lines.append(f"{m.label}: {100 * h['fraction_within_1_sigma']:.1f} % within 1 sigma, "
                         f"{100 * h['fraction_within_2_sigma']:.1f} % within 2, z std {h['z_score_std']:.2f}")
        return "\n".join(lines)


def breathing_table(distances_mm, lens: ThinLens) -> dict:
    """f/(u - f) per distance: the relative error of the paper's infinity-fov scale unit at exact focus."""
    return {"description": "relative scale-unit error of eq. (2) with the infinity-focus fov: f/(u - f)",
            "per_distance": [{"distance_mm": float(u), "breathing_pct": round(100 * scale_unit_breathing_error(u, lens), 4)}
                             for u in distances_mm]}
