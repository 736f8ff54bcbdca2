"""Atomic writing: a file or a folder is written whole or not at all (temporary sibling + rename), with the user's
umask. The one mechanism under every output (:mod:`slamscale.outputs` adds the claims, markers and locks).

The temporary sibling of ``NAME`` is ``.NAME.slamscale-new-TOKEN[suffix]``: hidden, recognisable as a leftover
(:mod:`slamscale.outputs` removes those of interrupted runs), and created with mode 0666 minus the umask like any
file the user's programs write (``tempfile.mkstemp`` would make it 0600).
"""

from __future__ import annotations

import ctypes
import errno
import functools
import json
import logging
import os
import secrets
import shutil
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from slamscale.errors import InvalidInputError, OutputError

log = logging.getLogger(__name__)

#: the infix of every temporary or leftover sibling slamscale creates next to an output ``NAME``:
#: ``.NAME.slamscale-new-*`` (being written), ``.NAME.slamscale-old-*`` (being replaced), ``.NAME.slamscale-work-*``
LEFTOVER_INFIX = ".slamscale-"


def sibling_name(path: Path, role: str, suffix: str = "") -> Path:
    """A fresh hidden sibling ``.NAME.slamscale-ROLE-TOKEN[suffix]`` of ``path`` (not created)."""
    return path.parent / f".{path.name}{LEFTOVER_INFIX}{role}-{secrets.token_hex(4)}{suffix}"


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a fresh temporary path next to ``path`` (an empty file, mode 0666 minus the umask); on success rename
    it over ``path``, on error delete it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = sibling_name(path, "new", path.suffix)
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            break
        except FileExistsError:  # pragma: no cover - 32 random bits collided
            continue
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json_atomic(path: str | Path, data: Any) -> None:
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


# --- atomic renames of folders (Linux renameat2) ---------------------------------------------------------------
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


def move_noreplace(src: Path, dst: Path, display: str) -> None:
    if _renameat2(src, dst, _RENAME_NOREPLACE):
        return
    if os.path.lexists(dst):
        raise OutputError(f"{display} appeared while slamscale was writing it; nothing was replaced")
    os.rename(src, dst)


def remove_path(path: Path) -> None:
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    except FileNotFoundError:
        pass
    except OSError as exc:
        log.warning("could not remove %s (%s); the next slamscale command writing there retries", path, exc.strerror)


def fresh_sibling_folder(path: Path, role: str) -> Path:
    """Create and return a new hidden folder ``.NAME.slamscale-ROLE-TOKEN`` beside ``path`` (mode 0777 minus the
    umask); OSError when it cannot be created."""
    while True:
        candidate = sibling_name(path, role)
        try:
            os.mkdir(candidate, 0o777)
            return candidate
        except FileExistsError:  # pragma: no cover - 32 random bits collided
            continue


@contextmanager
def staged_folder(out_dir: str | Path) -> Iterator[Path]:
    """Write a NEW folder whole or not at all: yield a hidden sibling ``.NAME.slamscale-new-*`` of ``out_dir``, moved
    to ``out_dir`` when the block succeeds (never over anything that appeared there meanwhile) and deleted when it
    fails, so an interrupted write leaves nothing that reads as a complete output (and :mod:`slamscale.outputs`
    recognises the leftover). ``out_dir`` must not exist. The same mechanism as a claimed output's
    (:meth:`slamscale.outputs.OutputSlot.folder`), which adds the marker and the atomic replacement of an old one."""
    out = Path(out_dir)
    if os.path.lexists(out):
        raise InvalidInputError(f"output folder {out} already exists; choose a new path or remove it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = fresh_sibling_folder(out, "new")
    try:
        yield tmp
        move_noreplace(tmp, out, str(out))
    finally:
        remove_path(tmp)
