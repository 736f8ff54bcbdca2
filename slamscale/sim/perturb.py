"""What hand-held sessions suffer, applied to a rendered session: a blackout, a covered lens, a blurred whip.

``perturb_session(src, dst, kind, start_s, duration_s)`` writes a new session folder ``dst``: the frames of
``src`` (hard links where the file system allows, else copies), with the frames of ``[start_s, start_s +
duration_s)`` replaced:

- ``blackout``: black frames (the tracker skips them as blank; the camera moves on meanwhile);
- ``covered``: a hand over the lens: a dark, smooth, slightly uneven image with sensor noise (not blank: the tracker
  sees it and loses its tracks);
- ``blur``: the rendered view smeared by a horizontal motion blur of ``blur_px`` pixels (the motion blur of a whip
  pan; the camera's path, and so the ground truth, is the rendered one).

``whip_pan_trajectory`` makes the camera itself whip away and back (a yaw about its own vertical axis, out and back
within the interval): render it with ``slamscale.session_sim.simulate_session(trajectory=...)``, then blur the
interval's frames with ``perturb_session(..., "blur", ...)``.

Everything else (session.json, frames.csv with the focus readings, ground truth, focus truth, depth) is the
source's, so the perturbed session is evaluated against the same ground truth. The perturbation is recorded in
``perturbation.json`` beside them.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from slamscale.errors import InvalidInputError
from slamscale.io_utils import write_json_atomic
from slamscale.sequences import read_session
from slamscale.trajectory import Trajectory

KINDS = ("blackout", "covered", "blur")


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def covered_frame(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A hand over the lens: dark (grey ~25), a smooth gradient of a few levels, sensor noise (sigma 1.5)."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    base = 22.0 + 6.0 * (xx / w) + 4.0 * (yy / h)
    return np.clip(base + rng.normal(0.0, 1.5, (h, w)), 0, 255).astype(np.uint8)


def motion_blurred(image: np.ndarray, blur_px: int) -> np.ndarray:
    kernel = np.zeros((1, int(blur_px)), np.float32)
    kernel[:] = 1.0 / int(blur_px)
    return cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REFLECT)


def perturb_session(src: str | Path, dst: str | Path, kind: str, start_s: float, duration_s: float,
                    blur_px: int = 60, seed: int = 0) -> Path:
    """Write the perturbed copy of session ``src`` to ``dst`` (a new folder); returns ``dst``."""
    src, dst = Path(src), Path(dst)
    if kind not in KINDS:
        raise InvalidInputError(f"kind must be one of {KINDS}, got {kind!r}")
    if duration_s <= 0 or start_s < 0:
        raise InvalidInputError(f"start_s must be >= 0 and duration_s > 0, got {start_s}, {duration_s}")
    if dst.exists():
        raise InvalidInputError(f"{dst} exists: perturb_session writes a new folder")
    seq = read_session(src)
    ts = np.asarray(seq.timestamps_s)
    hit = np.flatnonzero((ts >= start_s) & (ts < start_s + duration_s))
    if len(hit) == 0:
        raise InvalidInputError(f"no frame of {src} lies in [{start_s}, {start_s + duration_s}) s")
    rows = list(_frame_rows(src))
    tmp = dst.with_name(dst.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "images").mkdir(parents=True)
    for item in src.iterdir():
        if item.name == "images":
            continue
        if item.is_dir():
            shutil.copytree(item, tmp / item.name, copy_function=_link_or_copy)
        else:
            _link_or_copy(item, tmp / item.name)
    replaced = set(hit.tolist())
    rng = np.random.default_rng(seed)
    for i, rel in enumerate(rows):
        out = tmp / rel
        if i not in replaced:
            _link_or_copy(src / rel, out)
            continue
        image = cv2.imread(str(src / rel), cv2.IMREAD_UNCHANGED)
        if kind == "blackout":
            image = np.zeros_like(image)
        elif kind == "covered":
            grey = covered_frame(image.shape[:2], rng)
            image = grey if image.ndim == 2 else cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
        else:
            image = motion_blurred(image, blur_px)
        if not cv2.imwrite(str(out), image):
            raise OSError(f"could not write {out}")
    write_json_atomic(tmp / "perturbation.json", {
        "source": str(src), "kind": kind, "start_s": float(start_s), "duration_s": float(duration_s),
        "first_frame": int(hit[0]), "last_frame": int(hit[-1]), "blur_px": int(blur_px) if kind == "blur" else None})
    tmp.rename(dst)
    return dst


def whip_pan_trajectory(trajectory: Trajectory, start_s: float, duration_s: float,
                        amplitude_deg: float = 60.0) -> Trajectory:
    """``trajectory`` with a whip pan in ``[start_s, start_s + duration_s)``: the camera turns about its own y axis
    by ``amplitude_deg * sin(pi * (t - start_s) / duration_s)`` (away and back), on top of its own motion."""
    T = trajectory.world_from_cam()
    t = np.asarray(trajectory.timestamps_s)
    inside = (t >= start_s) & (t < start_s + duration_s)
    if not np.any(inside):
        raise InvalidInputError(f"no pose of the trajectory lies in [{start_s}, {start_s + duration_s}) s")
    out = T.copy()
    for i in np.flatnonzero(inside):
        a = np.radians(amplitude_deg) * np.sin(np.pi * (t[i] - start_s) / duration_s)
        yaw = np.eye(4)
        yaw[:3, :3] = [[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]]
        out[i] = T[i] @ yaw
    return Trajectory.from_matrices(t, out)


def _frame_rows(session: Path):
    """The image path (relative to the session) of each frame, in frame order, from frames.csv."""
    import csv
    with open(session / "frames.csv", newline="") as f:
        for row in csv.DictReader(f):
            yield row["image"]


def perturbation(session: str | Path) -> dict | None:
    """The perturbation a session was written with (``perturbation.json``), or None."""
    path = Path(session) / "perturbation.json"
    return json.loads(path.read_text()) if path.exists() else None
