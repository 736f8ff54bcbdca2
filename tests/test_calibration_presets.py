"""Published lens-driver calibrations: the presets, and the real tables in ../shared/data/af_calibrations."""

from __future__ import annotations

import pytest

from conftest import shared_path
from slamscale.calibration import LinearDioptreModel
from slamscale.calibration.presets import PRESETS, load_af_table, preset_calibration
from slamscale.errors import DataFormatError, InvalidInputError

LIBCAMERA = {"libcamera-imx708": "imx708", "libcamera-imx708-wide": "imx708_wide", "libcamera-ov64a40": "ov64a40"}


def _same(a: LinearDioptreModel, b: LinearDioptreModel) -> None:
    assert a.gain_dioptres_per_position == pytest.approx(b.gain_dioptres_per_position, rel=1e-5)
    assert a.position_at_infinity == pytest.approx(b.position_at_infinity, abs=1e-6)
    assert a.position_range == pytest.approx(b.position_range, abs=0.01)


def test_presets_are_the_published_maps():
    assert set(PRESETS) == {"fcam-n900", *LIBCAMERA}
    _same(preset_calibration("fcam-n900"), LinearDioptreModel.fcam_n900())
    imx708 = preset_calibration("libcamera-imx708")
    assert imx708.dioptres(925.0) == pytest.approx(15.0) and imx708.object_distance_mm(445.0) == float("inf")
    with pytest.raises(InvalidInputError, match="unknown calibration preset"):
        preset_calibration("n900")


def test_the_shared_tables_load_and_agree_with_the_presets():
    folder = shared_path("af_calibrations")
    _same(load_af_table(folder / "fcam_n900.json"), preset_calibration("fcam-n900"))
    for preset, sensor in LIBCAMERA.items():
        _same(load_af_table(folder / "libcamera_rpi_af_maps.json", sensor), preset_calibration(preset))
    with pytest.raises(InvalidInputError, match="imx708_wide"):
        load_af_table(folder / "libcamera_rpi_af_maps.json")
    with pytest.raises(DataFormatError, match="unknown offset"):
        load_af_table(folder / "gcfocus_webcam.json")


def test_malformed_tables(tmp_path):
    path = tmp_path / "t.json"
    path.write_text('{"entries": {"a/imx1.json": {"map_dioptres_to_lens_driver_code": [[0, 1], [1]]}}}')
    with pytest.raises(DataFormatError, match="map_dioptres_to_lens_driver_code"):
        load_af_table(path, "imx1")
    path.write_text('{"entries": {"a/imx1.json": {"map_dioptres_to_lens_driver_code": [[0, 100], [10, 200]]},'
                    ' "b/imx1.json": {"map_dioptres_to_lens_driver_code": [[0, 100], [10, 300]]}}}')
    with pytest.raises(DataFormatError, match="disagree"):
        load_af_table(path, "imx1")
    path.write_text("[1, 2]")
    with pytest.raises(DataFormatError, match="JSON object"):
        load_af_table(path)
    path.write_text("{")
    with pytest.raises(DataFormatError, match="cannot read"):
        load_af_table(path)
