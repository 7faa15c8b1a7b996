"""``oodd-logs info``: what a log holds."""

from __future__ import annotations

import json

import click

from oodd_logs.cli.logspec import INPUT_FILE, logspec_options
from oodd_logs.cli.output import console, each_file, print_json, print_lines


@click.command()
@click.argument("files", nargs=-1, required=True, type=INPUT_FILE)
@logspec_options
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout instead of tables.")
def info(files: tuple[str, ...], as_json: bool, log_spec: dict | None = None) -> None:
    """Describe episode logs: environment, spaces, episodes, steps, times, labels, damage.

    Logs another tool recorded are described as the log spec reads them (--state ... or --spec FILE).
    """
    from oodd_logs.io.loginfo import describe_log

    results, failed = each_file(files, lambda f: describe_log(f, log_spec))
    if as_json:
        print_json({"files": results, "failed": failed})
    else:
        for r in results:
            _table(r)
            print_lines("warning", r["warnings"])
    if failed:
        raise SystemExit(1)


def _table(r: dict) -> None:
    from rich.table import Table

    t = Table(title=r["file"], show_header=False, title_justify="left")
    t.add_column("field", style="bold")
    t.add_column("value")
    sp = r["steps_per_episode"]
    t.add_row("environment", r["env_id"])
    t.add_row("observation space", _space(r["observation_space"]))
    if r.get("fields"):
        t.add_row("state fields", ", ".join(r["fields"]["state"]))
        t.add_row("action fields", ", ".join(r["fields"]["action"]) or "none")
    elif r.get("names"):
        t.add_row("observation names", ", ".join(r["names"]["observation"]))
        t.add_row("action names", ", ".join(r["names"]["action"]) or "none")
    t.add_row("action space", _space(r["action_space"]) if r["action_space"] else "none")
    t.add_row("time step", f"{r['dt_ns'] / 1e6:g} ms")
    t.add_row("episodes", f"{r['episodes']}" + (f" ({r['segments']} runs)" if r["segments"] != r["episodes"] else ""))
    t.add_row("steps", f"{r['steps']} (per episode min {sp['min']} / median {sp['median']:g} / max {sp['max']})")
    t.add_row("duration", f"{r['duration_s']:.2f} s")
    pert = f"{r['perturbed_episodes']} of {r['episodes']} episodes"
    if r["onset_range"]:
        pert += f", onset steps {r['onset_range'][0]}-{r['onset_range'][1]}"
    t.add_row("perturbed", pert)
    rec = r["recorder"]
    settings = {k: rec[k] for k in ("scenario", "noise_std", "stochasticity", "perturbation", "seed") if rec.get(k)}
    if settings:
        t.add_row("recorder", json.dumps(settings))
    t.add_row("damaged", r["damage"] or "no")
    console().print(t)


def _space(d: dict) -> str:
    if d["type"] == "box":
        return f"Box{tuple(d['shape'])} {d['dtype']}"
    if d["type"] == "discrete":
        return f"Discrete({d['n']})"
    return f"MultiDiscrete({d['nvec']})"
