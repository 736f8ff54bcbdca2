"""Atomic file writing: a file is written whole or not at all (temporary sibling + rename), with the user's umask.

The temporary sibling of ``NAME`` is ``.NAME.slamscale-new-TOKEN[suffix]``: hidden, recognisable as a leftover
(:mod:`slamscale.outputs` removes those of interrupted runs), and created with mode 0666 minus the umask like any
file the user's programs write (``tempfile.mkstemp`` would make it 0600).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from slamscale.errors import InvalidInputError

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


@contextmanager
def staged_folder(out_dir: str | Path) -> Iterator[Path]:
    """A hidden sibling folder ``.NAME.slamscale-new-*`` of ``out_dir`` (the user's umask), renamed to ``out_dir``
    when the block succeeds and deleted when it fails: an interrupted write leaves nothing that reads as a complete
    output (and :mod:`slamscale.outputs` recognises the leftover). ``out_dir`` must not exist."""
    out = Path(out_dir)
    if out.exists():
        raise InvalidInputError(f"output folder {out} already exists; choose a new path or remove it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = sibling_name(out, "new")
    tmp.mkdir()
    try:
        yield tmp
        tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
