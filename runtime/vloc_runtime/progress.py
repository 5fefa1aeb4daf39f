"""Progress of long work on stderr (stdout may carry results): the one helper of the runtime and training.

Shown only where someone can watch it: enabled, stderr a terminal, and at least ``minimum``
items. With rich installed (training depends on it; the runtime does not) it is a rich bar,
otherwise a one-line ``label: done/total`` counter. Two forms:

- ``progress(items, "detecting")`` wraps a sequence (or an iterable with ``total=``) in a for loop;
- ``Progress`` is a reporter handed to library code that counts its own steps
  (``start(total, description)``, ``advance(steps)``, ``close()``; a context manager), e.g. the
  synthetic dataset generator. ``Progress(enabled=False)`` reports nothing.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

Item = TypeVar("Item")

# The plain counter redraws at most this many times over a task, so a long run does not flood a log.
COUNTER_UPDATES = 100


class Progress:
    """A progress reporter on stderr; see the module docstring for when it shows anything."""

    def __init__(self, enabled: bool = True, minimum: int = 1, transient: bool = True):
        self.enabled = enabled
        self.minimum = minimum
        self.transient = transient
        self._bar: Any = None  # rich.progress.Progress while a task is shown with rich
        self._task: Any = None
        self._counter: tuple[str, int] | None = None  # (description, total) of the plain counter
        self._done = 0

    def start(self, total: int, description: str) -> None:
        """Begin a task of ``total`` steps (ends the previous one)."""
        self.close()
        self._done = 0
        if not self.enabled or total < self.minimum or not sys.stderr.isatty():
            return
        try:  # rich is not a runtime dependency
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RichProgress
        except ImportError:
            self._counter = (description, total)
            return
        columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), TimeRemainingColumn())  # fmt: skip
        self._bar = RichProgress(*columns, console=Console(stderr=True), transient=self.transient)
        self._bar.start()
        self._task = self._bar.add_task(description, total=total)

    def advance(self, steps: int = 1) -> None:
        self._done += steps
        if self._bar is not None:
            self._bar.advance(self._task, steps)
        elif self._counter is not None:
            description, total = self._counter
            every = max(1, total // COUNTER_UPDATES)
            if self._done >= total or self._done % every == 0:
                ending = "\n" if self._done >= total else ""
                print(f"\r{description}: {self._done}/{total}", end=ending, file=sys.stderr, flush=True)
                if self._done >= total:
                    self._counter = None

    def close(self) -> None:
        """End the task shown (a plain counter cut short gets its line ended)."""
        if self._bar is not None:
            self._bar.stop()
            self._bar = self._task = None
        if self._counter is not None:
            print(file=sys.stderr, flush=True)
            self._counter = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def progress(
    items: Iterable[Item], description: str, *, total: int | None = None, minimum: int = 20, enabled: bool = True
) -> Iterable[Item]:
    """``items`` with a progress display while they are iterated; ``items`` itself when none is shown.

    ``total`` is needed for an iterable without ``len`` (e.g. an executor's ``map``).
    """
    count = len(items) if total is None else total  # type: ignore[arg-type]
    if not enabled or count < minimum or not sys.stderr.isatty():
        return items
    return _tracked(items, description, count)


def _tracked(items: Iterable[Item], description: str, total: int) -> Iterator[Item]:
    with Progress() as reporter:
        reporter.start(total, description)
        for item in items:
            yield item
            reporter.advance()

