"""Tests for slamscale.calibration: five lens-position models, fitting, JSON and CSV I/O, real-calibration presets."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from slamscale.calibration import (
    MODEL_NAMES,
    HyperbolicModel,
    HyperbolicOneStepModel,
    LensPositionModel,
    LinearDioptreModel,
    ThinLensActuatorModel,
    TwoPointThinLens,
    fit_calibration,
    load_calibration,
    per_unit_reference_positions,
    range_tolerance,
    read_samples_csv,
    read_unit_samples_csv,
    save_calibration,
)
from slamscale.errors import CalibrationError, DataFormatError, InvalidInputError, OutOfRangeError
from tests.conftest import shared_path

F_MM = 5.2  # N900 focal length
DISTANCES_MM = np.array([70.0, 85.0, 100.0, 125.0, 150.0, 200.0, 250.0, 300.0, 400.0, 500.0])


def _truth_models() -> dict[str, LensPositionModel]:
    """One known model per kind, N900-like (count grows toward near focus)."""
    thin = ThinLensActuatorModel(F_MM, 0.00093, 234.0, (234.0, 900.0))
    return {
        "two-point": TwoPointThinLens.from_two_focusings(F_MM, (70.0, thin.lens_position(70.0)),
                                                         (250.0, thin.lens_position(250.0))),
        "hyperbolic": HyperbolicModel(31746.0, 227.0, (227.0, 900.0)),
        "hyperbolic-one-step": HyperbolicOneStepModel(-31746.0, 31746.0 / 70.0, 70.0, (0.0, 453.5),
                                                      reference_position=680.5),
        "linear-dioptre": LinearDioptreModel.fcam_n900(),
        "thin-lens-actuator": thin,
    }


def _inner_positions(model: LensPositionModel, n: int = 7) -> np.ndarray:
    lo, hi = model.position_range
    return np.linspace(lo + 0.01 * (hi - lo), hi - 0.01 * (hi - lo), n)


def _fit_kwargs(kind: str, truth: LensPositionModel, distances: np.ndarray) -> dict:
    kw: dict = {"focal_length_mm": F_MM}
    if kind == "hyperbolic-one-step":
        kw["reference_positions"] = truth.lens_position(70.0)
    if kind == "two-point":
        kw.update(near_distance_mm=70.0, far_distance_mm=250.0)
    return kw


def _params(model: LensPositionModel) -> np.ndarray:
    d = model.to_dict()
    return np.array([v for k, v in d.items() if k not in ("model", "position_range", "offset_range",
                                                           "reference_position", "focal_length_mm",
                                                           "reference_distance_mm")], dtype=float)


# --- noise-free recovery --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", MODEL_NAMES)
def test_noise_free_recovery(kind):
    truth = _truth_models()[kind]
    positions = np.array([truth.lens_position(u) for u in DISTANCES_MM])
    fit = fit_calibration(kind, DISTANCES_MM, positions, **_fit_kwargs(kind, truth, DISTANCES_MM))
    model = fit.model
    if kind == "hyperbolic-one-step":
        model = model.with_user_reference(truth.reference_position)
    np.testing.assert_allclose(_params(model), _params(truth), rtol=1e-9, atol=1e-12)
    assert fit.rms_position_residual < 1e-9 * np.ptp(positions)
    assert fit.max_abs_relative_depth_error < 1e-9
    assert fit.n_outliers == 0
    for u in DISTANCES_MM:
        assert model.object_distance_mm(truth.lens_position(u)) == pytest.approx(u, rel=1e-9)


@pytest.mark.parametrize("kind", ["hyperbolic", "linear-dioptre", "thin-lens-actuator"])
def test_noise_free_recovery_reversed_driver(kind):
    """A driver whose count shrinks toward near focus (mirror image of the N900)."""
    truth = {
        "hyperbolic": HyperbolicModel(-31746.0, 900.0, (200.0, 900.0)),
        "linear-dioptre": LinearDioptreModel(-0.0315, 900.0, (250.0, 900.0)),
        "thin-lens-actuator": ThinLensActuatorModel(F_MM, -0.00093, 900.0, (200.0, 900.0)),
    }[kind]
    positions = np.array([truth.lens_position(u) for u in DISTANCES_MM])
    assert np.all(np.diff(positions) > 0)  # grows with distance: the reversed direction
    fit = fit_calibration(kind, DISTANCES_MM, positions, focal_length_mm=F_MM)
    np.testing.assert_allclose(_params(fit.model), _params(truth), rtol=1e-9)


def test_two_point_matches_paper_equations_and_reversed_sign():
    thin = ThinLensActuatorModel(F_MM, -0.00093, 900.0, (200.0, 900.0))
    m70, m250 = thin.lens_position(70.0), thin.lens_position(250.0)
    tp = TwoPointThinLens.from_two_focusings(F_MM, (250.0, m250), (70.0, m70))  # order does not matter
    v = lambda u: F_MM * u / (u - F_MM)  # noqa: E731 - eq. (1)
    assert tp.v0_mm == pytest.approx(v(250.0), rel=1e-12)
    assert tp.m0 == m250
    assert tp.unit_mm_per_position == pytest.approx((v(70.0) - v(250.0)) / (m70 - m250), rel=1e-12)
    assert tp.unit_mm_per_position < 0
    for p in _inner_positions(tp):
        assert tp.object_distance_mm(p) == pytest.approx(thin.object_distance_mm(p), rel=1e-9)
    assert tp.distance_range_mm[0] == pytest.approx(70.0) and tp.distance_range_mm[1] == math.inf


def test_quadratic_actuator_noise_free_and_sample_count():
    truth = ThinLensActuatorModel(F_MM, 0.00093, 234.0, (234.0, 800.0), quadratic_mm_per_position2=2e-7)
    positions = np.array([truth.lens_position(u) for u in DISTANCES_MM])
    fit = fit_calibration("thin-lens-actuator", DISTANCES_MM, positions, focal_length_mm=F_MM, quadratic=True)
    np.testing.assert_allclose(_params(fit.model), _params(truth), rtol=1e-8)
    with pytest.raises(CalibrationError, match="3 parameters"):
        fit_calibration("thin-lens-actuator", DISTANCES_MM[:3], positions[:3], focal_length_mm=F_MM, quadratic=True)


def test_one_step_pooled_units_and_personalisation():
    """Units differ by a constant offset b_i; normalising by each unit's own 70 mm reading removes it."""
    a = 31746.0
    offsets = np.array([220.0, 227.0, 240.0, 251.0])
    u = np.tile(DISTANCES_MM, offsets.size)
    unit = np.repeat(np.arange(offsets.size), DISTANCES_MM.size)
    m = a / u + offsets[unit]
    m_ref = per_unit_reference_positions(u, m, unit, reference_distance_mm=70.0)
    np.testing.assert_allclose(m_ref, a / 70.0 + offsets[unit], rtol=1e-12)
    fit = fit_calibration("hyperbolic-one-step", u, m, reference_positions=m_ref, reference_distance_mm=70.0)
    pooled = fit.model
    assert pooled.a == pytest.approx(-a, rel=1e-9) and pooled.c == pytest.approx(a / 70.0, rel=1e-9)
    with pytest.raises(CalibrationError, match="with_user_reference"):
        pooled.object_distance_mm(500.0)
    new_unit = pooled.with_user_reference(a / 70.0 + 233.0)  # a unit not in the pool, focused once at 70 mm
    for d in (70.0, 120.0, 480.0):
        assert new_unit.object_distance_mm(a / d + 233.0) == pytest.approx(d, rel=1e-9)
        assert new_unit.lens_position(d) == pytest.approx(a / d + 233.0, rel=1e-12)
    assert pooled.distance_from_offset_mm(pooled.a / 300.0 + pooled.c) == pytest.approx(300.0, rel=1e-12)
    # without normalisation the pooled units do not follow one hyperbola within 1 count (the paper's motivation)
    with pytest.raises(CalibrationError, match="outliers"):
        fit_calibration("hyperbolic", u, m, position_sigma=1.0)


def test_one_step_sign_convention_reversed_driver():
    u = DISTANCES_MM
    m = -31746.0 / u + 900.0  # count shrinks toward near focus
    fit = fit_calibration("hyperbolic-one-step", u, m, reference_positions=-31746.0 / 70.0 + 900.0)
    assert fit.model.a > 0  # dm = m_ref - m <= 0 beyond 70 mm, so a > 0
    assert fit.model.offset_range[1] == pytest.approx(0.0, abs=1e-9)


# --- noisy tier -------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["hyperbolic", "linear-dioptre", "hyperbolic-one-step", "thin-lens-actuator"])
def test_noisy_recovery(kind, rng):
    truth = _truth_models()[kind]
    u = np.repeat(DISTANCES_MM, 3)
    positions = np.array([truth.lens_position(d) for d in u]) + rng.normal(0.0, 1.0, u.size)
    fit = fit_calibration(kind, u, positions, position_sigma=1.0, **_fit_kwargs(kind, truth, u))
    names = list(fit.parameter_sigmas)
    got = np.array([getattr(fit.model, n) for n in names])
    want = np.array([getattr(truth, n) for n in names])
    sig = np.array([fit.parameter_sigmas[n] for n in names])
    assert np.all(np.abs(got - want) < 5.0 * sig), (got, want, sig)  # 5 sigma: honest sigmas
    assert np.all(np.abs(got - want) < 0.02 * np.abs(want) + 2.0)  # loose absolute tier
    assert fit.max_abs_relative_depth_error < 0.06
    assert 0.5 < fit.rms_position_residual < 1.5


def test_noisy_two_point_paper_protocol(rng):
    """Mode 1 as in the paper: 20 noisy focusings at 70 and at 250 mm, medians, then eqs. (1) and (3)."""
    truth = _truth_models()["thin-lens-actuator"]
    u = np.repeat([70.0, 250.0], 20)
    positions = np.array([truth.lens_position(d) for d in u]) + rng.normal(0.0, 1.0, u.size)
    model = fit_calibration("two-point", u, positions, focal_length_mm=F_MM).model
    assert model.unit_mm_per_position == pytest.approx(truth.gain_mm_per_position, rel=0.01)
    for d in DISTANCES_MM[1:]:  # 70 mm is the range edge: the noisy reading there is the default range end
        assert model.object_distance_mm(truth.lens_position(d)) == pytest.approx(d, rel=0.03)
    assert abs(max(model.position_range) - truth.lens_position(70.0)) < 1.0


def test_robust_loss_ignores_one_gross_outlier(rng):
    truth = _truth_models()["hyperbolic"]
    u = np.repeat(DISTANCES_MM, 3)
    positions = np.array([truth.lens_position(d) for d in u]) + rng.normal(0.0, 1.0, u.size)
    clean = fit_calibration("hyperbolic", u, positions, position_sigma=1.0).model
    positions[5] += 80.0
    robust = fit_calibration("hyperbolic", u, positions, position_sigma=1.0)
    plain = fit_calibration("hyperbolic", u, positions, position_sigma=1.0, loss="linear").model
    assert abs(robust.position_residuals[5]) > 50.0 and robust.n_outliers >= 1
    assert abs(robust.model.a - clean.a) < 0.1 * abs(plain.a - clean.a)
    assert abs(robust.model.a - truth.a) < 0.01 * truth.a
    assert "outlier" in robust.report() and "distance_mm" in robust.report()


# --- forward/inverse, derivative, sigma, ranges -----------------------------------------------------------------------
@pytest.mark.parametrize("kind", MODEL_NAMES)
def test_round_trip_and_derivative(kind):
    model = _truth_models()[kind]
    for p in _inner_positions(model):
        u = model.object_distance_mm(p)
        assert model.lens_position(u) == pytest.approx(p, rel=1e-12, abs=1e-9)
        h = 1e-6 * np.ptp(model.position_range)
        numeric = (model.object_distance_mm(p + h) - model.object_distance_mm(p - h)) / (2 * h)
        assert model.d_distance_d_position(p) == pytest.approx(numeric, rel=1e-6)
        assert model.distance_sigma_mm(p, 2.0) == pytest.approx(2.0 * abs(numeric), rel=1e-6)
    lo, hi = model.position_range
    for end in (lo, hi):
        assert model.lens_position(model.object_distance_mm(end)) == pytest.approx(end, rel=1e-12, abs=1e-9)


@pytest.mark.parametrize("kind", MODEL_NAMES)
def test_range_and_input_errors(kind):
    model = _truth_models()[kind]
    lo, hi = model.position_range
    tol = range_tolerance(model.position_range)
    model.object_distance_mm(hi + 0.5 * tol)  # round-off is accepted
    for bad in (lo - 1e-3 * (hi - lo), hi + 1e-3 * (hi - lo)):
        with pytest.raises(OutOfRangeError, match="outside the calibrated range"):
            model.object_distance_mm(bad)
    for bad in (0.0, -5.0, float("nan")):
        with pytest.raises(InvalidInputError, match="distance_mm"):
            model.lens_position(bad)
    with pytest.raises(OutOfRangeError, match="distance 20.0 mm"):
        model.lens_position(20.0)  # nearer than every truth model's minimum focus distance
    with pytest.raises(InvalidInputError, match="position_sigma"):
        model.distance_sigma_mm(0.5 * (lo + hi), -1.0)
    with pytest.raises(InvalidInputError):
        model.object_distance_mm(float("nan"))


def test_infinity_end():
    fcam = LinearDioptreModel.fcam_n900()
    assert fcam.object_distance_mm(227.0) == math.inf
    assert fcam.lens_position(math.inf) == 227.0
    assert fcam.distance_sigma_mm(227.0, 1.0) == math.inf
    with pytest.raises(CalibrationError, match="beyond infinity"):
        LinearDioptreModel(0.0315, 227.0, (200.0, 800.0))
    with pytest.raises(CalibrationError, match="not monotonic"):
        ThinLensActuatorModel(F_MM, 0.001, 200.0, (200.0, 600.0), quadratic_mm_per_position2=-2e-6)


# --- fitting errors -----------------------------------------------------------------------------------------------------
def test_fit_errors():
    truth = _truth_models()["hyperbolic"]
    p = np.array([truth.lens_position(u) for u in DISTANCES_MM])
    swapped = p.copy()
    swapped[[3, 7]] = swapped[[7, 3]]
    with pytest.raises(CalibrationError, match="not monotonic.*125"):
        fit_calibration("hyperbolic", DISTANCES_MM, swapped)
    with pytest.raises(CalibrationError, match="2 parameters"):
        fit_calibration("linear-dioptre", [70.0, 70.0, 70.0], [680.0, 681.0, 679.0])
    exact = fit_calibration("hyperbolic", [70.0, 500.0], [truth.lens_position(70.0), truth.lens_position(500.0)])
    assert exact.model.a == pytest.approx(truth.a, rel=1e-9)  # as many samples as parameters: exact, no error
    with pytest.raises(InvalidInputError, match="reference_positions must be a scalar or match"):
        fit_calibration("hyperbolic-one-step", DISTANCES_MM, p, reference_positions=[680.0, 681.0])
    with pytest.raises(InvalidInputError, match="sample 2 is -100"):
        fit_calibration("hyperbolic", [70.0, 100.0, -100.0], [680.0, 540.0, 500.0])
    with pytest.raises(InvalidInputError, match="NaN"):
        fit_calibration("hyperbolic", [70.0, np.nan, 300.0], [680.0, 540.0, 330.0])
    with pytest.raises(InvalidInputError, match="same length"):
        fit_calibration("hyperbolic", [70.0, 100.0, 300.0], [680.0, 540.0])
    with pytest.raises(InvalidInputError, match="unknown calibration model"):
        fit_calibration("spline", DISTANCES_MM, p)
    with pytest.raises(InvalidInputError, match="unknown option"):
        fit_calibration("hyperbolic", DISTANCES_MM, p, quadratic=True)
    with pytest.raises(InvalidInputError, match="focal_length_mm"):
        fit_calibration("thin-lens-actuator", DISTANCES_MM, p)
    with pytest.raises(InvalidInputError, match="reference_positions"):
        fit_calibration("hyperbolic-one-step", DISTANCES_MM, p)
    with pytest.raises(CalibrationError, match="near_distance_mm"):
        fit_calibration("two-point", DISTANCES_MM, p, focal_length_mm=F_MM)
    with pytest.raises(CalibrationError, match="same position"):
        TwoPointThinLens.from_two_focusings(F_MM, (70.0, 500.0), (250.0, 500.0))


def test_monotonic_tolerance_uses_stated_noise():
    truth = _truth_models()["hyperbolic"]
    u = np.array([300.0, 310.0, 320.0, 400.0, 500.0])
    p = np.array([truth.lens_position(d) for d in u])
    p[1] = p[2] - 0.5  # a 0.5-count step backwards
    with pytest.raises(CalibrationError, match="not monotonic"):
        fit_calibration("hyperbolic", u, p, loss="linear")
    fit_calibration("hyperbolic", u, p, position_sigma=1.0)  # within 3*sqrt(2) sigma: accepted


# --- JSON ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", MODEL_NAMES)
def test_json_round_trip(kind, tmp_path):
    model = _truth_models()[kind]
    path = tmp_path / "cal.json"
    save_calibration(model, path)
    loaded = load_calibration(path)
    assert type(loaded) is type(model) and loaded == model
    assert json.loads(path.read_text())["model"] == kind
    for p in _inner_positions(model):
        assert loaded.object_distance_mm(p) == model.object_distance_mm(p)
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write leaves no temporary file


def test_json_strict(tmp_path):
    d = LinearDioptreModel.fcam_n900().to_dict()
    path = tmp_path / "cal.json"
    for broken, pattern in [({**d, "extra": 1}, "unknown key.*extra"),
                            ({k: v for k, v in d.items() if k != "position_at_infinity"}, "missing key"),
                            ({**d, "model": "spline"}, "unknown calibration model"),
                            ({**d, "gain_dioptres_per_position": 0.0}, "non-zero")]:
        path.write_text(json.dumps(broken))
        with pytest.raises(DataFormatError, match=pattern) as info:
            load_calibration(path)
        assert "cal.json" in str(info.value)
    path.write_text("{not json")
    with pytest.raises(DataFormatError, match="cal.json:1"):
        load_calibration(path)
    with pytest.raises(DataFormatError, match="HyperbolicModel.from_dict got a 'linear-dioptre'"):
        HyperbolicModel.from_dict(d)
    assert LensPositionModel.from_dict(d) == LinearDioptreModel.from_dict(d)


# --- CSV ----------------------------------------------------------------------------------------------------------------
def test_read_samples_csv_good(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("# N900 unit 3\nunit,distance_mm,lens_position\n\n3,70,680.5\n3, 250 ,354\n")
    u, p = read_samples_csv(path)
    np.testing.assert_array_equal(u, [70.0, 250.0])
    np.testing.assert_array_equal(p, [680.5, 354.0])


@pytest.mark.parametrize("text, pattern", [
    ("", r"s\.csv: empty file"),
    ("distance_mm,lens_position\n", r"s\.csv:1: no sample rows"),
    ("distance_mm,lens_position\n70,680\n100,nan\n", r"s\.csv:3: lens_position must be finite"),
    ("distance_mm,lens_position\n70,680\nabc,540\n", r"s\.csv:3: distance_mm is not a number: 'abc'"),
    ("distance_mm,position\n70,680\n", r"s\.csv:1: .*lacks column\(s\) \['lens_position'\]"),
    ("70,680\n100,540\n", r"s\.csv:1: .*lacks column"),
    ("distance_mm,lens_position\n70,680\n100\n", r"s\.csv:3: expected 2 fields"),
    ("distance_mm,lens_position\n0,680\n", r"s\.csv:2: distance_mm must be > 0"),
])
def test_read_samples_csv_malformed(tmp_path, text, pattern):
    path = tmp_path / "s.csv"
    path.write_text(text)
    with pytest.raises(DataFormatError, match=pattern):
        read_samples_csv(path)


def test_unit_csv_to_one_step_fit(tmp_path):
    lines = ["unit,distance_mm,lens_position"]
    for unit, b in (("A", 220.0), ("B", 240.0)):
        lines += [f"{unit},{d},{float(31746.0 / d + b)!r}" for d in DISTANCES_MM]
    path = tmp_path / "units.csv"
    path.write_text("\n".join(lines) + "\n")
    u, p, units = read_unit_samples_csv(path)
    assert list(units[:2]) == ["A", "A"] and units[-1] == "B"
    m_ref = per_unit_reference_positions(u, p, units)
    model = fit_calibration("hyperbolic-one-step", u, p, reference_positions=m_ref).model
    assert model.with_user_reference(31746.0 / 70.0 + 230.0).object_distance_mm(31746.0 / 200.0 + 230.0) == (
        pytest.approx(200.0, rel=1e-9))
    with pytest.raises(CalibrationError, match="'C' has no sample at the reference"):
        per_unit_reference_positions(u[:-1], p[:-1], np.r_[units[:-1][:-1], ["C"]])
    path.write_text("distance_mm,lens_position\n70,680\n")
    with pytest.raises(DataFormatError, match=r"units\.csv:1: .*lacks column\(s\) \['unit'\]"):
        read_unit_samples_csv(path)


def test_csv_to_fit(tmp_path):
    truth = _truth_models()["linear-dioptre"]
    path = tmp_path / "s.csv"
    path.write_text("distance_mm,lens_position\n" + "".join(f"{u},{truth.lens_position(u)!r}\n" for u in DISTANCES_MM))
    fit = fit_calibration("linear-dioptre", *read_samples_csv(path))
    assert fit.model.gain_dioptres_per_position == pytest.approx(0.0315, rel=1e-9)


# --- real calibrations ---------------------------------------------------------------------------------------------------
def test_fcam_preset_matches_shared_json():
    data = json.loads(shared_path("af_calibrations", "fcam_n900.json").read_text())
    fcam = LinearDioptreModel.fcam_n900()
    assert 1.0 / fcam.gain_dioptres_per_position == pytest.approx(data["ticks_per_diopter"], rel=2e-6)
    # FCam's inverse is ticks = int(D * 31.746 + 227.5): the .5 rounds to nearest, the infinity position is 227
    assert fcam.position_at_infinity == data["ticks_at_infinity"] - 0.5
    assert fcam.dioptres(fcam.position_range[0]) == pytest.approx(data["far_focus_diopters"], abs=1e-12)
    assert fcam.dioptres(fcam.position_range[1]) == pytest.approx(data["near_focus_diopters"], rel=1e-12)
    for d in np.arange(0.25, 20.0, 0.25):
        fcam_ticks = int(d * data["ticks_per_diopter"] + data["ticks_at_infinity"])
        assert abs(round(fcam.lens_position(1000.0 / d)) - fcam_ticks) <= 1


def test_libcamera_maps_match_shared_json():
    data = json.loads(shared_path("af_calibrations", "libcamera_rpi_af_maps.json").read_text())
    imx708 = LinearDioptreModel.from_libcamera_map([(0.0, 445), (15.0, 925)])
    for name, entry in data["entries"].items():
        pairs = [tuple(x) for x in entry["map_dioptres_to_lens_driver_code"]]
        flat = entry["full_rpi_af"]["map"]
        assert pairs == list(zip(flat[0::2], flat[1::2]))
        model = LinearDioptreModel.from_libcamera_map(pairs)
        for dioptres, code in pairs:
            distance = math.inf if dioptres == 0 else 1000.0 / dioptres
            assert model.lens_position(distance) == pytest.approx(code, abs=1e-9), name
        if name.endswith("/imx708.json"):
            assert model == imx708
            normal = entry["ranges"]["normal"]
            limited = LinearDioptreModel.from_libcamera_map(pairs, dioptre_range=(normal["min"], normal["max"]))
            assert limited.dioptres(limited.position_range[1]) == pytest.approx(normal["max"])
    assert imx708.gain_dioptres_per_position == 15.0 / 480.0 and imx708.position_at_infinity == 445.0
    with pytest.raises(CalibrationError, match="piecewise"):
        LinearDioptreModel.from_libcamera_map([(0.0, 445), (5.0, 700), (15.0, 925)])


def test_gcfocus_webcam_hyperbola_is_recovered():
    """The webcam's focus_absolute = a/(x + b) + c is the paper's hyperbola with u = x + b (offset assumed)."""
    data = json.loads(shared_path("af_calibrations", "gcfocus_webcam.json").read_text())
    x = np.linspace(10.0, 400.0, 12)
    u = x + data["b"]
    counts = data["a"] / u + data["c"]
    fit = fit_calibration("hyperbolic", u, counts)
    assert fit.model.a == pytest.approx(data["a"], rel=1e-9)
    assert fit.model.b == pytest.approx(data["c"], rel=1e-9)


# --- conventions ---------------------------------------------------------------------------------------------------------
def test_linear_dioptre_is_first_order_thin_lens():
    """Same actuator: exact e = f^2/(u - f) vs first-order e = f^2/u differ by f/(u - f) (8.0 % at 70 mm)."""
    g, offset = 0.00093, 234.0
    thin = ThinLensActuatorModel(F_MM, g, offset, (offset, 900.0))
    first_order = LinearDioptreModel(1000.0 * g / F_MM**2, offset, (offset, 900.0))
    for u in (70.0, 500.0):
        ratio = (thin.lens_position(u) - offset) / (first_order.lens_position(u) - offset)
        assert ratio - 1.0 == pytest.approx(F_MM / (u - F_MM), rel=1e-12)
    assert F_MM / (70.0 - F_MM) == pytest.approx(0.080, abs=5e-4)
    p = thin.lens_position(70.0)  # at one position the two disagree on u by the same relative amount
    u_lin = first_order.object_distance_mm(p)
    assert (70.0 - u_lin) / u_lin == pytest.approx(F_MM / (70.0 - F_MM), rel=1e-9)
    # fitting the first-order model to exact thin-lens data leaves that error visible, not hidden
    samples = np.array([thin.lens_position(u) for u in DISTANCES_MM])
    assert fit_calibration("linear-dioptre", DISTANCES_MM, samples).max_abs_relative_depth_error > 0.01


def test_hyperbolic_equals_linear_dioptre_reparametrised():
    fcam = LinearDioptreModel.fcam_n900()
    hyp = fcam.as_hyperbolic()
    assert hyp.a == pytest.approx(1000.0 / 0.0315) and hyp.b == 227.0
    for p in _inner_positions(fcam):
        assert hyp.object_distance_mm(p) == pytest.approx(fcam.object_distance_mm(p), rel=1e-12)


def test_monotonicity_check_is_one_sort_and_its_false_alarms_do_not_grow_with_the_sample_count(rng):
    from slamscale.calibration.fitting import _distance_medians

    u = rng.choice([70.0, 100.0, 150.0, 300.0], 200)
    y = rng.normal(0.0, 1.0, 200)
    dists, medians, counts = _distance_medians(u, y)
    assert dists.tolist() == [70.0, 100.0, 150.0, 300.0]
    np.testing.assert_array_equal(medians, [np.median(y[u == d]) for d in dists])
    assert counts.tolist() == [int(np.sum(u == d)) for d in dists]
    truth = _truth_models()["hyperbolic"]
    # 100 000 distinct distances, one noisy sample each: a per-step 3-sigma test would fire hundreds of times
    dense = rng.uniform(60.0, 2000.0, 100_000)
    positions = truth.a / dense + truth.b + rng.normal(0.0, 0.5, dense.size)
    fit = fit_calibration("hyperbolic", dense, positions, position_sigma=0.5)
    assert fit.model.a == pytest.approx(truth.a, rel=0.01)
    # 20 repeats per distance make the medians precise: a real step back of 2 sigma is then found
    u20 = np.repeat(DISTANCES_MM, 20)
    p20 = np.array([truth.lens_position(d) for d in u20]) + rng.normal(0.0, 0.5, u20.size)
    p20[u20 == DISTANCES_MM[4]] += (truth.lens_position(DISTANCES_MM[3]) - truth.lens_position(DISTANCES_MM[4])) + 1.0
    with pytest.raises(CalibrationError, match="not monotonic.*a step of"):
        fit_calibration("hyperbolic", u20, p20, position_sigma=0.5)
