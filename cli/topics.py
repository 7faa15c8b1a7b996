"""``oodd-logs topics``: the topics and numeric fields of any MCAP log, to write a log spec from."""

from __future__ import annotations

import click

from oodd_logs.cli.logspec import INPUT_FILE
from oodd_logs.cli.output import console, err_console, print_json


@click.command()
@click.argument("file", type=INPUT_FILE)
@click.option("--sample", default=10, show_default=True, type=click.IntRange(min=1),
              help="Messages per topic decoded to find the fields.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout instead of tables.")
def topics(file: str, sample: int, as_json: bool) -> None:
    """List the topics of FILE: encodings, schemas, message counts, rates and numeric fields.

    The fields are printed as --state / --action take them (TOPIC:FIELD); an array field can be
    named whole (one feature per element) or by element (FIELD[i]).
    """
    from oodd_logs.io.topics import list_topics

    listing = list_topics(file, sample=sample)
    for w in listing.warnings:
        err_console().print(f"warning: {w}", markup=False, highlight=False)
    if as_json:
        print_json(listing.to_dict())
        return
    _print(listing)


def _print(listing) -> None:
    from rich.table import Table

    out = console()
    t = Table(title=listing.path + ("  (an oodd-logs episode log)" if listing.episode_log else ""), title_justify="left")
    for col, justify in (("topic", "left"), ("encoding", "left"), ("schema", "left"), ("messages", "right"),
                         ("rate", "right"), ("numeric fields", "right")):
        t.add_column(col, justify=justify, overflow="fold")  # topic and type names are never cut
    for s in listing.topics:
        rate = f"{s.rate_hz:.4g} Hz" if s.rate_hz else "-"
        fields = str(len(s.fields)) if not s.note else "-"
        t.add_row(s.topic, s.message_encoding, s.schema_name or "-", str(s.messages), rate, fields)
    out.print(t)
    for s in listing.topics:
        if s.note:
            out.print(f"{s.topic}: {s.note}", markup=False, highlight=False)
            continue
        if not s.fields:
            continue
        for f in s.fields:
            extra = f"   ({f.length} values: whole array, or [0]..[{f.length - 1}])" if f.kind == "array" else (
                "   (bool)" if f.kind == "bool" else "")
            out.print(f"  {s.topic}:{f.path}{extra}", markup=False, highlight=False)
