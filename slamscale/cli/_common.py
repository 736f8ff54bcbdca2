"""Shared pieces of the command-line commands."""

from __future__ import annotations

import sys

from slamscale.errors import SlamScaleError


class CliError(SlamScaleError):
    """A command-line usage problem reported as one line."""


def progress_bar(enabled: bool, desc: str):
    """A tqdm-driven ``progress(done, total)`` callback on stderr, and a closer."""
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=None, desc=desc, unit="frame", leave=False, file=sys.stderr, mininterval=0.5)

    def update(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
        bar.update(done - bar.n)

    return update, bar.close
