"""``oodd-logs evaluate``: score a fitted model on labelled logs, per threshold method."""

from __future__ import annotations

import click

from oodd_logs.cli.logspec import INPUT_FILE, logspec_options
from oodd_logs.cli.output import console, err_console, print_json, progress, snippet_progress

_METHODS = ["intervals", "mean_std", "max"]


@click.command()
@click.argument("files", nargs=-1, required=True, type=INPUT_FILE)
@click.option("--model", "-m", "model", required=True, type=INPUT_FILE, help="Fitted artifact (from `oodd-logs fit`).")
@click.option("--threshold", type=click.Choice([*_METHODS, "all"]), default="all", show_default=True,
              help="Threshold method to score; all = every method (the model runs once either way).")
@click.option("--stride", default=1, show_default=True, type=click.IntRange(min=1), help="Steps between snippet starts.")
@click.option("--batch-size", default=512, show_default=True, type=click.IntRange(min=1), help="Snippets per forward pass.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
              help="Where the model runs (auto: cuda if available).")
@click.option("--per-episode", is_flag=True, help="With --json: include one row per episode.")
@click.option("--strict", is_flag=True,
              help="A log without ground truth (perturbation labels) is an error instead of a warning.")
@logspec_options
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout instead of a table.")
def evaluate(files, model, threshold, stride, batch_size, device, per_episode, strict, as_json, log_spec=None):
    """Score MODEL on labelled logs FILES (recorded with ground-truth perturbation labels).

    All files are pooled. Snippets are ID (no perturbed step), OOD (whole reconstruction window
    perturbed) or mixed; see docs/metrics.md for every metric. Logs another tool recorded are read
    with the log spec stored in MODEL (the spec options override its keys; --ground-truth names
    their labels).
    """
    from oodd_logs.errors import ConfigError
    from oodd_logs.evaluation.evaluate import (
        evaluate_events,
        event_rows,
        files_without_truth,
        report_rows,
        scan_for_evaluation,
    )
    from oodd_logs.evaluation.metrics import evaluate_scans

    err = err_console()
    methods = _METHODS if threshold == "all" else [threshold]

    def warn(text: str) -> None:
        err.print(f"warning: {text}", markup=False, highlight=False)

    with progress() as bar:
        task = bar.add_task("evaluating", total=len(files))
        scans = scan_for_evaluation(
            list(files), model, methods=methods, stride=stride, batch_size=batch_size, device=device,
            warn=warn, on_file=lambda _p: bar.update(task, advance=1), log_spec=log_spec,
            on_snippets=snippet_progress(bar) if bar.live.is_started else None,
        )
    first_scans = next(iter(scans.values()))
    if not any(fs.episodes for fs in first_scans):
        raise ConfigError(f"{', '.join(files)}: no episode is long enough for a snippet; nothing to evaluate")
    for path in files_without_truth(first_scans):
        text = f"{path}: no ground truth (perturbation labels): every alarm in it counts as a false alarm"
        if strict:
            raise ConfigError(text + " (--strict)")
        warn(text)
    reports = {m: evaluate_scans(fs) for m, fs in scans.items()}
    events = evaluate_events(scans, model, stride=stride)
    if as_json:
        print_json({
            "model": model,
            "files": list(files),
            "stride": stride,
            "methods": {m: r.to_dict(episodes=per_episode) for m, r in reports.items()},
            "events": {m: {rule: e.to_dict(episodes=per_episode) for rule, e in by.items()} for m, by in events.items()},
        })
        return
    from rich.table import Table

    first = next(iter(reports.values()))
    out = console()
    t = Table(
        title=f"{len(files)} file(s), {first.num_episodes} episodes, {first.num_snippets} snippets "
              f"(Δ={first.snippet_len}, C={first.context_len}, stride {stride})",
        title_justify="left",
    )
    t.add_column("metric")
    for m in reports:
        t.add_column(m, justify="right")
    for label, values in report_rows(reports):
        t.add_row(label, *values)
    out.print(t)
    out.print(
        f"{first.num_perturbed_episodes} perturbed episode(s) (+{first.num_unscorable_perturbed} with no snippet after "
        f"the onset), {first.num_unperturbed_episodes} unperturbed; delays in steps from the onset to the end of the "
        "first flagged snippet",
        markup=False, highlight=False,
    )
    cols, rows = event_rows(events)
    t = Table(title="alarms (events) per threshold method / alarm rule", title_justify="left")
    t.add_column("metric")
    for c in cols:
        t.add_column(c, justify="right")
    for label, values in rows:
        t.add_row(label, *values)
    out.print(t)
    out.print(
        "false alarms are alarms raised before the onset or in unperturbed episodes, per hour of that nominal "
        "operation; a delay runs from the onset to the first alarm raised at or after it (its detected_at)",
        markup=False, highlight=False,
    )
