"""``oodd-logs annotations``: list what a scan's sidecar flagged."""

from __future__ import annotations

import click

from oodd_logs.cli.logspec import INPUT_FILE
from oodd_logs.cli.output import console, each_file, print_json, print_lines


@click.command()
@click.argument("files", nargs=-1, required=True, type=INPUT_FILE)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout instead of tables.")
def annotations(files: tuple[str, ...], as_json: bool) -> None:
    """List the flagged spans of scan sidecars (RUN.oodd.mcap): where the dynamics went OOD."""
    from oodd_logs.view.sidecar import summarize_sidecar
    results, failed = each_file(files, summarize_sidecar)
    if as_json:
        print_json({"files": results, "failed": failed})
    else:
        for r in results:
            _table(r)
    for r in results:
        print_lines("warning", r["warnings"])
    if failed:
        raise SystemExit(1)


def _table(r: dict) -> None:
    from datetime import datetime, timezone

    from rich.table import Table

    out = console()
    dets = ", ".join(r["detectors"])
    out.print(
        f"[bold]{r['file']}[/bold]  scan of {r['input_file'] or '?'} "
        f"(artifact {r['artifact_sha256'][:12] or '?'}, oodd-logs {r['software_version'] or '?'})",
        highlight=False,
    )
    out.print(
        f"{r['episodes']} episodes, {r['snippets']} snippets (Δ={r['snippet_len']}, C={r['context_len']}), "
        f"{r['flagged_snippets']} flagged, {len(r['spans'])} spans; "
        f"{len(r['detectors'])} detectors ({r['threshold_method']}): {dets}",
        highlight=False,
    )
    if r["unscanned"]:
        short = ", ".join(f"{u['episode_id']} ({u['num_observations']} obs)" for u in r["unscanned"])
        out.print(f"not scanned (shorter than a snippet): {short}", highlight=False)
    if not r["spans"]:
        out.print("no OOD spans", highlight=False)
        return
    starts = [datetime.fromtimestamp(sp["start_ns"] // 1_000_000_000, tz=timezone.utc) for sp in r["spans"]]
    days = {d.date() for d in starts}
    # One date for the whole table keeps the rows narrow; logs spanning days show it per row.
    fmt = "%H:%M:%S" if len(days) == 1 else "%Y-%m-%d %H:%M:%S"
    if len(days) == 1:
        out.print(f"spans (times UTC on {next(iter(days))}):", highlight=False)
    t = Table(title_justify="left")
    for col, just in [
        ("ep", "right"),
        ("steps", "right"),
        ("len", "right"),
        ("start", "left"),
        ("dur", "right"),
        ("snippets", "right"),
        ("peak", "right"),
        ("detectors", "left"),
    ]:
        # Only the detector list may wrap; numbers and times stay whole.
        t.add_column(col, justify=just, no_wrap=col != "detectors", min_width=12 if col == "start" else None)
    for s, start in zip(r["spans"], starts, strict=True):
        ms = (s["start_ns"] % 1_000_000_000) // 1_000_000
        peak = "-" if s["peak_score"] is None else f"{s['peak_score']:.4g}"
        t.add_row(
            str(s["episode_id"]),
            f"{s['first_step']}-{s['last_step']}",
            str(s["length"]),
            f"{start:{fmt}}.{ms:03d}",
            f"{(s['end_ns'] - s['start_ns']) / 1e9:.3f}s",
            str(s["num_snippets"]),
            peak,
            ", ".join(s["detectors"]),
        )
    out.print(t)
