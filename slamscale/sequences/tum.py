"""TUM RGB-D benchmark sequences: rgb.txt, depth.txt, groundtruth.txt and a camera.yaml.

The benchmark download has no calibration file: write ``camera.yaml`` (keys width, height, fx, fy, cx, cy,
distortion [k1, k2, p1, p2, k3], depth_scale) as documented in datasets/README.md. Depth maps are associated to
colour frames by nearest timestamp within ``max_difference_s`` (TUM's tools use 20 ms); ``groundtruth`` is the
full motion-capture trajectory (world_from_cam) and ``groundtruth_world_from_cam(i)`` the sample nearest frame i.
TUM RGB-D carries no focus readings. :func:`write_tum_rgbd` writes this layout from any Sequence.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from slamscale.validate import positive_float
from slamscale.camera import PinholeCamera
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.io_utils import staged_folder
from slamscale.sequences._write import write_png
from slamscale.sequences._yaml import read_simple_yaml
from slamscale.sequences.base import FocusSetup, Sequence, nearest_indices, read_image_file
from slamscale.trajectory import Trajectory

__all__ = ["TumRgbdSequence", "camera_yaml_text", "read_camera_yaml", "read_tum_index", "read_tum_rgbd",
           "write_tum_rgbd"]


def read_tum_index(path: Path, root: Path) -> tuple[np.ndarray, list[str]]:
    """A TUM ``timestamp filename`` list (rgb.txt / depth.txt): checked columns, order and file existence."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"cannot read index: {exc}", path) from None
    times: list[float] = []
    names: list[str] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 2:
            raise DataFormatError(f"expected 'timestamp filename', got {len(fields)} columns", path, number)
        try:
            t = float(fields[0])
        except ValueError:
            raise DataFormatError(f"non-numeric timestamp {fields[0]!r}", path, number) from None
        if not math.isfinite(t):
            raise DataFormatError("NaN or infinite timestamp", path, number)
        if times and t <= times[-1]:
            raise DataFormatError(f"timestamp {fields[0]} does not follow {times[-1]!r}", path, number)
        if not (root / fields[1]).is_file():
            raise DataFormatError(f"file {fields[1]!r} is missing", path, number)
        times.append(t)
        names.append(fields[1])
    if not times:
        raise DataFormatError("no entries", path)
    return np.asarray(times), names


def read_camera_yaml(path: Path) -> tuple[PinholeCamera, float]:
    """A ``camera.yaml`` (keys width, height, fx, fy, cx, cy, optional distortion [k1, k2, p1, p2, k3] and
    depth_scale) -> (camera, depth_scale, 5000 when absent); DataFormatError naming the file otherwise."""
    if not path.is_file():
        raise DataFormatError("camera.yaml missing: write it as documented in datasets/README.md", path)
    data = read_simple_yaml(path)
    try:
        camera = PinholeCamera(data["width"], data["height"], data["fx"], data["fy"], data["cx"], data["cy"],
                               data.get("distortion", ()))
        depth_scale = positive_float("depth_scale", data.get("depth_scale", 5000.0))
    except KeyError as exc:
        raise DataFormatError(f"missing key {exc}", path) from None
    except InvalidInputError as exc:
        raise DataFormatError(f"bad camera parameters: {exc}", path) from None
    return camera, depth_scale


class TumRgbdSequence(Sequence):
    def __init__(self, path: str | Path, max_difference_s: float = 0.02) -> None:
        super().__init__()
        self.path = Path(path)
        self.name = self.path.name
        self.camera, self.depth_scale = read_camera_yaml(self.path / "camera.yaml")
        self._timestamps, self._images = read_tum_index(self.path / "rgb.txt", self.path)
        self._timestamps.setflags(write=False)
        self._depth: list[str | None] = [None] * len(self._images)
        if (self.path / "depth.txt").exists():
            depth_t, depth_names = read_tum_index(self.path / "depth.txt", self.path)
            k = nearest_indices(depth_t, self._timestamps)
            ok = np.abs(depth_t[k] - self._timestamps) < max_difference_s
            self._depth = [depth_names[j] if good else None for j, good in zip(k, ok)]
        gt_path = self.path / "groundtruth.txt"
        self._groundtruth = Trajectory.read_tum(gt_path) if gt_path.exists() else None

    @property
    def timestamps_s(self) -> np.ndarray:
        return self._timestamps

    def _read(self, index: int, grey: bool) -> np.ndarray:
        return read_image_file(self.path / self._images[index], grey, self.path / "rgb.txt")

    @property
    def focus_setup(self) -> FocusSetup:
        return FocusSetup(no_calibration_reason="TUM RGB-D records no focus readings (a Kinect's fixed-focus "
                                                "camera; `slamscale run --synthetic-focus` synthesizes one from the "
                                                "depth maps)")

    @property
    def groundtruth(self) -> Trajectory | None:
        return self._groundtruth

    @property
    def has_depth(self) -> bool:
        return any(name is not None for name in self._depth)

    def depth_m(self, index: int) -> np.ndarray | None:
        name = self._depth[self._check_index(index)]
        if name is None:
            return None
        raw = cv2.imread(str(self.path / name), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
            raise DataFormatError("depth must be a 16-bit single-channel PNG", self.path / name)
        return raw.astype(np.float64) / self.depth_scale


def read_tum_rgbd(path: str | Path) -> TumRgbdSequence:
    return TumRgbdSequence(path)


def camera_yaml_text(camera: PinholeCamera, depth_scale: float | None = None) -> str:
    """The ``camera.yaml`` that :func:`read_camera_yaml` reads back to ``camera`` (full float precision)."""
    lines = [f"width: {int(camera.width_px)}", f"height: {int(camera.height_px)}"]
    lines += [f"{k}: {float(getattr(camera, k + '_px'))!r}" for k in ("fx", "fy", "cx", "cy")]
    lines.append("distortion: [" + ", ".join(repr(float(d)) for d in camera.distortion) + "]")
    if depth_scale is not None:
        lines.append(f"depth_scale: {float(depth_scale)!r}")
    return "\n".join(lines) + "\n"


def write_tum_rgbd(sequence: Sequence, out_dir: str | Path, depth_scale: float = 5000.0) -> Path:
    """Write ``sequence`` as a TUM RGB-D folder: rgb/ (BGR PNG, as stored: distorted, with the distortion in
    camera.yaml), rgb.txt, depth/ + depth.txt when the sequence has depth (16-bit PNG, metres x ``depth_scale``),
    groundtruth.txt when it has ground truth, camera.yaml. TUM carries no focus readings. Whole or not at all."""
    scale = positive_float("depth_scale", depth_scale)
    with staged_folder(out_dir) as tmp:
        (tmp / "rgb").mkdir()
        rgb_lines, depth_lines = ["# timestamp filename"], ["# timestamp filename"]
        for i, t in enumerate(sequence.timestamps_s):
            name = f"rgb/{i:06d}.png"
            write_png(tmp / name, sequence.image(i, grey=False, undistort=False))
            rgb_lines.append(f"{float(t)!r} {name}")
            depth = sequence.depth_m(i)
            if depth is not None:
                raw = np.round(depth * scale)
                if raw.max(initial=0) > 65535:
                    raise InvalidInputError(f"depth {depth.max():.3f} m of frame {i} exceeds 65535 / depth_scale")
                (tmp / "depth").mkdir(exist_ok=True)
                write_png(tmp / f"depth/{i:06d}.png", raw.astype(np.uint16))
                depth_lines.append(f"{float(t)!r} depth/{i:06d}.png")
        (tmp / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
        if len(depth_lines) > 1:
            (tmp / "depth.txt").write_text("\n".join(depth_lines) + "\n")
        if sequence.groundtruth is not None:
            sequence.groundtruth.write_tum(tmp / "groundtruth.txt")
        (tmp / "camera.yaml").write_text(camera_yaml_text(sequence.camera, scale))
    return Path(out_dir)
