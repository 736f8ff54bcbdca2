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

import json
import logging
import os
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterable, Iterator

from slamscale.errors import OutputError, SlamScaleError
from slamscale.io_utils import (LEFTOVER_INFIX, atomic_path, exchange_paths, fresh_sibling_folder, move_noreplace,
                                remove_path, sibling_name)
from slamscale.outputs.filesystem import PathLock, clean_leftovers, clean_legacy_demo_folders
from slamscale.outputs.kinds import (LEGACY_JSON_KEYS, MARKER_FILE, MARKER_VERSION, OutputKind, folder_problem,
                                     inputs_problem, output_problem, read_marker, real_path)

__all__ = ["MARKER_FILE", "OutputKind", "OutputSlot", "claim_output", "clean_legacy_demo_folders", "exchange_paths",
           "output_problem", "read_marker"]
log = logging.getLogger(__name__)


# --- claiming an output -----------------------------------------------------------------------------------------
class _Claim:
    """The shared state of one claimed output (one per path and process; nested claims share it)."""

    def __init__(self, real: Path, display: str, kind: OutputKind) -> None:
        self.real, self.display, self.kind = real, display, kind
        self.lock = PathLock(real.parent / f".{real.name}{LEFTOVER_INFIX}lock", display)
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
            marker = {"slamscale_output": c.kind.value, "version": MARKER_VERSION, "files": files}
            (staging / MARKER_FILE).write_text(json.dumps(marker, indent=1) + "\n")
            if c.kind is OutputKind.SESSION or not os.path.lexists(c.real):
                if os.path.lexists(c.real):
                    raise OutputError(f"{c.display} appeared while slamscale was writing it; nothing was replaced")
                move_noreplace(staging, c.real, c.display)
            else:
                problem = folder_problem(c.real, c.kind)  # again: it could have changed during the work
                if problem:
                    raise OutputError(f"{c.display} {problem}")
                if exchange_paths(staging, c.real):
                    remove_path(staging)  # the old folder, now at the staging name
                else:
                    old = sibling_name(c.real, "old")
                    os.rename(c.real, old)
                    os.rename(staging, c.real)
                    remove_path(old)
        c.staging = None
        c.committed = True

    def discard_folder(self) -> None:
        """Delete the staging folder (the work failed or was interrupted)."""
        c = self._claim
        if c.staging is not None:
            remove_path(c.staging)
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
        if self.kind in LEGACY_JSON_KEYS and isinstance(data, dict):
            data = {"slamscale_output": self.kind.value, **data}
        self.write_text(json.dumps(data, indent=2) + "\n")

    # --- internals -----------------------------------------------------------------------------------------------
    def _fresh_sibling(self, role: str) -> Path:
        """A new hidden folder ``.NAME.slamscale-ROLE-TOKEN`` beside the output (mode 0777 minus the umask)."""
        c = self._claim
        try:
            return fresh_sibling_folder(c.real, role)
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
            remove_path(path)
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
    real = real_path(Path(path))
    inputs = tuple(inputs)
    problem = inputs_problem(real, display, inputs)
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
        clean_leftovers(real, kind)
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
