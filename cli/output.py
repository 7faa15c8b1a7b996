"""Where the CLI writes: results on stdout, progress and warnings on stderr."""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Iterator
from typing import Any

import click

__all__ = ["console", "err_console", "print_json", "progress", "snippet_progress", "each_file", "print_lines",
           "numeric_warnings"]


#: The width tables are laid out in where stdout is a pipe or a file (which have no width): wide
#: enough that no table is squeezed, so each row stays one line; a table is only as wide as its cells.
PIPE_WIDTH = 4096


def console():
    """Results on stdout: a terminal's width (or ``$COLUMNS``), else :data:`PIPE_WIDTH`, so file
    names and cells are never cut or wrapped in a pipe or a file."""
    import os

    from rich.console import Console

    width = None if sys.stdout.isatty() or os.environ.get("COLUMNS") else PIPE_WIDTH
    return Console(soft_wrap=True, width=width)


def err_console():
    from rich.console import Console

    return Console(stderr=True, soft_wrap=True)


def print_json(doc: Any) -> None:
    """The one JSON document of a ``--json`` run, on stdout."""
    click.echo(json.dumps(doc, indent=2, default=_default))


def _default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"cannot serialise {type(o).__name__}")


def progress():
    """A rich progress display on stderr, shown only when stderr is a terminal."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    err = Console(stderr=True)
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=err,
        transient=True,
        disable=not sys.stderr.isatty(),
    )


def snippet_progress(bar):
    """A callback ``(path, episode_id, done, total)`` that shows the episode being scored on its own
    line of ``bar`` (a :func:`progress`): snippets done of its total, and the time remaining."""
    state: dict[str, object] = {}

    def update(path: str, episode_id: int, done: int, total: int) -> None:
        key = (path, episode_id)
        text = f"{path} episode {episode_id}: snippets"
        if "task" not in state:
            state["task"] = bar.add_task(text, total=total)
        elif state.get("key") != key:  # a new episode: its own count and rate
            bar.reset(state["task"], total=total, description=text)
        state["key"] = key
        bar.update(state["task"], completed=done, total=total)

    return update


def each_file(files, describe) -> tuple[list[Any], list[dict[str, str]]]:
    """``describe(file)`` for each file: with one file an error propagates (one line, exit 1);
    with several, a failing file is printed on stderr and collected, and the others go on."""
    from oodd_logs.errors import OoddError

    results, failed = [], []
    for f in files:
        try:
            with numeric_warnings(f):
                results.append(describe(f))
        except OoddError as exc:
            if len(files) == 1:
                raise
            failed.append({"file": f, "error": str(exc)})
            err_console().print(f"error: {exc}", markup=False, highlight=False)
    return results, failed


def print_lines(prefix: str, lines) -> None:
    """Warnings and notes on stderr, one per line, never interpreted as rich markup."""
    err = err_console()
    for line in lines:
        err.print(f"{prefix}: {line}", markup=False, highlight=False)


@contextlib.contextmanager
def numeric_warnings(label: str) -> Iterator[None]:
    """Numeric trouble (overflow, invalid values) in the work on ``label`` (a file) becomes one
    ``warning: LABEL: ...`` line, instead of a numpy ``RuntimeWarning`` per operation with Python
    source lines; other warnings pass through as usual."""
    import warnings

    import numpy as np

    with warnings.catch_warnings(record=True) as caught, np.errstate(over="warn", invalid="warn", divide="warn"):
        warnings.simplefilter("always", RuntimeWarning)
        try:
            yield
        finally:
            numeric = [w for w in caught if issubclass(w.category, RuntimeWarning) and " encountered in " in str(w.message)]
            for w in caught:
                if w not in numeric:
                    warnings.showwarning(w.message, w.category, w.filename, w.lineno)
            if numeric:
                kinds = sorted({str(w.message).split(" encountered")[0] for w in numeric})
                err_console().print(
                    f"warning: {label}: values too large for floating point ({', '.join(kinds)}); "
                    "they became inf or NaN",
                    markup=False, highlight=False,
                )
