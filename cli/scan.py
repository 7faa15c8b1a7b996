"""``oodd-logs scan``: the main job."""

from __future__ import annotations

import sys

import click

from oodd_logs.cli.output import console, err_console, print_json, progress

EXIT_OOD = 3


@click.command()
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--model", "-m", "model", required=True, type=click.Path(dir_okay=False), help="Fitted artifact (from `oodd-logs fit`).")
@click.option("-o", "--out", default=None, type=click.Path(dir_okay=False), help="Sidecar path (one input file only). Default: RUN.oodd.mcap beside the log.")
@click.option("--out-dir", default=None, type=click.Path(file_okay=False), help="Write sidecars (and .rrd files) into this folder.")
@click.option("--rerun", "rerun", default="auto", show_default=True,
              help="Where the Rerun stream goes: auto (a running viewer, else save an .rrd beside the sidecar), save:PATH.rrd, spawn, connect[:URL], none.")
@click.option("--stride", default=1, show_default=True, type=click.IntRange(min=1), help="Steps between snippet starts.")
@click.option("--threshold", type=click.Choice(["intervals", "mean_std", "max"]), default=None,
              help="Detector family; default: the one the artifact was fitted with.")
@click.option("--batch-size", default=512, show_default=True, type=click.IntRange(min=1), help="Snippets per forward pass (each runs every mask).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--no-steps", is_flag=True, help="Leave the per-step /oodd/steps topic out of the sidecar.")
@click.option("--fail-on-ood", is_flag=True, help=f"Exit {EXIT_OOD} when anything was flagged (to gate a pipeline).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout instead of tables.")
def scan(files, model, out, out_dir, rerun, stride, threshold, batch_size, device, no_steps, fail_on_ood, as_json):
    """Scan logs for out-of-distribution dynamics.

    Writes RUN.oodd.mcap (per-snippet annotations; open it with the log in Foxglove) and a Rerun
    recording (RUN.oodd.rrd unless a viewer is running; open it with `rerun RUN.oodd.rrd`).
    """
    from oodd_logs.scan import ScanConfig
    from oodd_logs.scanjob import ScanJob, run_scan

    job = ScanJob(
        model=model,
        config=ScanConfig(stride=stride, threshold=threshold, batch_size=batch_size, device=device),
        out=out,
        out_dir=out_dir,
        rerun=rerun,
        sidecar_steps=not no_steps,
    )
    err = err_console()
    with progress() as bar:
        task = bar.add_task("scanning", total=None)

        def on_episode(path, summary):
            bar.update(task, advance=1, description=f"{path} episode {summary.episode_id}")

        results = run_scan(list(files), job, on_episode=on_episode)
    for r in results:
        if r.error:
            err.print(f"error: {r.error}", markup=False, highlight=False)
        elif r.outcome is not None:
            for w in r.outcome.scan.warnings:
                err.print(f"warning: {w}", markup=False, highlight=False)
            if r.outcome.scan.unscanned:
                n = len(r.outcome.scan.unscanned)
                err.print(f"note: {r.path}: {n} episode run(s) shorter than a snippet were not scanned", markup=False, highlight=False)
    if as_json:
        print_json({"files": [r.to_dict() for r in results]})
    else:
        _tables(results)
    failed = any(r.error for r in results)
    flagged = any(r.outcome is not None and r.outcome.flagged for r in results)
    if failed:
        sys.exit(1)
    if fail_on_ood and flagged:
        sys.exit(EXIT_OOD)


def _tables(results) -> None:
    from rich.table import Table

    out = console()
    for r in results:
        if r.outcome is None:
            continue
        o = r.outcome
        t = Table(title=f"{r.path}  ({o.scan.threshold_method}, {len(o.scan.detector_names)} detectors)", title_justify="left")
        for col in ("episode", "steps", "snippets", "flagged", "first detection", "longest span", "onset (truth)"):
            t.add_column(col, justify="right")
        for s in o.summaries:
            first = "-"
            if s.first_detection_step is not None:
                first = f"step {s.first_detection_step} (t+{(s.first_detection_ns - s.start_ns) / 1e9:.2f} s)"
            t.add_row(
                str(s.episode_id) + (f" @{s.first_step}" if s.first_step else ""),
                str(s.steps),
                str(s.snippets),
                f"{s.flagged_share:.1%}",
                first,
                f"{s.longest_span} steps" if s.longest_span else "-",
                "-" if s.onset_step is None else f"step {s.onset_step}",
            )
        out.print(t)
        share = o.flagged / o.snippets if o.snippets else 0.0
        out.print(
            f"{len(o.summaries)} episodes, {o.steps} steps, {o.snippets} snippets, {share:.1%} flagged, "
            f"{len(o.scan.spans)} spans; {o.timings.total:.1f} s",
            markup=False,
            highlight=False,
        )
        out.print(f"annotations: {r.sidecar}", markup=False, highlight=False)
        if r.rerun and r.rerun.startswith("save:"):
            path = r.rerun[len("save:") :]
            out.print(f"rerun:       {path}   (open with: rerun {path})", markup=False, highlight=False)
        elif r.rerun:
            out.print(f"rerun:       sent to {r.rerun}", markup=False, highlight=False)
        out.print("foxglove:    open the log and its sidecar together to see /oodd/* beside the log's topics", markup=False, highlight=False)
