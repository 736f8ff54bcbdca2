"""What is at an output path, and whether slamscale may replace it (see ``slamscale.outputs``)."""

from __future__ import annotations

import enum
import json
import os
from pathlib import Path
from typing import Iterable

from slamscale.errors import SlamScaleError

MARKER_FILE = ".slamscale-output"
MARKER_VERSION = 1
MAX_RECOGNISED_FILE_BYTES = 16 << 20  # no slamscale result file is this large: a bigger file is not ours


class OutputKind(enum.Enum):
    """What a command writes. Folders: report (run, demo), study, session (simulate); files: the rest."""

    REPORT = "report"
    STUDY = "study"
    SESSION = "session"
    CALIBRATION = "calibration"
    EVALUATION = "evaluation"
    MEASUREMENTS = "measurements"

    @property
    def is_folder(self) -> bool:
        return self in (OutputKind.REPORT, OutputKind.STUDY, OutputKind.SESSION)

    @property
    def noun(self) -> str:
        return {"report": "report folder", "study": "study folder", "session": "recorded session",
                "calibration": "calibration file", "evaluation": "evaluation JSON",
                "measurements": "measurement JSON"}[self.value]


# what slamscale wrote into folders of the versions before the marker (recognised, then replaced)
LEGACY_FILES = {
    OutputKind.REPORT: {"trajectory.txt", "keyframes.txt", "map.ply", "trajectory.png", "focus_curve.png",
                        "scale.png", "summary.json", "session"},
    OutputKind.STUDY: {"dff_study.json", "dff_study_fig2.png", "dff_study_fig3.png", "dff_study_max_error.png"},
}
LEGACY_SESSION_FILES = {"images", "depth", "frames.csv", "session.json", "groundtruth.txt", "focus_truth.json",
                         "video.mp4"}
LEGACY_JSON_KEYS = {
    OutputKind.EVALUATION: {"gt_path", "est_path", "n_matched", "ate_m"},
    OutputKind.MEASUREMENTS: {"measurements", "scale_relative_sigma"},
}


# --- recognising what is at a path ------------------------------------------------------------------------------
def read_marker(folder: Path) -> dict | None:
    """The marker of a slamscale output folder ({"slamscale_output": kind, "files": [...]}), or None."""
    try:
        data = json.loads((folder / MARKER_FILE).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(data, dict) or not isinstance(data.get("slamscale_output"), str) or \
            not isinstance(data.get("files"), list) or not all(isinstance(f, str) for f in data["files"]):
        return None
    return data


def legacy_folder_ok(folder: Path, kind: OutputKind, entries: set[str]) -> bool:
    if kind is OutputKind.REPORT:
        try:
            summary = json.loads((folder / "summary.json").read_text())
        except (OSError, UnicodeDecodeError, ValueError):
            return False
        return isinstance(summary, dict) and {"sequence", "frames", "metric"} <= set(summary)
    if kind is OutputKind.STUDY:
        try:
            json.loads((folder / "dff_study.json").read_text())
        except (OSError, UnicodeDecodeError, ValueError):
            return False
        return True
    return False


def folder_problem(real: Path, kind: OutputKind) -> str | None:
    if not real.is_dir():
        return f"is a file, not a slamscale {kind.noun}; choose a folder path that does not exist yet"
    if kind is OutputKind.SESSION:
        return "already exists: slamscale never replaces a recording; choose a new path or remove it yourself"
    try:
        entries = set(os.listdir(real))
    except OSError as exc:
        return f"cannot be read ({exc.strerror})"
    if not entries:
        return None  # an empty folder holds nothing to lose
    marker = read_marker(real)
    if marker is not None and marker["slamscale_output"] == kind.value:
        ours = set(marker["files"]) | {MARKER_FILE}
    elif marker is None and legacy_folder_ok(real, kind, entries):
        ours = LEGACY_FILES[kind]
    else:
        what = f"a slamscale {marker['slamscale_output']} folder" if marker else "not a slamscale " + kind.noun
        return (f"already exists and is {what}: slamscale replaces only its own {kind.noun}s; choose another path "
                "or remove it yourself")
    foreign = sorted(entries - ours)
    if foreign:
        listed = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        return (f"is a slamscale {kind.noun} but also holds files slamscale did not write ({listed}); move them out "
                "or choose another path")
    if not os.access(real, os.W_OK | os.X_OK):
        return "is read-only; make it writable or choose another path"
    return None


def file_problem(real: Path, kind: OutputKind) -> str | None:
    if real.is_dir():
        return f"is a folder; give the path of the {kind.noun} to write, e.g. {real.name}/{kind.value}.json"
    try:
        size = real.stat().st_size
    except OSError as exc:
        return f"cannot be read ({exc.strerror})"
    if size > MAX_RECOGNISED_FILE_BYTES:
        return f"already exists and is not a slamscale {kind.noun}; choose another path or remove it yourself"
    if kind is OutputKind.CALIBRATION:
        from slamscale.calibration import load_calibration

        try:
            load_calibration(real)
            ok = True
        except SlamScaleError:
            ok = False
    else:
        try:
            data = json.loads(real.read_text())
        except (OSError, UnicodeDecodeError, ValueError):
            data = None
        ok = isinstance(data, dict) and (data.get("slamscale_output") == kind.value or
                                         ("slamscale_output" not in data and LEGACY_JSON_KEYS[kind] <= set(data)))
    if not ok:
        return f"already exists and is not a slamscale {kind.noun}; choose another path or remove it yourself"
    if not os.access(real, os.W_OK):
        return "is read-only; make it writable or choose another path"
    return None


def output_problem(path: str | Path, kind: OutputKind) -> str | None:
    """Why ``path`` cannot receive an output of ``kind`` without destroying something (None: it can)."""
    given = Path(path)
    if given.is_symlink() and not given.exists():
        return "is a broken symbolic link; remove it or choose another path"
    real = real_path(given)
    if not os.path.lexists(real):
        return None
    return folder_problem(real, kind) if kind.is_folder else file_problem(real, kind)


def real_path(path: Path) -> Path:
    return Path(os.path.abspath(path)).resolve()


def inputs_problem(real: Path, display: str, inputs: Iterable[str | Path | None]) -> str | None:
    for given in inputs:
        if given is None:
            continue
        inp = real_path(Path(given))
        same = inp == real
        if not same and inp.exists() and real.exists():
            try:
                same = os.path.samefile(inp, real)
            except OSError:
                same = False
        if same:
            what = "the input itself" if str(given) == display else f"the input {given}"
            return f"is {what}: an output never replaces what it is made from; choose another path"
        if inp in real.parents:
            return f"lies inside the input {given}: write outputs outside the recordings they come from"
        if real in inp.parents:
            return f"contains the input {given}: replacing it would delete the input; choose another path"
    return None
