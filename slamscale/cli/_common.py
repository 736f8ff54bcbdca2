"""Shared pieces of the command-line commands."""

from __future__ import annotations

import sys
from contextlib import ExitStack, contextmanager
from typing import Callable, Iterator

from slamscale.errors import SlamScaleError


class CliError(SlamScaleError):
    """A command-line usage problem reported as one line."""


class EnumChoices:
    """An option's ``choices``: the values of an enum (``"module:Enum"``), imported only when argparse first needs them
    (a value given, or --help), so the command line starts without importing the pipeline. The enum is the one list
    of choices; the option's string converts to it through the configuration loader."""

    def __init__(self, target: str) -> None:
        self._target = target
        self._values: tuple[str, ...] | None = None

    def _load(self) -> tuple[str, ...]:
        if self._values is None:
            import importlib

            module, _, name = self._target.partition(":")
            self._values = tuple(member.value for member in getattr(importlib.import_module(module), name))
        return self._values

    def __contains__(self, value: object) -> bool:
        return value in self._load()

    def __iter__(self) -> Iterator[str]:
        return iter(self._load())

    def __len__(self) -> int:
        return len(self._load())


@contextmanager
def progress_bar(enabled: bool, desc: str, unit: str = "frame") -> Iterator[Callable[[int, int], None] | None]:
    """The library reports progress through callbacks, the command line draws them: a tqdm bar on stderr behind a
    ``progress(done, total)`` callback (None when ``enabled`` is False), closed on leaving the block."""
    if not enabled:
        yield None
        return
    from tqdm import tqdm

    bar = tqdm(total=None, desc=desc, unit=unit, leave=False, file=sys.stderr, mininterval=0.5)

    def update(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
        bar.update(done - bar.n)

    try:
        yield update
    finally:
        bar.close()


@contextmanager
def stage_progress_bars(enabled: bool) -> Iterator[Callable[[str, int, int], None] | None]:
    """As :func:`progress_bar` for work in stages: ``progress(stage, done, total)``, one bar per stage."""
    if not enabled:
        yield None
        return
    bars = ExitStack()
    state: dict = {}

    def update(stage: str, done: int, total: int) -> None:
        if state.get("stage") != stage:
            bars.close()  # the previous stage's bar
            state["stage"], state["update"] = stage, bars.enter_context(progress_bar(True, stage, unit="it"))
        state["update"](done, total)

    with bars:
        yield update
