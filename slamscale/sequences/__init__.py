"""Recorded sequences behind one interface: slamscale sessions, TUM RGB-D, EuRoC MAV, KITTI odometry, the Android
recorders MARS logger and VideoIMUCapture, and plain video files; writers for the exportable formats."""

from __future__ import annotations

from pathlib import Path

from slamscale.errors import DataFormatError
from slamscale.sequences.base import FocusSetup, LensInfo, Sequence
from slamscale.sequences.euroc import EurocSequence, read_euroc
from slamscale.sequences.kitti import KittiSequence, find_kitti_images, read_kitti, write_kitti
from slamscale.sequences.mars import MarsSequence, is_mars_folder, read_mars, write_mars
from slamscale.sequences.session import SessionSequence, SessionWriter, read_session
from slamscale.sequences.tum import TumRgbdSequence, read_tum_rgbd, write_tum_rgbd
from slamscale.sequences.video import VideoSequence, read_video
from slamscale.sequences.videoimu import VideoImuSequence, is_videoimu_folder, read_videoimu, write_videoimu

__all__ = [
    "EurocSequence", "FocusSetup", "KittiSequence", "LensInfo", "MarsSequence", "Sequence", "SessionSequence",
    "SessionWriter", "TumRgbdSequence", "VideoImuSequence", "VideoSequence", "open_sequence", "read_euroc",
    "read_kitti", "read_mars", "read_session", "read_tum_rgbd", "read_video", "read_videoimu", "write_kitti",
    "write_mars", "write_tum_rgbd", "write_videoimu",
]

_LAYOUTS = ("session.json (slamscale session), rgb.txt (TUM RGB-D), mav0/cam0/data.csv (EuRoC), calib.txt + image_0/ "
            "or image_l/ (KITTI odometry), movie.mp4 + movie_metadata.csv (MARS logger) or video_recording.mp4 + "
            "video_meta.pb3 (VideoIMUCapture)")


def open_sequence(path: str | Path) -> Sequence:
    """Detect the folder's layout and read it: session.json -> slamscale session, rgb.txt -> TUM RGB-D,
    (mav0/)cam0/data.csv -> EuRoC, calib.txt with image_0/ or image_l/ -> KITTI, movie.mp4 + movie_metadata.csv
    -> MARS logger, video_recording.mp4 + video_meta.pb3 -> VideoIMUCapture."""
    path = Path(path)
    if (path / "session.json").is_file():
        return read_session(path)
    if (path / "rgb.txt").is_file():
        return read_tum_rgbd(path)
    if (path / "cam0" / "data.csv").is_file() or (path / "mav0" / "cam0" / "data.csv").is_file():
        return read_euroc(path)
    if find_kitti_images(path) is not None:
        return read_kitti(path)
    if is_mars_folder(path):
        return read_mars(path)
    if is_videoimu_folder(path):
        return read_videoimu(path)
    if not path.exists():
        raise DataFormatError("no such file or folder", path)
    raise DataFormatError(f"unknown sequence layout: expected {_LAYOUTS}; for a video file use read_video(path, "
                          "camera)", path)
