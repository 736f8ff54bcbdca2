"""The file-system side of ``slamscale.outputs``: the per-output lock and the leftovers of interrupted runs (the
atomic renames are :mod:`slamscale.io_utils`'s)."""

from __future__ import annotations

import logging
import os
import re
import time
from pathlib import Path

from slamscale.errors import OutputError
from slamscale.io_utils import LEFTOVER_INFIX, remove_path
from slamscale.outputs.kinds import LEGACY_FILES, LEGACY_SESSION_FILES, OutputKind, legacy_folder_ok, read_marker

try:  # POSIX; without it (Windows) outputs are not locked against a concurrent command
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger("slamscale.outputs")


# --- the lock ------------------------------------------------------------------------------------------------------
class PathLock:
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
    return kind in LEGACY_FILES and legacy_folder_ok(folder, kind, set())


def _only_holds(folder: Path, allowed: set[str]) -> bool:
    try:
        return set(os.listdir(folder)) <= allowed
    except OSError:
        return False


def clean_leftovers(real: Path, kind: OutputKind) -> None:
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
        elif kind in LEGACY_FILES and path.is_dir() and old_re.match(entry) and \
                _only_holds(path, LEGACY_FILES[kind]):
            role = "old"
        elif kind in LEGACY_FILES and path.is_dir() and staging_re.match(entry) and \
                _only_holds(path, LEGACY_FILES[kind]):
            role = "new"
        elif path.is_dir() and partial_re.match(entry) and _only_holds(path, LEGACY_SESSION_FILES):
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
        remove_path(path)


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
            remove_path(path)
            removed += not path.exists()
    return removed
