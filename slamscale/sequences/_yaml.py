"""A tiny YAML subset reader for camera calibration files (PyYAML is not a dependency).

Handles what TUM's camera.yaml and EuRoC's sensor.yaml use: an optional ``%YAML`` directive, ``#`` comments,
``key: scalar``, flow lists ``[a, b, ...]`` (possibly spanning lines) and one level of nested mappings by
indentation. Scalars become int, float or str. Anything else raises DataFormatError naming the file and line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from slamscale.errors import DataFormatError


def _scalar(text: str) -> Any:
    text = text.strip()
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        return text[1:-1]
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def _strip_comment(line: str) -> str:
    quote = None
    for i, ch in enumerate(line):
        if ch in "'\"":
            quote = None if quote == ch else (ch if quote is None else quote)
        elif ch == "#" and quote is None and (i == 0 or line[i - 1] in " \t"):
            return line[:i]
    return line


def read_simple_yaml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"cannot read: {exc}", path) from None
    root: dict[str, Any] = {}
    parent: dict[str, Any] | None = None  # the mapping opened by "key:" with nothing after it
    parent_indent = -1
    i = 0
    while i < len(lines):
        number = i + 1
        raw = _strip_comment(lines[i]).rstrip()
        i += 1
        if not raw.strip() or raw.lstrip().startswith("%") or raw.strip() == "---":
            continue
        indent = len(raw) - len(raw.lstrip())
        body = raw.strip()
        if ":" not in body:
            raise DataFormatError(f"expected 'key: value', got {body!r}", path, number)
        key, _, value = body.partition(":")
        key, value = key.strip(), value.strip()
        if value.startswith("!!"):  # OpenCV type tags such as !!opencv-matrix
            value = value.split(None, 1)[1] if " " in value else ""
        target = parent if (parent is not None and indent > parent_indent) else root
        if target is root:
            parent = None
        if value == "":
            if target is not root:
                raise DataFormatError("only one level of nesting is supported", path, number)
            root[key] = parent = {}
            parent_indent = indent
            continue
        if value.startswith("["):
            while "]" not in value:
                if i >= len(lines):
                    raise DataFormatError(f"unterminated list for {key!r}", path, number)
                value += " " + _strip_comment(lines[i]).strip()
                i += 1
            inner = value[1:value.index("]")]
            target[key] = [_scalar(v) for v in inner.split(",") if v.strip()]
        else:
            target[key] = _scalar(value)
    return root
