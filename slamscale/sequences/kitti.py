"""KITTI odometry sequences: ``image_0/`` (or ``image_l/``) PNGs, ``calib.txt``, ``poses.txt``, ``times.txt``.

    SEQUENCE/
      image_0/000000.png ...   8-bit grey left camera frames, rectified (no distortion); ``image_l/`` also accepted
      calib.txt                camera matrices, one a line: ``P0: 12 numbers`` (3x4 row-major projection of the
                               left camera, ``P0 = K [I | 0]``); the ``P0:`` label may be missing, then the first line
                               is P0; further lines (P1 ... Tr) are ignored
      poses.txt                optional (the benchmark's test sequences have none): one line per frame, 12 numbers,
                               the 3x4 row-major world_from_camera pose of the left camera, metres
      times.txt                optional: one timestamp per frame in seconds; absent -> 10 Hz from 0 (KITTI's rate)

The camera is ``P0``'s K without distortion (KITTI frames are rectified). KITTI carries no focus readings: the
sequence's ``focus_setup`` says so. :func:`write_kitti` writes this layout from any Sequence (frames undistorted to
its pinhole camera, grey).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slamscale.camera import PinholeCamera
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.io_utils import staged_folder
from slamscale.sequences._write import poses_at_frames, write_png
from slamscale.sequences.base import FocusSetup, Sequence, read_image_file
from slamscale.trajectory import Trajectory

__all__ = ["KITTI_RATE_HZ", "KittiSequence", "find_kitti_images", "read_kitti", "write_kitti"]

KITTI_RATE_HZ = 10.0
_IMAGE_DIRS = ("image_0", "image_l")


def find_kitti_images(path: str | Path) -> Path | None:
    """The left-image folder of a KITTI sequence folder (``image_0`` or ``image_l``) when it has ``calib.txt``."""
    path = Path(path)
    if not (path / "calib.txt").is_file():
        return None
    for name in _IMAGE_DIRS:
        if (path / name).is_dir():
            return path / name
    return None


def _numbers(line: str, path: Path, number: int, count: int) -> np.ndarray:
    try:
        values = np.array([float(v) for v in line.split()], dtype=np.float64)
    except ValueError:
        raise DataFormatError(f"non-numeric value in {line.strip()[:60]!r}", path, number) from None
    if values.shape != (count,) or not np.all(np.isfinite(values)):
        raise DataFormatError(f"expected {count} finite numbers, got {values.size}", path, number)
    return values


def _read_p0(path: Path, width_px: int, height_px: int) -> PinholeCamera:
    try:
        lines = [(n, raw.strip()) for n, raw in enumerate(path.read_text().splitlines(), start=1) if raw.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"cannot read: {exc}", path) from None
    if not lines:
        raise DataFormatError("empty calibration file: expected a P0 line", path)
    labelled = [(n, text) for n, text in lines if text.startswith("P0:")]
    number, text = labelled[0] if labelled else lines[0]
    if not labelled and ":" in text.split()[0]:
        raise DataFormatError(f"no P0 line (first line is {text.split()[0]!r})", path, number)
    p0 = _numbers(text[3:] if labelled else text, path, number, 12).reshape(3, 4)
    fx, fy, cx, cy = p0[0, 0], p0[1, 1], p0[0, 2], p0[1, 2]
    if abs(p0[0, 1]) > 1e-9 * fx or abs(p0[1, 0]) > 1e-9 * fx or np.any(np.abs(p0[2, :3] - [0, 0, 1]) > 1e-9):
        raise DataFormatError(f"P0 is not K [I | t] of a rectified camera: {p0.tolist()}", path, number)
    if abs(p0[0, 3]) > 1e-6 * fx or abs(p0[1, 3]) > 1e-6 * fx or abs(p0[2, 3]) > 1e-9:
        raise DataFormatError(f"P0 has a baseline term {p0[:, 3].tolist()}: it is not the left (reference) camera",
                              path, number)
    try:
        return PinholeCamera(width_px, height_px, float(fx), float(fy), float(cx), float(cy))
    except InvalidInputError as exc:
        raise DataFormatError(f"bad P0 intrinsics: {exc}", path, number) from None


def _read_rows(path: Path, count: int) -> np.ndarray:
    """(N, count) numbers from a file with ``count`` numbers a line (blank lines ignored)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"cannot read: {exc}", path) from None
    rows = [_numbers(raw, path, n, count) for n, raw in enumerate(text.splitlines(), start=1) if raw.strip()]
    if not rows:
        raise DataFormatError("no entries", path)
    return np.stack(rows)


class KittiSequence(Sequence):
    """A KITTI odometry sequence folder (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        super().__init__()
        self.path = Path(path)
        self.name = self.path.name
        images = find_kitti_images(self.path)
        if images is None:
            raise DataFormatError("not a KITTI sequence: expected calib.txt and image_0/ (or image_l/)", self.path)
        self._image_dir = images
        self._images = sorted(p.name for p in images.iterdir() if p.suffix.lower() == ".png")
        if not self._images:
            raise DataFormatError("no PNG frames", images)
        first = read_image_file(images / self._images[0], grey=True)
        self.camera = _read_p0(self.path / "calib.txt", first.shape[1], first.shape[0])
        n = len(self._images)
        times_path = self.path / "times.txt"
        if times_path.is_file():
            t = _read_rows(times_path, 1)[:, 0]
            if len(t) != n:
                raise DataFormatError(f"{len(t)} timestamps for {n} frames", times_path)
            if np.any(np.diff(t) <= 0):
                k = int(np.flatnonzero(np.diff(t) <= 0)[0])
                raise DataFormatError(f"timestamp {t[k + 1]!r} does not follow {t[k]!r}", times_path, k + 2)
        else:
            t = np.arange(n) / KITTI_RATE_HZ
        self._timestamps = t
        self._timestamps.setflags(write=False)
        self._groundtruth = None
        poses_path = self.path / "poses.txt"
        if poses_path.is_file():
            rows = _read_rows(poses_path, 12)
            if len(rows) != n:
                raise DataFormatError(f"{len(rows)} poses for {n} frames", poses_path)
            m = np.tile(np.eye(4), (n, 1, 1))
            m[:, :3, :] = rows.reshape(n, 3, 4)
            try:
                self._groundtruth = Trajectory.from_matrices(t, m)
            except InvalidInputError as exc:
                raise DataFormatError(f"bad pose: {exc}", poses_path) from None

    @property
    def timestamps_s(self) -> np.ndarray:
        return self._timestamps

    def _read(self, index: int, grey: bool) -> np.ndarray:
        return read_image_file(self._image_dir / self._images[index], grey, self._image_dir)

    @property
    def groundtruth(self) -> Trajectory | None:
        return self._groundtruth

    @property
    def focus_setup(self) -> FocusSetup:
        return FocusSetup(no_calibration_reason="KITTI records no focus readings (a fixed-focus camera)")


def read_kitti(path: str | Path) -> KittiSequence:
    return KittiSequence(path)


def write_kitti(sequence: Sequence, out_dir: str | Path) -> Path:
    """Write ``sequence`` as a KITTI odometry folder (image_0/ grey PNG undistorted to its pinhole camera,
    calib.txt P0, times.txt, poses.txt when it has ground truth at every frame within 1 ms). Whole or not at all."""
    camera = sequence.camera.without_distortion()
    n = len(sequence)
    poses = poses_at_frames(sequence)
    with staged_folder(out_dir) as tmp:
        (tmp / "image_0").mkdir()
        for i in range(n):
            write_png(tmp / "image_0" / f"{i:06d}.png", sequence.image(i, grey=True, undistort=True))
        p0 = np.hstack([camera.K, np.zeros((3, 1))])
        (tmp / "calib.txt").write_text("P0: " + " ".join(f"{v:.12e}" for v in p0.ravel()) + "\n")
        (tmp / "times.txt").write_text("".join(f"{float(t)!r}\n" for t in sequence.timestamps_s))
        if poses is not None:
            (tmp / "poses.txt").write_text("".join(" ".join(repr(float(v)) for v in m[:3].ravel()) + "\n"
                                                   for m in poses))
    return Path(out_dir)
