"""``oodd-logs scan``: the main job."""

from __future__ import annotations

import sys

import click

from oodd_logs.cli.logspec import INPUT_FILE, logspec_options
from oodd_logs.cli.output import console, err_console, print_json, progress, snippet_progress

EXIT_OOD = 3


def _workers_option(ctx: click.Context, param: click.Parameter, value: str | int) -> int | None:
    """``auto`` -> None (the library picks, see oodd_logs.scan.job.auto_workers), else an int >= 1."""
    if isinstance(value, int):
        return value
    if str(value).lower() == "auto":
        return None
    try:
        n = int(value)
    except ValueError:
        raise click.BadParameter(f"{value!r} is neither auto nor a number") from None
    if n < 1:
        raise click.BadParameter(f"{n} is not >= 1")
    return n


@click.command()
@click.argument("files", nargs=-1, required=True, metavar="LOG_DIR_OR_GLOB...", type=click.Path())
@click.option("--model", "-m", "model", required=True, type=INPUT_FILE, help="Fitted artifact (from `oodd-logs fit`).")
@click.option("-o", "--out", default=None, type=click.Path(dir_okay=False), help="Sidecar path (one input file only). Default: RUN.oodd.mcap beside the log.")
@click.option("--out-dir", default=None, type=click.Path(file_okay=False), help="Write sidecars (and .rrd files) into this folder.")
@click.option("--rerun", "rerun", default="auto", show_default=True,
              help="Where the Rerun stream goes: auto (a running viewer, else save an .rrd beside the sidecar), save:PATH.rrd, spawn, connect[:URL], none.")
@click.option("--recording-id", default=None, metavar="ID",
              help="Rerun recording id. Default: one derived from the log's bytes (printed), so `rerun mcap convert "
                   "LOG --application-id oodd-logs --recording-id ID` merges the log with the scan in one recording.")
@click.option("--rerun-source-topics", is_flag=True,
              help="Also send the log's own numeric topics into the Rerun recording (on its message_log_time "
                   "timeline), so one viewer shows the physics beside the detections.")
@click.option("--stride", default=1, show_default=True, type=click.IntRange(min=1), help="Steps between snippet starts.")
@click.option("--threshold", type=click.Choice(["intervals", "mean_std", "max"]), default=None,
              help="Detector family; default: the one the artifact was fitted with.")
@click.option("--alarm-rule", type=click.Choice(["cusum", "any-detector"]), default=None,
              help="What makes an alarm: cusum (sequential, fitted to the model's false-alarm budget) or "
                   "any-detector (every flagged window, the thesis's rule). Default: the model's (cusum "
                   "where fitted). Per-snippet verdicts are the same either way.")
@click.option("--batch-size", default=512, show_default=True, type=click.IntRange(min=1), help="Snippets per forward pass (each runs every mask).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
              help="Where the model runs (auto: cuda if available).")
@click.option("--no-steps", is_flag=True, help="Leave the per-step /oodd/steps topic out of the sidecar.")
@click.option("--no-layout", is_flag=True, help="Do not write the Foxglove layout RUN.oodd.layout.json beside the sidecar.")
@click.option("--precision", type=click.Choice(["auto", "fp32", "bf16"]), default="auto", show_default=True,
              help="auto: the precision the model was fitted at (fp32 where bf16 units are missing).")
@click.option("--workers", "-j", default="auto", show_default=True, callback=_workers_option, metavar="auto|N",
              help="Processes on this machine: several files are scanned that many at once; one file has its "
                   "snippets split over them (this process reads and writes). auto: one per core for several "
                   "files or a file over 1 MiB, else 1 (also on a GPU).")
@click.option("--threads", default=None, type=click.IntRange(min=1),
              help="torch threads per scanning process. Default: 1 with --workers > 1 or --scheduler, else torch's default.")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Scan on a Dask cluster (tcp://HOST:8786); its workers must see the files at the same paths. Needs oodd-logs[dask].")
@click.option("--force", is_flag=True,
              help="Rescan files whose sidecar is already up to date (same input, model and options), and write "
                   "over an existing file of another kind (a log, a model, another log's sidecar) at an output "
                   "path; never over an input of the run.")
@click.option("--fail-on-ood", is_flag=True, help=f"Exit {EXIT_OOD} when anything was flagged and no file failed (to gate a pipeline).")
@logspec_options
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout instead of tables.")
def scan(files, model, out, out_dir, rerun, recording_id, rerun_source_topics, stride, threshold, alarm_rule, batch_size,
         device, no_steps, no_layout, precision, workers, threads, scheduler, force, fail_on_ood, as_json, log_spec=None):
    """Scan logs for out-of-distribution dynamics.

    Writes RUN.oodd.mcap (per-snippet annotations; open it with the log in Foxglove, with the
    layout RUN.oodd.layout.json) and a Rerun recording (RUN.oodd.rrd unless a viewer is running;
    open it with `rerun RUN.oodd.rrd`).

    LOG_DIR_OR_GLOB: log files, folders (every *.mcap below, sidecars excepted) or quoted globs.
    A sidecar already up to date is skipped unless --force. Exit 1 when any file failed (the
    others are still scanned and listed); 3 with --fail-on-ood when something was flagged.

    Logs another tool recorded are read with the log spec stored in the model (the spec options
    override its keys); the annotations carry the log's own times, so they line up with it.
    """
    from oodd_logs.scan.core import ScanConfig
    from oodd_logs.scan.job import ScanJob, run_scan

    if out is not None and out_dir is not None:
        raise click.UsageError("-o/--out and --out-dir exclude each other: -o names one sidecar, --out-dir a folder for them")
    job = ScanJob(
        model=model,
        config=ScanConfig(stride=stride, threshold=threshold, batch_size=batch_size, device=device, precision=precision,
                          log_spec=log_spec, alarm_rule=alarm_rule),
        out=out,
        out_dir=out_dir,
        rerun=rerun,
        sidecar_steps=not no_steps,
        workers=workers,
        threads=threads,
        scheduler=scheduler,
        force=force,
        overwrite=force,
        layout=not no_layout,
        recording_id=recording_id or None,
        rerun_source_topics=rerun_source_topics,
    )
    err = err_console()
    with progress() as bar:
        task = bar.add_task("scanning", total=None)

        def on_start(paths):
            bar.update(task, total=len(paths), description=f"scanning {len(paths)} file(s)")

        def on_episode(path, summary):
            bar.update(task, description=f"{path} episode {summary.episode_id}")

        def on_file(result):
            bar.update(task, advance=1, description=f"{result.path}: {result.status}")

        report = run_scan(list(files), job, on_start=on_start, on_episode=on_episode, on_file=on_file,
                          on_snippets=snippet_progress(bar) if bar.live.is_started else None)
    results = report.files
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
        print_json(report.to_dict())
    elif len(results) == 1 and results[0].outcome is not None:
        _tables(results)
    else:
        _summary_table(report)
    # skipped files count too: their flags come from their up-to-date sidecars
    if report.failed:
        sys.exit(1)
    if fail_on_ood and report.flagged:
        sys.exit(EXIT_OOD)


def _summary_table(report) -> None:
    """One line per file, then the totals: what a fleet scan needs to see."""
    from rich.table import Table

    out = console()
    t = Table(title=f"{len(report.files)} file(s), {report.backend}, {report.workers} worker(s)", title_justify="left")
    for col in ("file", "episodes", "steps", "flagged", "spans", "status"):
        # a path folds onto more lines in a narrow terminal; it is never cut short
        t.add_column(col, justify="left" if col in ("file", "status") else "right", overflow="fold" if col == "file" else "ellipsis")
    for r in report.files:
        c = r.counts

        def num(key, _c=c):
            v = _c.get(key)
            return "-" if v is None else str(v)

        if r.status == "failed":
            status = "failed (below)"
        elif r.status == "skipped":
            status = "skipped (up to date)"
        else:
            status = f"scanned in {r.seconds:.1f} s"
        share = f"{r.flagged_share:.1%}" if c.get("snippets") else "-"
        t.add_row(r.path, num("episodes"), num("steps"), share, num("spans"), status)
    out.print(t)
    for r in report.failed:  # the whole message, unwrapped: it names the file and the problem
        out.print(f"failed: {r.error}", markup=False, highlight=False)
    tot = report.totals()
    rate = f", {tot['steps_per_s']:.0f} steps/s" if tot["steps_per_s"] else ""
    out.print(
        f"{tot['scanned']} scanned, {tot['skipped']} skipped (up to date), {tot['failed']} failed; "
        f"{tot['flagged_files']} file(s) with flagged snippets; {tot['wall_s']:.1f} s{rate}",
        markup=False,
        highlight=False,
    )
    if any(r.rerun and r.rerun.startswith("save:") for r in report.files):
        out.print("rerun:       each file's .rrd is beside its sidecar (open with: rerun FILE.oodd.rrd)", markup=False, highlight=False)


def _tables(results) -> None:
    from rich.table import Table

    out = console()
    for r in results:
        if r.outcome is None:
            continue
        o = r.outcome
        t = Table(title=f"{r.path}  ({o.scan.threshold_method}, {len(o.scan.detector_names)} detectors, "
                        f"{o.scan.alarm_rule} alarms)", title_justify="left")
        # no ground-truth columns for a log without ground truth: a "-" there would read as "none"
        truth = o.scan.has_ground_truth
        cols = ["episode", "steps", "snippets", "flagged", "first alarm", "driven by", "longest span"]
        for col in cols + (["onset (truth)", "alarm vs onset"] if truth else []):
            t.add_column(col, justify="left" if col == "driven by" else "right")
        for s in o.summaries:
            row = [
                str(s.episode_id) + (f" @{s.first_step}" if s.first_step else ""),
                str(s.steps),
                str(s.snippets),
                f"{s.flagged_share:.1%}",
                _first_alarm(s),
                _driven_by(s),
                f"{s.longest_span} steps" if s.longest_span else "-",
            ]
            if truth:
                row += ["-" if s.onset_step is None else f"step {s.onset_step}", _versus_onset(s)]
            t.add_row(*row)
        out.print(t)
        share = o.flagged / o.snippets if o.snippets else 0.0
        out.print(
            f"{len(o.summaries)} episodes, {o.steps} steps, {o.snippets} snippets, {share:.1%} flagged, "
            f"{sum(len(s.spans) for s in o.summaries)} alarms ({o.scan.alarm_rule}); {o.timings.total:.1f} s",
            markup=False,
            highlight=False,
        )
        out.print(f"annotations: {r.sidecar}", markup=False, highlight=False)
        if r.rerun and r.rerun.startswith("save:"):
            path = r.rerun[len("save:") :]
            out.print(f"rerun:       {path}   (open with: rerun {path})", markup=False, highlight=False)
        elif r.rerun:
            out.print(f"rerun:       sent to {r.rerun}", markup=False, highlight=False)
        if r.recording_id:
            out.print(f"recording:   {r.recording_id}   (import the log into it: rerun mcap convert {r.path} "
                      f"--application-id oodd-logs --recording-id {r.recording_id})", markup=False, highlight=False)
        out.print("foxglove:    open the log and its sidecar together; /oodd/steps.score is the score aligned with the log",
                  markup=False, highlight=False)
        if r.layout:
            out.print(f"layout:      {r.layout}   (Foxglove: Layouts > Import from file)", markup=False, highlight=False)


def _first_alarm(s) -> str:
    """When the data first showed an alarm: the last step of its first flagged window, and its
    log time since the episode's first observation."""
    if s.first_detection_step is None:
        return "-"
    return f"alarm at step {s.first_detection_step} (t+{(s.first_detection_ns - s.start_ns) / 1e9:.2f} s)"


def _driven_by(s) -> str:
    """The features that drove the first alarm, with their shares of its normalised error."""
    first = min(s.spans, key=lambda sp: sp.detected_at, default=None)
    return first.driven_by(2) if first is not None and first.attribution else "-"


def _versus_onset(s) -> str:
    """The first alarm against the labelled onset; a pre-onset alarm says so, with the first alarm
    raised at or after the onset where there is one (what ``evaluate`` counts as the detection)."""
    if s.onset_step is None:
        return "-"
    off = s.first_alarm_offset
    if off is None:
        return "no alarm"
    if off >= 0:
        return f"+{off} after onset"
    text = f"{-off} before onset: pre-onset alarm"
    after = [sp.detected_at for sp in s.spans if sp.detected_at >= s.onset_step]
    return text + (f"; next alarm +{after[0] - s.onset_step} after" if after else "; no alarm after onset")
