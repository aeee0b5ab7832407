"""Progress bars for long CLI work (rich, on stderr)."""

from __future__ import annotations


class Progress:
    """A rich progress bar on stderr (or nothing with --quiet)."""

    def __init__(self, description: str, total: int | None, quiet: bool):
        self._p = None
        if not quiet:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._p = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                               TimeElapsedColumn(), TimeRemainingColumn(),
                               console=Console(stderr=True), transient=False)
            self._task = self._p.add_task(description, total=total)

    def __enter__(self):
        if self._p is not None:
            self._p.start()
        return self

    def advance(self, n: int = 1) -> None:
        if self._p is not None:
            self._p.advance(self._task, n)

    def __exit__(self, *exc):
        if self._p is not None:
            self._p.stop()


class MultiProgress:
    """Several bars in one rich display (one per run of a batch), or nothing with --quiet.

    ``add(description, total)`` returns a key; ``advance(key, n)`` moves that bar.
    """

    def __init__(self, quiet: bool):
        self._p = None
        if not quiet:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._p = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                               TimeElapsedColumn(), TimeRemainingColumn(),
                               console=Console(stderr=True), transient=False)

    def add(self, description: str, total: int | None) -> int:
        return self._p.add_task(description, total=total) if self._p is not None else 0

    def advance(self, key: int, n: int = 1) -> None:
        if self._p is not None:
            self._p.advance(key, n)

    def __enter__(self):
        if self._p is not None:
            self._p.start()
        return self

    def __exit__(self, *exc):
        if self._p is not None:
            self._p.stop()
