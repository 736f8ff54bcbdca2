"""Export a recording (a slamscale session, or anything :func:`~slamscale.sequences.open_sequence` reads) to another
recorder's format: MARS logger, VideoIMUCapture, KITTI odometry or TUM RGB-D.

What each format keeps (see each writer): MARS and VideoIMUCapture keep the frames (lossy MPEG-4 video), the frame
times, the focus readings as Camera2 dioptres (through the recording's calibration and compensation), the focal
length per frame, the IMU and, in sidecars, the ground truth and the AF window; MARS loses the AF states (inferred
again from lens motion on reading), both lose the AF figure of merit and the per-unit calibration sigma (Camera2
levels have their own). KITTI keeps grey frames (undistorted), times and ground truth; TUM keeps the stored frames
(lossless PNG), depth and ground truth; neither keeps focus readings.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from slamscale.errors import InvalidInputError
from slamscale.sequences import open_sequence, write_kitti, write_mars, write_tum_rgbd, write_videoimu
from slamscale.sequences.base import Sequence

__all__ = ["EXPORT_FORMATS", "export_recording"]

EXPORT_FORMATS: dict[str, Callable[[Sequence, Path], Path]] = {
    "mars": write_mars, "videoimu": write_videoimu, "kitti": write_kitti, "tum": write_tum_rgbd,
}


def export_recording(source: str | Path, fmt: str, out_dir: str | Path) -> Sequence:
    """Read ``source`` and write it to the new folder ``out_dir`` in format ``fmt`` (a key of EXPORT_FORMATS);
    returns the source sequence. The output is written whole or not at all and never inside the source."""
    if fmt not in EXPORT_FORMATS:
        raise InvalidInputError(f"unknown export format {fmt!r}; choose one of {', '.join(EXPORT_FORMATS)}")
    source, out = Path(source), Path(out_dir)
    if out.resolve() == source.resolve() or source.resolve() in out.resolve().parents:
        raise InvalidInputError(f"the output {out} lies inside the recording {source}: choose a folder elsewhere")
    sequence = open_sequence(source)
    EXPORT_FORMATS[fmt](sequence, out)
    return sequence
