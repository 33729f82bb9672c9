"""What every ``roboloc`` command shares: global flags, progress, JSON output, file policy.

Library functions report progress through a plain callback ``on_progress(done, total)``
(:data:`ProgressFn`); :func:`progress` turns that into a rich progress bar with an ETA on a
terminal, and into nothing under ``--quiet``, ``--json`` or when stderr is not a terminal.
:func:`emit` prints a command's result either as text (for people) or as one JSON document
(``--json``, for scripts). Command modules import only :mod:`typer` at module level so that
``roboloc --help`` stays fast.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

__all__ = [
    "STATE",
    "CliState",
    "ProgressFn",
    "emit",
    "progress",
    "progress_bar",
    "show_progress",
    "warn",
]

ProgressFn = Callable[[int, int], None]
"""``on_progress(done, total)``: called by long library work; total may grow."""


@dataclass
class CliState:
    """The global flags of one ``roboloc`` invocation (set by the app callback)."""

    quiet: bool = False
    json: bool = False
    debug: bool = False

    def reset(self) -> None:
        self.quiet = self.json = self.debug = False


STATE = CliState()


def _show_progress() -> bool:
    return not (STATE.quiet or STATE.json) and sys.stderr.isatty()


def progress_bar() -> Any:
    """The rich progress bar every command uses (description, bar, done/total, elapsed, ETA;
    on stderr, cleared when done)."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        SpinnerColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        SpinnerColumn(),
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=True,
    )


def show_progress() -> bool:
    """Whether progress is drawn: stderr is a terminal and neither --quiet nor --json."""
    return _show_progress()


@contextmanager
def progress(description: str, total: int | None = None) -> Iterator[ProgressFn]:
    """A progress callback for ``description``; a bar with an ETA on a terminal only."""
    if not _show_progress():
        yield lambda done, total_: None
        return
    bar = progress_bar()
    with bar:
        task = bar.add_task(description, total=total)

        def update(done: int, total_: int) -> None:
            bar.update(task, completed=done, total=total_)

        yield update


def warn(message: str) -> None:
    """A one-line warning on stderr (kept under ``--json``; dropped under ``--quiet``)."""
    if not STATE.quiet:
        print(f"roboloc: warning: {message}", file=sys.stderr)


def emit(result: dict[str, Any], text: Callable[[], None] | str) -> None:
    """Print ``result`` as JSON under ``--json``; otherwise ``text`` (a string or a printer)."""
    if STATE.json:
        print(json.dumps(result, indent=2, sort_keys=False, default=_jsonable))
        return
    if STATE.quiet:
        return
    if callable(text):
        text()
    else:
        print(text)


def _jsonable(value: Any) -> Any:
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)
