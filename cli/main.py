"""Entry point of the ``oodd-logs`` command.

Each command lives in its own module and imports torch / rerun inside its body, so
``oodd-logs --help`` stays instant. Library errors (:class:`oodd_logs.OoddError`) become one line
on stderr and exit code 1; usage errors exit 2 (click's convention).
"""

from __future__ import annotations

import importlib
import os
import sys

import click

from oodd_logs.errors import OoddError

#: command name -> "module:attribute". Modules are imported only when listed or run, and each
#: keeps its heavy imports (torch, rerun) inside the command body.
_COMMANDS = {
    "record": "oodd_logs.cli.record:record",
    "info": "oodd_logs.cli.info:info",
    "train": "oodd_logs.cli.train:train",
    "fit": "oodd_logs.cli.fit:fit",
    "scan": "oodd_logs.cli.scan:scan",
    "annotations": "oodd_logs.cli.annotations:annotations",
    "report": "oodd_logs.cli.report:report",
    "evaluate": "oodd_logs.cli.evaluate:evaluate",
    "topics": "oodd_logs.cli.topics:topics",
}


class _Group(click.Group):
    """Lazily loaded commands; project errors become one-line messages instead of tracebacks."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return [name for name in _COMMANDS if self.get_command(ctx, name) is not None]

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        target = _COMMANDS.get(name)
        if target is None:
            return None
        module, attr = target.split(":")
        try:
            return getattr(importlib.import_module(module), attr)
        except ModuleNotFoundError as exc:
            if exc.name == module:  # command not part of this build
                return None
            raise

    def invoke(self, ctx: click.Context):  # type: ignore[override]
        from oodd_logs.cli.output import numeric_warnings
        from oodd_logs.runtime.allocator import tune_allocator
        from oodd_logs.runtime.termination import Terminated, terminate_as_interrupt

        terminate_as_interrupt()  # kill (SIGTERM, SIGHUP) cleans up as Ctrl-C does
        tune_allocator()  # the command's process is ours (a library call never changes it)
        try:
            with numeric_warnings(_inputs(ctx)):
                return super().invoke(ctx)
        except OoddError as exc:
            click.echo(f"error: {exc}", err=True)
            ctx.exit(1)
        except (click.exceptions.Exit, click.ClickException, click.exceptions.Abort, SystemExit):
            raise
        except (RecursionError, MemoryError, OverflowError, ValueError, TypeError, KeyError, IndexError,
                AttributeError, UnicodeError, struct_error()) as exc:
            # Last resort: every input problem should have become an OoddError where the file is
            # parsed; reaching here is a bug, said in one line rather than a traceback.
            name = ctx.invoked_subcommand or "oodd-logs"
            click.echo(f"error: {name}: unexpected {type(exc).__name__}: {str(exc)[:200]} "
                       f"(this is a bug in oodd-logs; please report it with the input)", err=True)
            ctx.exit(1)
        except Terminated as exc:
            click.echo(f"terminated ({exc})", err=True)
            ctx.exit(128 + exc.signum)
        except KeyboardInterrupt:
            click.echo("interrupted", err=True)
            ctx.exit(130)


def struct_error() -> type[Exception]:
    import struct

    return struct.error


def _inputs(ctx: click.Context) -> str:
    """The input files the command line names (for warnings about them), as one short text."""
    protected = getattr(ctx, "_protected_args", None)  # click >= 8.2 (protected_args is deprecated there)
    if protected is None:
        protected = ctx.protected_args
    args = list(dict.fromkeys(a for a in [*protected, *ctx.args][1:] if a.endswith((".mcap", ".bag", ".db3")) and os.path.isfile(a)))
    if not args:
        return ctx.invoked_subcommand or "oodd-logs"
    return args[0] if len(args) == 1 else f"{args[0]} (and {len(args) - 1} more)"


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="oodd-logs", prog_name="oodd-logs")
def main() -> None:
    """Find out-of-distribution dynamics in recorded episodes (MCAP logs).

    Typical use: record or collect normal logs, `train` a dynamics model, `fit` its detectors,
    then `scan` new logs and open the results in Rerun or Foxglove.
    """


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
