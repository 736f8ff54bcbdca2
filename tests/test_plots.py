"""slamscale.plots: every plot renders onto an Agg axis from a (tiny) real experiment result; bad arguments fail."""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from slamscale.dff_experiment import METHOD_LABELS, DffExperimentConfig, run_dff_experiment  # noqa: E402
from slamscale.errors import InvalidInputError  # noqa: E402
from slamscale.plots import plot_lens_position_curves, plot_max_error_by_method, plot_relative_depth_error  # noqa: E402


@pytest.fixture(scope="module")
def result():
    cfg = DffExperimentConfig(n_phones=2, distances_mm=(70.0, 250.0), repetitions=1, af_calibration_repetitions=1,
                              sweep_calibration_distances_mm=(70.0, 250.0), sweep_calibration_repetitions=1,
                              roi_size_px=(256, 192))
    return run_dff_experiment(cfg)


def _render(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


@pytest.mark.parametrize("reading", ["af_lock", "sweep"])
def test_lens_position_curves_render(result, reading):
    fig, ax = plt.subplots()
    assert plot_lens_position_curves(ax, result, reading=reading) is ax
    # per phone: the mean markers and a fitted curve; plus the pooled mode-2 curve for the AF-lock panel
    assert len(ax.lines) == 2 * 2 + (1 if reading == "af_lock" else 0)
    assert ax.get_xlabel().startswith("object distance")
    assert _render(fig).startswith(b"\x89PNG")


@pytest.mark.parametrize("method", sorted(METHOD_LABELS))
def test_relative_depth_error_renders_one_line_pair_per_phone(result, method):
    fig, ax = plt.subplots()
    plot_relative_depth_error(ax, result, method)
    assert len(ax.lines) == 2 * 2
    assert ax.get_title() == METHOD_LABELS[method]
    assert _render(fig).startswith(b"\x89PNG")


def test_max_error_by_method_renders(result):
    fig, ax = plt.subplots()
    plot_max_error_by_method(ax, result)
    assert len(ax.lines) == len(result.methods)
    assert _render(fig).startswith(b"\x89PNG")


def test_bad_arguments(result):
    fig, ax = plt.subplots()
    with pytest.raises(InvalidInputError, match="reading"):
        plot_lens_position_curves(ax, result, reading="dioptres")
    with pytest.raises(KeyError, match="no method"):
        plot_relative_depth_error(ax, result, "mode3")
    plt.close(fig)
