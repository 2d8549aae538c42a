"""Console output: one rich console on stderr and progress bars with counts and ETA."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

console = Console(stderr=True, highlight=False)


_QUIET = [0]  # depth of `silenced()` blocks in this process


def quiet() -> bool:
    """No info lines or bars: inside `silenced()`, or ORCHARD_YIELD_QUIET set by the caller's environment."""
    return _QUIET[0] > 0 or os.environ.get("ORCHARD_YIELD_QUIET", "") not in ("", "0")


@contextlib.contextmanager
def silenced() -> Iterator[None]:
    """Info lines and bars off for this block only (warnings still show); the environment is left alone."""
    _QUIET[0] += 1
    try:
        yield
    finally:
        _QUIET[0] -= 1


def info(message: str) -> None:
    if not quiet():
        console.print(message, soft_wrap=True)


def warn(message: str) -> None:
    console.print(f"[bold yellow]warning:[/] {message}", soft_wrap=True)


class _Bar:
    def __init__(self, progress: Progress | None, task: int | None) -> None:
        self._p, self._t = progress, task

    def advance(self, n: float = 1) -> None:
        if self._p is not None:
            self._p.advance(self._t, n)

    def update(self, **kwargs) -> None:
        if self._p is not None:
            self._p.update(self._t, **kwargs)


@contextlib.contextmanager
def bar(description: str, total: float | None) -> Iterator[_Bar]:
    """A progress bar with done/total counts, elapsed time and ETA (silent when not on a terminal)."""
    if quiet() or not sys.stderr.isatty():
        yield _Bar(None, None)
        return
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[status]}"),
    ]
    with Progress(*columns, console=console, transient=False) as p:
        t = p.add_task(description, total=total, status="")
        yield _Bar(p, t)
