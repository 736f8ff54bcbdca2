"""What identifies a batch task: the content of its sequence and its configuration, as hashes.

``ContentHasher.hash(path)``: SHA-256 over every file of a sequence folder (or of a single-file sequence) by
relative path, size and content; names starting with "." are left out (editor and OS droppings). File digests are
cached by (size, modification time) in a JSON file, so a re-run reads only what changed.
``config_hash(config)``: SHA-256 of the configuration's class and its canonical JSON (``slamscale.config``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any

from slamscale.config import to_mapping
from slamscale.errors import DataFormatError
from slamscale.io_utils import write_json_atomic

log = logging.getLogger(__name__)

__all__ = ["ContentHasher", "config_hash"]

_CHUNK = 1 << 20


def config_hash(config: Any) -> str:
    cls = type(config)
    text = json.dumps({"class": f"{cls.__module__}.{cls.__qualname__}", "config": to_mapping(config)},
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


class ContentHasher:
    """Content hashes of sequences, with a per-file digest cache in ``cache_path`` (None: no cache)."""

    def __init__(self, cache_path: Path | None = None) -> None:
        self.cache_path = cache_path
        self._cache: dict[str, list] = {}
        if cache_path is not None and cache_path.is_file():
            try:
                data = json.loads(cache_path.read_text())
                self._cache = data if isinstance(data, dict) else {}
            except (OSError, json.JSONDecodeError):  # a damaged cache only costs a re-read
                log.warning("ignoring the unreadable hash cache %s", cache_path)

    def _digest(self, path: Path) -> tuple[int, str]:
        stat = path.stat()
        key = str(path.resolve())
        cached = self._cache.get(key)
        if cached is not None and cached[:2] == [stat.st_size, stat.st_mtime_ns]:
            return stat.st_size, cached[2]
        digest = _file_digest(path)
        self._cache[key] = [stat.st_size, stat.st_mtime_ns, digest]
        return stat.st_size, digest

    def hash(self, path: str | Path) -> str:
        path = Path(path)
        if path.is_file():
            files = [(path.name, path)]
        elif path.is_dir():
            files = []
            for root, dirs, names in os.walk(path, followlinks=True):
                dirs[:] = sorted(d for d in dirs if not d.startswith("."))
                files += [(Path(root, n).relative_to(path).as_posix(), Path(root, n)) for n in names
                          if not n.startswith(".")]
            files.sort()
        else:
            raise DataFormatError("no such file or folder", path)
        h = hashlib.sha256()
        for rel, file in files:
            size, digest = self._digest(file)
            h.update(f"{rel}\0{size}\0{digest}\n".encode())
        return h.hexdigest()

    def save(self) -> None:
        if self.cache_path is not None:
            write_json_atomic(self.cache_path, self._cache)
