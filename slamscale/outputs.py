"""Outputs that never destroy anything: the one place every slamscale command writes its results through.

``claim_output(path, kind, inputs=...)`` is called at the start of a command, *before* the work, and checks:

- an existing ``path`` must be a slamscale output of the same ``kind`` (a report folder carries a marker file
  ``.slamscale-output`` listing what slamscale wrote into it; a report from before the marker is recognised by its
  ``summary.json`` and file names; a calibration file by loading it); a folder that also holds files slamscale did
  not write, a file where a folder belongs (or the reverse), and anything else is refused with one line saying why;
- the output may not be, contain, or lie inside any of ``inputs`` (``slamscale run S --out S``);
- the folder it goes into can be created and written (an exclusive lock file ``.NAME.slamscale-lock`` is created
  there and held until the command ends: a second command writing the same path at the same time is refused).

Then it cleans up after interrupted runs: every ``.NAME.slamscale-*`` sibling (``-new-``: a result being written,
``-old-``: a result being replaced, ``-work-``: scratch space) belongs to a dead process once the lock is ours, and
is removed, except that a complete ``-old-`` report is moved back when ``NAME`` itself is missing (see the fallback
below). Leftovers of versions before this module (``.NAME.XXXXXXXX/``, ``.NAME.old.XXXXXXXX/``,
``.NAME.XXXXXXXX.partial/``, ``.NAME.XXXXXXXX.tmp*``) are removed too when their content shows they are slamscale's.

Replacing a folder (report, study) is atomic: the new folder is written completely into ``.NAME.slamscale-new-*``
next to ``NAME`` (same file system), marked, and then exchanged with the old one in one step with Linux's
``renameat2(RENAME_EXCHANGE)``; the old folder, now at the temporary name, is deleted afterwards. At every instant
``NAME`` is the complete old or the complete new folder, whatever kills the process (SIGKILL included).
Where the exchange is unavailable (not Linux, or a file system without it, e.g. some network file systems) the
fallback is two renames (``NAME`` -> ``.NAME.slamscale-old-*``, then the new folder -> ``NAME``); a kill between them
leaves ``NAME`` missing for that instant but the complete old folder beside it, and the next command writing
``NAME`` moves it back. A symlink to a report folder is followed: the folder it points to is replaced, the link
stays. Files (calibration, JSON results) are written to a temporary sibling and renamed over the target, which is
atomic everywhere. Everything is created with mode 0666/0777 minus the user's umask. The guarantees are about
interruption (kill, Ctrl-C, a crash); durability across a power loss is left to the file system.

Messages name the user's path as given, never a temporary one.
"""

from __future__ import annotations

import ctypes
import enum
import errno
import functools
import json
import logging
import os
import re
import shutil
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterable, Iterator

from slamscale.errors import OutputError, SlamScaleError
from slamscale.io_utils import LEFTOVER_INFIX, atomic_path, sibling_name

try:  # POSIX; without it (Windows) outputs are not locked against a concurrent command
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]

__all__ = ["MARKER_FILE", "OutputKind", "OutputSlot", "claim_output", "clean_legacy_demo_folders",
           "output_problem", "read_marker"]
log = logging.getLogger(__name__)

MARKER_FILE = ".slamscale-output"
_MARKER_VERSION = 1
_MAX_RECOGNISED_FILE_BYTES = 16 << 20  # no slamscale result file is this large: a bigger file is not ours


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
_LEGACY_FILES = {
    OutputKind.REPORT: {"trajectory.txt", "keyframes.txt", "map.ply", "trajectory.png", "focus_curve.png",
                        "scale.png", "summary.json", "session"},
    OutputKind.STUDY: {"dff_study.json", "dff_study_fig2.png", "dff_study_fig3.png", "dff_study_max_error.png"},
}
_LEGACY_SESSION_FILES = {"images", "depth", "frames.csv", "session.json", "groundtruth.txt", "focus_truth.json",
                         "video.mp4"}
_LEGACY_JSON_KEYS = {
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


def _legacy_folder_ok(folder: Path, kind: OutputKind, entries: set[str]) -> bool:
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


def _folder_problem(real: Path, kind: OutputKind) -> str | None:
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
    elif marker is None and _legacy_folder_ok(real, kind, entries):
        ours = _LEGACY_FILES[kind]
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


def _file_problem(real: Path, kind: OutputKind) -> str | None:
    if real.is_dir():
        return f"is a folder; give the path of the {kind.noun} to write, e.g. {real.name}/{kind.value}.json"
    try:
        size = real.stat().st_size
    except OSError as exc:
        return f"cannot be read ({exc.strerror})"
    if size > _MAX_RECOGNISED_FILE_BYTES:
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
                                         ("slamscale_output" not in data and _LEGACY_JSON_KEYS[kind] <= set(data)))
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
    real = _real(given)
    if not os.path.lexists(real):
        return None
    return _folder_problem(real, kind) if kind.is_folder else _file_problem(real, kind)


def _real(path: Path) -> Path:
    return Path(os.path.abspath(path)).resolve()


def _inputs_problem(real: Path, display: str, inputs: Iterable[str | Path | None]) -> str | None:
    for given in inputs:
        if given is None:
            continue
        inp = _real(Path(given))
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


# --- atomic renames ------------------------------------------------------------------------------------------------
_RENAME_NOREPLACE, _RENAME_EXCHANGE, _AT_FDCWD = 1, 2, -100


@functools.lru_cache(maxsize=1)
def _renameat2_function():
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2  # glibc >= 2.28
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn


def _renameat2(src: Path, dst: Path, flags: int) -> bool:
    """True when done; False when this platform or file system cannot do it (the caller falls back)."""
    fn = _renameat2_function()
    if fn is None:
        return False
    if fn(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), flags) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(dst))


def exchange_paths(a: Path, b: Path) -> bool:
    """Atomically swap two existing paths (Linux renameat2 RENAME_EXCHANGE); False when unsupported here."""
    return _renameat2(a, b, _RENAME_EXCHANGE)


def _move_noreplace(src: Path, dst: Path, display: str) -> None:
    if _renameat2(src, dst, _RENAME_NOREPLACE):
        return
    if os.path.lexists(dst):
        raise OutputError(f"{display} appeared while slamscale was writing it; nothing was replaced")
    os.rename(src, dst)


def _remove(path: Path) -> None:
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    except FileNotFoundError:
        pass
    except OSError as exc:
        log.warning("could not remove %s (%s); the next slamscale command writing there retries", path, exc.strerror)


# --- the lock ------------------------------------------------------------------------------------------------------
class _Lock:
    """An exclusive flock on ``.NAME.slamscale-lock``, deleted on release (the inode is checked on acquire)."""

    def __init__(self, path: Path, display: str) -> None:
        self.path, self.display, self.fd = path, display, -1

    def acquire(self) -> None:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            if fcntl is None:  # pragma: no cover
                self.fd = fd
                return
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise OutputError(f"{self.display}: another slamscale command is writing it right now; wait for "
                                  "it to finish or choose another path") from None
            mine = os.fstat(fd)
            try:
                now = os.stat(self.path)
            except FileNotFoundError:
                now = None
            if now is not None and (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino):
                self.fd = fd
                return
            os.close(fd)  # the previous holder deleted the file between our open and our lock: retry

    def release(self) -> None:
        if self.fd < 0:
            return
        try:
            os.unlink(self.path)
        except OSError:
            pass
        os.close(self.fd)
        self.fd = -1


# --- leftovers of interrupted runs --------------------------------------------------------------------------------
def _legacy_patterns(name: str) -> tuple[re.Pattern, re.Pattern, re.Pattern, re.Pattern]:
    n = re.escape(name)
    token = "[a-z0-9_]{8}"  # tempfile's random part
    return (re.compile(rf"^\.{n}\.{token}$"), re.compile(rf"^\.{n}\.old\.{token}$"),
            re.compile(rf"^\.{n}\.{token}\.partial$"), re.compile(rf"^\.{n}\.{token}\.tmp.*$"))


def _is_complete_folder(folder: Path, kind: OutputKind) -> bool:
    marker = read_marker(folder)
    if marker is not None:
        return marker["slamscale_output"] == kind.value and all((folder / f).exists() for f in marker["files"])
    return kind in _LEGACY_FILES and _legacy_folder_ok(folder, kind, set())


def _only_holds(folder: Path, allowed: set[str]) -> bool:
    try:
        return set(os.listdir(folder)) <= allowed
    except OSError:
        return False


def _clean_leftovers(real: Path, kind: OutputKind) -> None:
    """Remove (or, for a lost report, restore) what interrupted runs left next to ``real``; the lock is ours."""
    parent, name = real.parent, real.name
    prefix = f".{name}{LEFTOVER_INFIX}"
    lock_name = prefix + "lock"
    staging_re, old_re, partial_re, tmp_re = _legacy_patterns(name)
    try:
        entries = sorted(os.listdir(parent))
    except OSError:
        return
    for entry in entries:
        path = parent / entry
        if entry.startswith(prefix) and entry != lock_name:
            role = entry[len(prefix):].split("-", 1)[0]
        elif kind in _LEGACY_FILES and path.is_dir() and old_re.match(entry) and \
                _only_holds(path, _LEGACY_FILES[kind]):
            role = "old"
        elif kind in _LEGACY_FILES and path.is_dir() and staging_re.match(entry) and \
                _only_holds(path, _LEGACY_FILES[kind]):
            role = "new"
        elif path.is_dir() and partial_re.match(entry) and _only_holds(path, _LEGACY_SESSION_FILES):
            role = "new"
        elif path.is_file() and tmp_re.match(entry):
            role = "new"
        else:
            continue
        if role == "old" and kind.is_folder and not os.path.lexists(real) and _is_complete_folder(path, kind):
            os.rename(path, real)
            log.warning("%s: restored the previous %s, which an interrupted run had moved aside", real, kind.noun)
            continue
        log.info("removing %s, left by an interrupted slamscale run", path)
        _remove(path)


def clean_legacy_demo_folders(temp_root: str | Path | None = None, min_age_s: float = 3600.0) -> int:
    """Remove the ``slamscale-demo-*`` work folders older versions of ``slamscale demo`` left in the temporary
    folder when killed: only the user's own, holding nothing but a (partial) session, untouched for ``min_age_s``
    (so that a demo of an older version running right now keeps its folder). Returns how many were removed."""
    import tempfile

    root = Path(temp_root or tempfile.gettempdir())
    removed = 0
    now = time.time()
    uid = os.getuid() if hasattr(os, "getuid") else None
    for path in root.glob("slamscale-demo-*"):
        try:
            st = path.lstat()
            if not path.is_dir() or path.is_symlink() or (uid is not None and st.st_uid != uid):
                continue
            inner = list(path.iterdir())
            if not all(p.name == "session" or re.match(r"^\.session\.[a-z0-9_]{8}\.partial$", p.name)
                       for p in inner):
                continue
            newest = max([st.st_mtime] + [p.stat().st_mtime for p in inner] +
                         [q.stat().st_mtime for p in inner if p.is_dir() for q in p.iterdir() if q.is_dir()])
        except OSError:
            continue
        if now - newest >= min_age_s:
            _remove(path)
            removed += not path.exists()
    return removed


# --- claiming an output -----------------------------------------------------------------------------------------
class _Claim:
    """The shared state of one claimed output (one per path and process; nested claims share it)."""

    def __init__(self, real: Path, display: str, kind: OutputKind) -> None:
        self.real, self.display, self.kind = real, display, kind
        self.lock = _Lock(real.parent / f".{real.name}{LEFTOVER_INFIX}lock", display)
        self.users = 0
        self.staging: Path | None = None
        self.work: list[Path] = []
        self.created_parents: list[Path] = []
        self.committed = False


_HELD: dict[Path, _Claim] = {}
_HELD_GUARD = threading.Lock()


class OutputSlot:
    """A claimed output path: write it through :meth:`folder` (folders) or :meth:`write_text` (files). Use it as a
    context manager (or call :meth:`release`); claims of the same path in one process share the lock."""

    def __init__(self, claim: _Claim) -> None:
        self._claim = claim
        self._released = False

    @property
    def path(self) -> Path:
        """The output's real path (symlinks resolved)."""
        return self._claim.real

    @property
    def display(self) -> str:
        """The path as the user gave it (for messages)."""
        return self._claim.display

    @property
    def kind(self) -> OutputKind:
        return self._claim.kind

    def __enter__(self) -> "OutputSlot":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()

    # --- folders ---------------------------------------------------------------------------------------------
    def begin_folder(self) -> Path:
        """Create the hidden staging folder to write the new output into; :meth:`commit_folder` puts it in place."""
        c = self._claim
        if not c.kind.is_folder:
            raise OutputError(f"{c.display}: a {c.kind.noun} is a file, not a folder")
        if c.staging is None:
            c.staging = self._fresh_sibling("new")
        return c.staging

    def commit_folder(self) -> None:
        """Mark the staging folder complete and put it at the path: atomically replacing the old one, if any."""
        c = self._claim
        staging = c.staging
        if staging is None:
            raise OutputError(f"{c.display}: nothing was written")
        with self._naming_user_paths(staging):
            files = sorted(os.listdir(staging))
            marker = {"slamscale_output": c.kind.value, "version": _MARKER_VERSION, "files": files}
            (staging / MARKER_FILE).write_text(json.dumps(marker, indent=1) + "\n")
            if c.kind is OutputKind.SESSION or not os.path.lexists(c.real):
                if os.path.lexists(c.real):
                    raise OutputError(f"{c.display} appeared while slamscale was writing it; nothing was replaced")
                _move_noreplace(staging, c.real, c.display)
            else:
                problem = _folder_problem(c.real, c.kind)  # again: it could have changed during the work
                if problem:
                    raise OutputError(f"{c.display} {problem}")
                if exchange_paths(staging, c.real):
                    _remove(staging)  # the old folder, now at the staging name
                else:
                    old = sibling_name(c.real, "old")
                    os.rename(c.real, old)
                    os.rename(staging, c.real)
                    _remove(old)
        c.staging = None
        c.committed = True

    def discard_folder(self) -> None:
        """Delete the staging folder (the work failed or was interrupted)."""
        c = self._claim
        if c.staging is not None:
            _remove(c.staging)
            c.staging = None

    @contextmanager
    def folder(self) -> Iterator[Path]:
        """``with slot.folder() as d:`` write into ``d``; on success it replaces the path, on error it vanishes."""
        staging = self.begin_folder()
        try:
            with self._naming_user_paths(staging):
                yield staging
        except BaseException:
            self.discard_folder()
            raise
        self.commit_folder()

    def work_dir(self) -> Path:
        """A scratch folder next to the output (same file system), removed when the claim ends."""
        path = self._fresh_sibling("work")
        self._claim.work.append(path)
        return path

    # --- files -------------------------------------------------------------------------------------------------
    def write_text(self, text: str) -> None:
        """Write a file output whole or not at all (checked again right before it replaces anything)."""
        c = self._claim
        if c.kind.is_folder:
            raise OutputError(f"{c.display}: a {c.kind.noun} is a folder, not a file")
        with self._naming_user_paths(None):
            with atomic_path(c.real) as tmp:
                tmp.write_text(text)
                problem = output_problem(c.real, c.kind)
                if problem:
                    raise OutputError(f"{c.display} {problem}")
        c.committed = True

    def write_json(self, data: Any) -> None:
        """A JSON output; evaluation and measurement JSON carry ``"slamscale_output": kind`` first."""
        if self.kind in _LEGACY_JSON_KEYS and isinstance(data, dict):
            data = {"slamscale_output": self.kind.value, **data}
        self.write_text(json.dumps(data, indent=2) + "\n")

    # --- internals -----------------------------------------------------------------------------------------------
    def _fresh_sibling(self, role: str) -> Path:
        """A new hidden folder ``.NAME.slamscale-ROLE-TOKEN`` beside the output (mode 0777 minus the umask)."""
        c = self._claim
        while True:
            path = sibling_name(c.real, role)
            try:
                os.mkdir(path, 0o777)
                return path
            except FileExistsError:  # pragma: no cover - 32 random bits collided
                continue
            except OSError as exc:
                raise OutputError(f"cannot write {c.display}: {exc.strerror}") from None

    @contextmanager
    def _naming_user_paths(self, staging: Path | None) -> Iterator[None]:
        """Errors while writing name the user's path, not the temporary one."""
        c = self._claim
        try:
            yield
        except OSError as exc:
            raise OutputError(f"cannot write {c.display}: {exc.strerror or exc}") from None
        except SlamScaleError as exc:
            text = str(exc)
            if staging is not None and str(staging) in text:
                raise OutputError(text.replace(str(staging), c.display)) from None
            raise

    def release(self) -> None:
        """End this claim: the last one removes scratch folders and an uncommitted staging folder, and unlocks."""
        if self._released:
            return
        self._released = True
        c = self._claim
        with _HELD_GUARD:
            c.users -= 1
            if c.users > 0:
                return
            _HELD.pop(c.real, None)
        self.discard_folder()
        for path in c.work:
            _remove(path)
        c.lock.release()
        if not c.committed:
            for parent in c.created_parents:  # folders created for an output that never came
                try:
                    parent.rmdir()
                except OSError:
                    break


def claim_output(path: str | Path, kind: OutputKind, *, inputs: Iterable[str | Path | None] = ()) -> OutputSlot:
    """Check and reserve ``path`` for an output of ``kind`` before the work (see the module docstring).

    Raises OutputError with one line naming ``path`` when it cannot be written without destroying something or
    cannot be written at all. Use the result as a context manager.
    """
    display = str(path)
    real = _real(Path(path))
    inputs = tuple(inputs)
    problem = _inputs_problem(real, display, inputs)
    if problem:
        raise OutputError(f"{display} {problem}")
    with _HELD_GUARD:
        held = _HELD.get(real)
        if held is not None:
            if held.kind is not kind:
                raise OutputError(f"{display} is already being written as a {held.kind.noun}")
            if held.staging is not None:  # a second writer, not the library call inside a command's claim
                raise OutputError(f"{display}: another slamscale command is writing it right now; wait for it to "
                                  "finish or choose another path")
            held.users += 1
            return OutputSlot(held)
    problem = output_problem(real, kind)
    if problem:
        raise OutputError(f"{display} {problem}")
    claim = _Claim(real, display, kind)
    claim.created_parents = _make_parents(real.parent, display)
    try:
        claim.lock.acquire()
    except OSError as exc:
        _remove_created(claim.created_parents)
        raise OutputError(f"cannot write {display}: {exc.strerror} ({real.parent})") from None
    try:
        _clean_leftovers(real, kind)
        problem = output_problem(real, kind)  # a restored report is checked like any other
        if problem:
            raise OutputError(f"{display} {problem}")
    except BaseException:
        claim.lock.release()
        _remove_created(claim.created_parents)
        raise
    with _HELD_GUARD:
        claim.users = 1
        _HELD[real] = claim
    return OutputSlot(claim)


def _make_parents(parent: Path, display: str) -> list[Path]:
    """Create the missing folders above an output; returns them deepest first (to remove them if unused)."""
    missing = []
    p = parent
    while not os.path.lexists(p):
        missing.append(p)
        p = p.parent
    if os.path.lexists(p) and not p.is_dir():
        raise OutputError(f"cannot write {display}: {p} is a file, not a folder")
    for folder in reversed(missing):
        try:
            os.mkdir(folder, 0o777)
        except FileExistsError:
            pass
        except OSError as exc:
            _remove_created([m for m in missing if m.exists()])
            raise OutputError(f"cannot write {display}: cannot create {folder} ({exc.strerror})") from None
    if not os.access(parent, os.W_OK | os.X_OK):
        _remove_created(missing)
        raise OutputError(f"cannot write {display}: the folder {parent} is not writable")
    return missing


def _remove_created(folders: list[Path]) -> None:
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:
            break
