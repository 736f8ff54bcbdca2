"""Published lens-driver calibrations as ready models (``slamscale preset NAME``), and a loader for the tables they
come from (the FCam N900 lens code and Raspberry Pi libcamera ``rpi.af`` tuning maps, as in
``../shared/data/af_calibrations``).

Every preset is a ``linear-dioptre`` model (dioptres = gain * (position - position_at_infinity)) over the table's
dioptre span; positions are the driver's own codes (V4L2 ``focus_absolute`` ticks on the N900, VCM codes on a
Raspberry Pi). They are nominal maps of a camera *model*, not of your unit: expect errors of several percent (the
DFF study's "published FCam map" row) until the phone is calibrated with ``slamscale calibrate``.

- ``fcam-n900``: FCam (Stanford Frankencamera) ``src/N900/Lens.cpp``: dioptres = 0.0315 (ticks - 227) over 0..20 D
  (FCam writes the inverse as ``int(dioptres * 31.746 + 227.5)``: 31.746 ticks per dioptre, 227.5 = 227 + 0.5 for
  ``int()``'s rounding). Stanford BSD-style licence.
- ``libcamera-imx708`` (Camera Module 3: 0 D -> 445, 15 D -> 925), ``libcamera-imx708-wide`` (0 D -> 420,
  35 D -> 920), ``libcamera-ov64a40`` (0 D -> 0, 15 D -> 1023): the ``map`` of the ``rpi.af`` algorithm in
  libcamera's Raspberry Pi tuning files (``src/ipa/rpi/{pisp,vc4}/data/*.json``), BSD-2-Clause (c) Raspberry Pi Ltd.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from slamscale.calibration.models import LinearDioptreModel
from slamscale.errors import DataFormatError, InvalidInputError

__all__ = ["PRESETS", "load_af_table", "preset_calibration"]

# name -> (dioptre, code) pairs of the published map, and where it comes from
PRESETS: dict[str, tuple[tuple[tuple[float, float], ...], str]] = {
    "fcam-n900": (((0.0, 227.0), (20.0, 227.0 + 20.0 / 0.0315)), "Nokia N900, FCam lens code (AD5820 VCM ticks)"),
    "libcamera-imx708": (((0.0, 445.0), (15.0, 925.0)), "Raspberry Pi Camera Module 3 (imx708), libcamera rpi.af map"),
    "libcamera-imx708-wide": (((0.0, 420.0), (35.0, 920.0)), "Camera Module 3 Wide (imx708_wide), libcamera rpi.af map"),
    "libcamera-ov64a40": (((0.0, 0.0), (15.0, 1023.0)), "Arducam 64MP (ov64a40), libcamera rpi.af map"),
}


def preset_calibration(name: str) -> LinearDioptreModel:
    """The preset ``name`` (a key of PRESETS) as a model; InvalidInputError listing the names otherwise."""
    if name not in PRESETS:
        raise InvalidInputError(f"unknown calibration preset {name!r}; choose one of {', '.join(PRESETS)}")
    return LinearDioptreModel.from_libcamera_map(PRESETS[name][0])


def load_af_table(path: str | Path, entry: str | None = None) -> LinearDioptreModel:
    """A published autofocus table file -> model: an FCam lens description (keys ``ticks_per_diopter``,
    ``ticks_at_infinity``, ``near_focus_diopters``) or a libcamera map collection (``{"entries": {"src/.../
    imx708.json": {"map_dioptres_to_lens_driver_code": [[D, code], ...]}, ...}}``, ``entry`` naming the sensor, e.g.
    ``imx708``; every entry of that sensor must agree). Other tables (such as a hyperbola against an unknown target
    coordinate) are refused with the reason."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataFormatError(f"cannot read the table: {exc}", path) from None
    if not isinstance(data, dict):
        raise DataFormatError("expected a JSON object", path)
    if {"ticks_per_diopter", "ticks_at_infinity", "near_focus_diopters"} <= set(data):
        try:
            gain = 1.0 / float(data["ticks_per_diopter"])
            p_inf = float(data["ticks_at_infinity"]) - 0.5  # FCam's int(x + 0.5): the map's own zero is 227
            near = float(data["near_focus_diopters"])
        except (TypeError, ValueError, ZeroDivisionError) as exc:
            raise DataFormatError(f"bad FCam lens numbers: {exc}", path) from None
        return LinearDioptreModel.from_libcamera_map([(0.0, p_inf), (near, p_inf + near / gain)])
    if isinstance(data.get("entries"), dict):
        return _libcamera_entry(data["entries"], entry, path)
    raise DataFormatError("not a known autofocus table (an FCam lens description or a libcamera map collection); a "
                          "fit against a coordinate with an unknown offset (not a distance) cannot be a calibration",
                          path)


def _libcamera_entry(entries: dict[str, Any], entry: str | None, path: Path) -> LinearDioptreModel:
    sensors: dict[str, list[tuple[str, Any]]] = {}
    for name, value in entries.items():
        sensors.setdefault(Path(name).stem, []).append((name, value))
    if entry is None or entry not in sensors:
        raise InvalidInputError(f"name the sensor with entry=...; {path.name} has {', '.join(sorted(sensors))}")
    maps = []
    for name, value in sensors[entry]:
        try:
            maps.append(tuple((float(d), float(c)) for d, c in value["map_dioptres_to_lens_driver_code"]))
        except (KeyError, TypeError, ValueError):
            raise DataFormatError(f"entry {name!r} has no map_dioptres_to_lens_driver_code [[D, code], ...]",
                                  path) from None
    if len(set(maps)) != 1:
        raise DataFormatError(f"the {entry} entries disagree: {sorted(set(maps))}", path)
    return LinearDioptreModel.from_libcamera_map(maps[0])
