"""The one progress display of every command: a rich progress bar on stderr, or nothing.

stdout keeps the commands' results (summary lines, tables, JSON), so the bar goes to stderr.
It is shown when ``enabled`` is true, or, with ``enabled=None``, when stderr is a terminal
(a redirected or piped stderr gets no bar); commands pass ``enabled=False`` for ``--quiet``.
A hidden bar does not import rich at all (``--help`` and library use stay light), and its
methods do nothing, so callers need no checks of their own.

Columns are given as short strings: ``"bar"`` (or ``"bar:30"``, a bar 30 cells wide),
``"count"`` (``3/10``), ``"percent"``, ``"elapsed"``, ``"remaining"``; anything else is a
rich text column format (``"{task.description}"``, ``"loss {task.fields[loss]:.4f}"``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

__all__ = ["ProgressBar"]


def _column(spec: str) -> Any:
    from rich import progress as rp

    if spec == "bar" or spec.startswith("bar:"):
        width = int(spec[4:]) if spec.startswith("bar:") else 40
        return rp.BarColumn(bar_width=width)
    named = {
        "count": rp.MofNCompleteColumn,
        "percent": rp.TaskProgressColumn,
        "elapsed": rp.TimeElapsedColumn,
        "remaining": rp.TimeRemainingColumn,
    }
    return named[spec]() if spec in named else rp.TextColumn(spec)


class ProgressBar:
    """A rich ``Progress`` with the given columns on stderr (or on ``console``), or a no-op.

    ``transient``: the bar disappears when it stops (else its last state stays on screen).
    Use it as a context manager (or :meth:`start` / :meth:`stop`); tasks are rich task ids.
    """

    def __init__(
        self,
        columns: Sequence[str],
        *,
        enabled: bool | None = None,
        transient: bool = False,
        console: Any = None,
    ) -> None:
        if enabled is None:
            enabled = console.is_terminal if console is not None else sys.stderr.isatty()
        self.shown = bool(enabled)
        self._bar: Any = None
        if not self.shown:
            return
        from rich.console import Console
        from rich.progress import Progress

        self._bar = Progress(
            *(_column(c) for c in columns),
            console=console if console is not None else Console(stderr=True),
            transient=transient,
        )

    def __enter__(self) -> ProgressBar:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> ProgressBar:
        if self._bar is not None:
            self._bar.start()
        return self

    def stop(self) -> None:
        if self._bar is not None:
            self._bar.stop()

    def add_task(self, description: str = "", total: float | None = None, **fields: Any) -> Any:
        """A new task (``fields``: the values its text columns show); ``None`` when hidden."""
        if self._bar is None:
            return None
        return self._bar.add_task(description, total=total, **fields)

    def update(self, task: Any, **changes: Any) -> None:
        """rich's ``update``: ``completed=``, ``advance=``, ``description=``, fields."""
        if self._bar is not None:
            self._bar.update(task, **changes)

    def advance(self, task: Any, n: float = 1) -> None:
        self.update(task, advance=n)

    def complete(self, task: Any, **fields: Any) -> None:
        """Fill ``task``'s bar to its total."""
        if self._bar is not None:
            self._bar.update(task, completed=self._bar.tasks[task].total, **fields)

    def print(self, text: str) -> None:
        """One line above the bar (rich markup), when the bar is shown."""
        if self._bar is not None:
            self._bar.console.print(text, soft_wrap=True)

    def log(self, text: str) -> None:
        """A timestamped line above the bar, when the bar is shown."""
        if self._bar is not None:
            self._bar.console.log(text)
