"""``oodd-logs report``: one self-contained HTML (or Markdown) incident report of scan sidecars."""

from __future__ import annotations

import os

import click

from oodd_logs.cli.logspec import INPUT_FILE, logspec_options
from oodd_logs.cli.output import console, print_json, print_lines


@click.command()
@click.argument("sidecars", nargs=-1, required=True, type=INPUT_FILE)
@click.option("-o", "--output", "output", type=click.Path(dir_okay=False), metavar="FILE",
              help="The report file (default: RUN.report.html beside RUN.oodd.mcap; required with several sidecars).")
@click.option("--format", "fmt", type=click.Choice(["html", "md"]), default=None,
              help="html: one self-contained file, images embedded (default); md: Markdown with its PNGs beside it. "
                   "Default: from the -o name (.md), else html.")
@click.option("--max-alarms", type=click.IntRange(min=0), default=20, show_default=True,
              help="Alarms shown in detail, most severe (highest peak score) first.")
@click.option("--log", "log", type=INPUT_FILE, metavar="LOG",
              help="The source log, when it is not where the sidecar says (one sidecar only).")
@click.option("--force", is_flag=True, help="Replace an existing file that is not an oodd-logs report.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout instead of text.")
@logspec_options
def report(sidecars: tuple[str, ...], output: str | None, fmt: str | None, max_alarms: int, log: str | None,
           force: bool, as_json: bool, log_spec: dict | None) -> None:
    """Write an incident report of scan sidecars (RUN.oodd.mcap): what was scanned, a table per file
    and per episode, and for each alarm the log's state around it, the detectors' errors against
    their intervals, the attribution and the delay from a labelled onset. Reads the source log the
    sidecar names (or --log); without it the report is still written, without the state plots."""
    from oodd_logs.view.report import default_report_path, write_report

    if fmt is None:
        fmt = "md" if output is not None and output.lower().endswith(".md") else "html"
    if output is None:
        if len(sidecars) != 1:
            raise click.UsageError("several sidecars make one report: name it with -o FILE")
        output = default_report_path(sidecars[0], fmt)
    if log is not None and len(sidecars) != 1:
        raise click.UsageError("--log names the source log of one sidecar; give one sidecar with it")
    r = write_report(sidecars, output, fmt=fmt, max_alarms=max_alarms, log=log, log_spec=log_spec, force=force)
    if as_json:
        print_json(r.to_dict())
    else:
        out = console()
        out.print(f"report: {r.path}  ({r.alarms} alarms, {r.shown} shown)", markup=False, highlight=False)
        if r.images:
            out.print(f"images: {len(r.images)} PNG files beside it ({os.path.basename(r.images[0])} ...)",
                      markup=False, highlight=False)
    print_lines("warning", r.warnings)
