"""``oodd-logs evaluate``: score a fitted model on labelled logs, per threshold method."""

from __future__ import annotations

import click

from oodd_logs.cli.logspec import INPUT_FILE
from oodd_logs.cli.output import console, err_console, print_json, progress

_METHODS = ["intervals", "mean_std", "max"]


@click.command()
@click.argument("files", nargs=-1, required=True, type=INPUT_FILE)
@click.option("--model", "-m", "model", required=True, type=INPUT_FILE, help="Fitted artifact (from `oodd-logs fit`).")
@click.option("--threshold", type=click.Choice([*_METHODS, "all"]), default="all", show_default=True,
              help="Threshold method to score; all = every method (the model runs once either way).")
@click.option("--stride", default=1, show_default=True, type=click.IntRange(min=1), help="Steps between snippet starts.")
@click.option("--batch-size", default=512, show_default=True, type=click.IntRange(min=1), help="Snippets per forward pass.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--per-episode", is_flag=True, help="With --json: include one row per episode.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout instead of a table.")
def evaluate(files, model, threshold, stride, batch_size, device, per_episode, as_json):
    """Score MODEL on labelled logs FILES (recorded with ground-truth perturbation labels).

    All files are pooled. Snippets are ID (no perturbed step), OOD (whole reconstruction window
    perturbed) or mixed; see docs/metrics.md for every metric.
    """
    from oodd_logs.evaluation.evaluate import evaluate_files, report_rows

    err = err_console()
    methods = _METHODS if threshold == "all" else [threshold]

    def warn(text: str) -> None:
        err.print(f"warning: {text}", markup=False, highlight=False)

    with progress() as bar:
        task = bar.add_task("evaluating", total=len(files))
        reports = evaluate_files(
            list(files), model, methods=methods, stride=stride, batch_size=batch_size, device=device,
            warn=warn, on_file=lambda _p: bar.update(task, advance=1),
        )
    if as_json:
        print_json({
            "model": model,
            "files": list(files),
            "stride": stride,
            "methods": {m: r.to_dict(episodes=per_episode) for m, r in reports.items()},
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
