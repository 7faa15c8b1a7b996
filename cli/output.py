"""Where the CLI writes: results on stdout, progress and warnings on stderr."""

from __future__ import annotations

import json
import sys
from typing import Any

import click

__all__ = ["console", "err_console", "print_json", "progress"]


def console():
    from rich.console import Console

    return Console(soft_wrap=True)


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
