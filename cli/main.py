"""Entry point of the ``oodd-logs`` command.

Each command lives in its own module and imports torch / rerun inside its body, so
``oodd-logs --help`` stays instant. Library errors (:class:`oodd_logs.OoddError`) become one line
on stderr and exit code 1; usage errors exit 2 (click's convention).
"""

from __future__ import annotations

import sys

import click

from oodd_logs.cli.info import info
from oodd_logs.errors import OoddError


class _Group(click.Group):
    """A group that turns project errors into one-line messages instead of tracebacks."""

    def invoke(self, ctx: click.Context):  # type: ignore[override]
        try:
            return super().invoke(ctx)
        except OoddError as exc:
            click.echo(f"error: {exc}", err=True)
            ctx.exit(1)
        except KeyboardInterrupt:
            click.echo("interrupted", err=True)
            ctx.exit(130)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="oodd-logs", prog_name="oodd-logs")
def main() -> None:
    """Find out-of-distribution dynamics in recorded episodes (MCAP logs).

    Typical use: record or collect normal logs, `train` a dynamics model, `fit` its detectors,
    then `scan` new logs and open the results in Rerun or Foxglove.
    """


main.add_command(info)

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
