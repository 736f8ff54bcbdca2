"""A timestamped camera trajectory and the TUM trajectory file format.

Convention (TUM RGB-D benchmark, also read by the ``evo`` tools): each pose is ``world_from_cam``, the position of
the camera centre in the world ``positions_m`` (N, 3) and its orientation as a unit quaternion in scalar-last order
``quaternions_xyzw`` (N, 4). A TUM file has one pose per line, ``timestamp tx ty tz qx qy qz qw``, separated by
spaces (or commas); lines starting with ``#`` and blank lines are ignored.

Positions are in metres for metric trajectories and in map units for up-to-scale (monocular) ones.
"""

from __future__ import annotations

import logging
from array import array
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from slamscale.validate import finite_array
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.io_utils import write_text_atomic

__all__ = ["Trajectory"]
logger = logging.getLogger(__name__)


def _canonical_unit_quaternions(q: np.ndarray, tolerance: float, name: str) -> np.ndarray:
    norms = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > tolerance)
    if bad.size:
        i = int(bad[0])
        raise InvalidInputError(
            f"{name}[{i}] has norm {norms[i]:.6g}, not a unit quaternion (tolerance {tolerance:g}); "
            "pass (qx, qy, qz, qw) of norm 1"
        )
    return q / norms[:, None]


@dataclass(frozen=True, eq=False)  # holds arrays: compare fields explicitly
class Trajectory:
    """Timestamped ``world_from_cam`` poses.

    timestamps_s: (N,) float64, strictly increasing, seconds.
    positions_m: (N, 3) float64, camera centres in the world frame (metres, or map units before scale is known).
    quaternions_xyzw: (N, 4) float64, unit quaternions (scalar last) of the world_from_cam rotation. Quaternions
        whose norm is within ``1e-3`` of one are normalised; others are rejected.
    """

    timestamps_s: np.ndarray
    positions_m: np.ndarray
    quaternions_xyzw: np.ndarray

    def __post_init__(self) -> None:
        t = finite_array("timestamps_s", self.timestamps_s, (None,))
        p = finite_array("positions_m", self.positions_m, (t.shape[0], 3))
        q = finite_array("quaternions_xyzw", self.quaternions_xyzw, (t.shape[0], 4))
        q = _canonical_unit_quaternions(q, 1e-3, "quaternions_xyzw")
        steps = np.diff(t)
        if np.any(steps <= 0):
            i = int(np.flatnonzero(steps <= 0)[0]) + 1
            raise InvalidInputError(
                f"timestamps_s must be strictly increasing: timestamps_s[{i}] = {t[i]!r} follows {t[i - 1]!r}"
            )
        for name, arr in (("timestamps_s", t), ("positions_m", p), ("quaternions_xyzw", q)):
            arr = arr.copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return int(self.timestamps_s.shape[0])

    # --- transforms --------------------------------------------------------------------------------------
    def rotations_world_from_cam(self) -> np.ndarray:
        """(N, 3, 3) rotation matrices of world_from_cam."""
        if len(self) == 0:
            return np.zeros((0, 3, 3))
        return Rotation.from_quat(self.quaternions_xyzw).as_matrix()

    def world_from_cam(self) -> np.ndarray:
        """(N, 4, 4) rigid transforms taking camera-frame points into the world frame."""
        out = np.tile(np.eye(4), (len(self), 1, 1))
        out[:, :3, :3] = self.rotations_world_from_cam()
        out[:, :3, 3] = self.positions_m
        return out

    def cam_from_world(self) -> np.ndarray:
        """(N, 4, 4) rigid transforms taking world points into the camera frame (OpenCV / pycolmap convention)."""
        r_wc = self.rotations_world_from_cam()
        r_cw = np.transpose(r_wc, (0, 2, 1))
        out = np.tile(np.eye(4), (len(self), 1, 1))
        out[:, :3, :3] = r_cw
        out[:, :3, 3] = -np.einsum("nij,nj->ni", r_cw, self.positions_m)
        return out

    @classmethod
    def from_matrices(cls, timestamps_s: np.ndarray, world_from_cam: np.ndarray) -> "Trajectory":
        """timestamps_s: (N,), world_from_cam: (N, 4, 4) rigid transforms (rotation orthonormal to 1e-6)."""
        m = finite_array("world_from_cam", world_from_cam, (None, 4, 4))
        r = m[:, :3, :3]
        err = np.abs(np.einsum("nji,njk->nik", r, r) - np.eye(3)).max(axis=(1, 2)) if len(m) else np.zeros(0)
        det = np.linalg.det(r) if len(m) else np.zeros(0)
        bad = np.flatnonzero((err > 1e-6) | (det < 0) | np.any(np.abs(m[:, 3, :] - [0, 0, 0, 1]) > 1e-9, axis=1))
        if bad.size:
            raise InvalidInputError(
                f"world_from_cam[{int(bad[0])}] is not a rigid transform (rotation must be orthonormal with "
                "det +1 and the last row [0, 0, 0, 1])"
            )
        q = Rotation.from_matrix(r).as_quat() if len(m) else np.zeros((0, 4))
        return cls(np.asarray(timestamps_s, dtype=np.float64), m[:, :3, 3].copy(), q)

    def take(self, indices: np.ndarray) -> "Trajectory":
        """A sub-trajectory of the poses at ``indices`` (increasing integer indices)."""
        idx = np.asarray(indices, dtype=np.intp)
        return Trajectory(self.timestamps_s[idx], self.positions_m[idx], self.quaternions_xyzw[idx])

    def path_length_m(self) -> float:
        """Sum of the distances between consecutive camera centres (metres, or map units)."""
        if len(self) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.positions_m, axis=0), axis=1).sum())

    def cumulative_distance_m(self) -> np.ndarray:
        """(N,) distance travelled from the first pose to each pose."""
        if len(self) == 0:
            return np.zeros(0)
        steps = np.linalg.norm(np.diff(self.positions_m, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps)])

    # --- TUM file format ---------------------------------------------------------------------------------
    @classmethod
    def read_tum(cls, path: str | Path, *, quaternion_tolerance: float = 1e-3,
                 duplicates: str = "keep_first") -> "Trajectory":
        """Read a TUM trajectory file. Malformed content raises DataFormatError naming the file and line.

        A repeated timestamp keeps the first pose, with one warning for the file (as evo, which matches each
        timestamp to the first of equal ones; the published TUM fr2/desk ground truth repeats one timestamp with two
        different poses); ``duplicates="error"`` (strict mode) refuses it. Backwards timestamps are always an error.

        Quaternions whose norm differs from one by at most ``quaternion_tolerance`` are normalised (files
        written with 4 decimals are off by ~1e-4); larger deviations are an error. The file is read line by line
        into flat arrays (memory ~ 70 bytes per pose), so a million-pose file is fine.
        """
        if duplicates not in ("error", "keep_first"):
            raise InvalidInputError(f"duplicates must be 'error' or 'keep_first', got {duplicates!r}")
        path = Path(path)
        values, line_numbers = array("d"), array("q")
        number = 0
        try:
            with path.open("r", encoding="utf-8") as fh:
                for number, raw in enumerate(fh, start=1):
                    line = raw.strip()
                    if not line or line.startswith("#"):
                        continue
                    fields = line.replace(",", " ").split()
                    if len(fields) != 8:
                        raise DataFormatError(
                            f"expected 8 columns 'timestamp tx ty tz qx qy qz qw', got {len(fields)}", path, number)
                    try:
                        values.extend(float(f) for f in fields)
                    except ValueError:
                        raise DataFormatError(f"non-numeric value in {line[:120]!r}", path, number) from None
                    line_numbers.append(number)
        except (OSError, UnicodeDecodeError) as exc:
            where = f" (line {number + 1})" if isinstance(exc, UnicodeDecodeError) else ""
            raise DataFormatError(f"cannot read TUM trajectory{where}: {exc}", path) from None
        if not line_numbers:
            raise DataFormatError("no poses found (empty file or only comments)", path)
        data = np.frombuffer(values, dtype=np.float64).reshape(-1, 8)
        lines = np.frombuffer(line_numbers, dtype=np.int64)
        bad = np.flatnonzero(~np.isfinite(data).all(axis=1))
        if bad.size:
            raise DataFormatError(f"NaN or infinite value in {data[bad[0]].tolist()}", path, int(lines[bad[0]]))
        norms = np.linalg.norm(data[:, 4:8], axis=1)
        bad = np.flatnonzero(np.abs(norms - 1.0) > quaternion_tolerance)
        if bad.size:
            raise DataFormatError(f"quaternion norm {norms[bad[0]]:.6g} is not 1 (tolerance {quaternion_tolerance:g})",
                                  path, int(lines[bad[0]]))
        steps = np.diff(data[:, 0])
        bad = np.flatnonzero(steps < 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise DataFormatError(f"backwards timestamp {float(data[i, 0])!r} (previous {float(data[i - 1, 0])!r}); "
                                  "timestamps must increase", path, int(lines[i]))
        repeated = np.flatnonzero(steps == 0) + 1
        if repeated.size:
            i = int(repeated[0])
            if duplicates == "error":
                raise DataFormatError(
                    f"duplicate timestamp {float(data[i, 0])!r} (strict mode; read without it to keep the first pose, as "
                    "evo does: slamscale eval without --strict-timestamps, duplicates='keep_first')", path, int(lines[i]))
            logger.warning("%s: %d repeated timestamp(s), the first %r at line %d: kept the first pose of each (as evo "
                           "does)", path, repeated.size, float(data[i, 0]), int(lines[i]))
            data = np.delete(data, repeated, axis=0)
        return cls(data[:, 0], data[:, 1:4], data[:, 4:8])

    def to_tum_text(self, header: str | None = None) -> str:
        """The trajectory as TUM text (full float precision, so a read gives back the same numbers)."""
        lines = [f"# {line}" for line in (header.splitlines() if header else [])]
        lines.append("# timestamp tx ty tz qx qy qz qw")
        for t, p, q in zip(self.timestamps_s, self.positions_m, self.quaternions_xyzw):
            lines.append(" ".join(repr(float(v)) for v in (t, *p, *q)))
        return "\n".join(lines) + "\n"

    def write_tum(self, path: str | Path, header: str | None = None) -> None:
        """Write a TUM trajectory file atomically (temporary file + rename)."""
        write_text_atomic(path, self.to_tum_text(header))
