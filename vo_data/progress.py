"""The one progress-bar factory of both packages (rich).

Every long command shows the same bar: a bold label, the bar, ``done/total`` and a unit, any
live fields the caller updates (``reward``, ``best``, ``fps`` ...), elapsed time and an ETA. Bars
go to stderr, so a command's stdout (tables, ``--json``) stays clean, and they switch themselves
off when stderr is not a terminal (CI logs, pipes) or when the caller says so.

Usage::

    with progress_bar("embed", unit="frames") as bar:
        task = bar.add_task("embed", total=n)
        bar.advance(task)

    bar = progress_bar("pso", fields=("best {task.fields[best]:.4f}",))
    task = bar.add_task("pso", total=budget, best=float("nan"))
"""

from __future__ import annotations

from typing import Sequence

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


def progress_bar(label: str, *, unit: str = "", fields: Sequence[str] = (), enabled: bool = True,
                 transient: bool = True, console: Console | None = None) -> Progress:
    """A rich :class:`~rich.progress.Progress` in the project's layout (not started).

    Args:
        label: bold name at the left (usually the command).
        unit: what is counted (``frames``, ``runs``, ``tr``), after ``done/total``.
        fields: rich format strings over ``task.fields`` shown after the count.
        enabled: False gives a disabled bar (same API, prints nothing).
        transient: remove the bar when it stops (False: leave the final state on screen).
        console: where to draw (default: a stderr console).
    """
    console = console or Console(stderr=True)
    columns: list[ProgressColumn | str] = [TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn()]
    if unit:
        columns.append(TextColumn(unit))
    columns.extend(TextColumn(f) for f in fields)
    columns.extend([TimeElapsedColumn(), TimeRemainingColumn()])
    return Progress(*columns, console=console, transient=transient,
                    disable=not enabled or not console.is_terminal)
