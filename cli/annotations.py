"""``oodd-logs annotations``: list what a scan's sidecar flagged."""

from __future__ import annotations

import click

from oodd_logs.cli.logspec import INPUT_FILE
from oodd_logs.cli.output import console, each_file, print_json, print_lines


@click.command()
@click.argument("files", nargs=-1, required=True, type=INPUT_FILE)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout instead of tables.")
def annotations(files: tuple[str, ...], as_json: bool) -> None:
    """List the alarms of scan sidecars (RUN.oodd.mcap): when the data showed OOD dynamics
    (the alarm's step and log time) and which steps the evidence covers."""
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
        f"{r['flagged_snippets']} flagged, {len(r['spans'])} alarms ({r['alarm_rule']}); "
        f"{len(r['detectors'])} detectors ({r['threshold_method']}): {dets}",
        highlight=False,
    )
    if r["unscanned"]:
        short = ", ".join(f"{u['episode_id']} ({u['num_observations']} obs)" for u in r["unscanned"])
        out.print(f"not scanned (shorter than a snippet): {short}", highlight=False)
    if not r["spans"]:
        out.print("no OOD alarms", highlight=False)
        return
    # every time shown is when the data showed the alarm (detected_at), never the evidence start
    alarms = [datetime.fromtimestamp(sp["detected_at_ns"] // 1_000_000_000, tz=timezone.utc) for sp in r["spans"]]
    days = {d.date() for d in alarms}
    # One date for the whole table keeps the rows narrow; logs spanning days show it per row.
    fmt = "%H:%M:%S" if len(days) == 1 else "%Y-%m-%d %H:%M:%S"
    if len(days) == 1:
        out.print(f"alarms (times UTC on {next(iter(days))}):", highlight=False)
    t = Table(title_justify="left")
    for col, just in [
        ("ep", "right"),
        ("alarm", "left"),
        ("evidence", "right"),
        ("dur", "right"),
        ("snippets", "right"),
        ("peak", "right"),
        ("detectors", "left"),
        ("driven by", "left"),
    ]:
        # Only the detector and feature lists may wrap; numbers and times stay whole.
        wraps = col in ("detectors", "driven by")
        t.add_column(col, justify=just, no_wrap=not wraps, overflow="fold" if wraps else "ellipsis")
    for s, at in zip(r["spans"], alarms, strict=True):
        ms = (s["detected_at_ns"] % 1_000_000_000) // 1_000_000
        peak = "-" if s["peak_score"] is None else f"{s['peak_score']:.4g}"
        t.add_row(
            str(s["episode_id"]),
            f"{s['detected_at']} at {at:{fmt}}.{ms:03d}",
            f"{s['evidence_start']}-{s['last_step']} ({s['length']})",
            f"{s['duration_s']:.3f}s",
            str(s["num_snippets"]),
            peak,
            ", ".join(s["detectors"]),
            ", ".join(f"{a['name']} {a['share']:.0%}" for a in s.get("attribution", [])[:2]) or "-",
        )
    out.print(t)
