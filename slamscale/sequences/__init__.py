"""Recorded sequences behind one interface: slamscale sessions, TUM RGB-D, EuRoC MAV and plain video files."""

from __future__ import annotations

from pathlib import Path

from slamscale.errors import DataFormatError
from slamscale.sequences.base import LensInfo, Sequence
from slamscale.sequences.euroc import EurocSequence, read_euroc
from slamscale.sequences.session import SessionSequence, SessionWriter, read_session
from slamscale.sequences.tum import TumRgbdSequence, read_tum_rgbd
from slamscale.sequences.video import VideoSequence, read_video

__all__ = [
    "EurocSequence", "LensInfo", "Sequence", "SessionSequence", "SessionWriter", "TumRgbdSequence", "VideoSequence",
    "open_sequence", "read_euroc", "read_session", "read_tum_rgbd", "read_video",
]


def open_sequence(path: str | Path) -> Sequence:
    """Detect the folder's layout: session.json -> session, rgb.txt -> TUM RGB-D, (mav0/)cam0/data.csv -> EuRoC."""
    path = Path(path)
    if (path / "session.json").is_file():
        return read_session(path)
    if (path / "rgb.txt").is_file():
        return read_tum_rgbd(path)
    if (path / "cam0" / "data.csv").is_file() or (path / "mav0" / "cam0" / "data.csv").is_file():
        return read_euroc(path)
    if not path.exists():
        raise DataFormatError("no such file or folder", path)
    raise DataFormatError("unknown sequence layout: expected session.json (slamscale session), rgb.txt (TUM RGB-D) "
                          "or mav0/cam0/data.csv (EuRoC); for a video file use read_video(path, camera)", path)
