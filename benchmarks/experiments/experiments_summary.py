"""One table of every experiment cell that has run: thesis beside ours, from docs/results/*.json.

    python -m benchmarks.experiments.experiments_summary --out docs/results/summary.md

The per-experiment tables (written by :mod:`benchmarks.experiments.experiments`) have every metric; this one
is the overview ``docs/experiments.md`` discusses. Nothing here is typed by hand: each number is
read from the JSON the experiment runs wrote.
"""

from __future__ import annotations

import argparse
import json
import os

from benchmarks.common import REPO, emit
from benchmarks.experiments.experiments_spec import ENVS, level_label

RESULTS = os.path.join(REPO, "docs", "results")
METHODS = ("intervals", "intervals_cal", "mean_std", "max")
PEER_RULES = ("mean/quantile", "median/quantile")
TITLES = {"gridworld": "GridWorld", "mountaincar": "MountainCar", "cartpole": "CartPole"}


def _f(x: float | None, nd: int = 2) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def _cells(results_dir: str):
    """(env, cell) of every cell in the results, experiments in table order, levels ascending."""
    for env in ("gridworld", "mountaincar", "cartpole"):
        path = os.path.join(results_dir, f"{env}.json")
        if not os.path.exists(path):
            continue
        with open(path) as f:
            doc = json.load(f)
        spec = ENVS[env]
        for c in sorted(doc["cells"].values(), key=lambda c: (c["level"], spec.perturbations.index(c["perturbation"]))):
            yield env, c


def _event(ev: dict | None) -> str:
    """``FA/h · detected · median delay`` of one rule's event report."""
    if not ev:
        return "n/a"
    det = f"{ev['num_detected']}/{ev['num_perturbed_episodes']}"
    return f"{_f(ev.get('false_alarms_per_hour'), 1)} · {det} · {_f(ev.get('delay_steps_median'), 0)}"


def _nominal(ev: dict | None) -> str:
    """``FA/h (count in hours)`` of one rule's event report on the group's nominal hour."""
    if not ev or ev.get("false_alarms_per_hour") is None:
        return "n/a"
    return f"{ev['false_alarms_per_hour']:.1f} ({ev['false_alarms']} in {ev['nominal_hours']:.2f} h)"


def _nominal_peer(c: dict, peer: str, rule: str = "mean/quantile") -> dict | None:
    """A peer's thesis-rule events on the group's nominal hour, or None where it has not run."""
    return ((((c.get("nominal_hour") or {}).get(peer) or {}).get("rules") or {}).get(rule) or {}).get("events")


def _rule(c: dict, peer: str, rule: str = "mean/quantile") -> dict:
    """One snippet rule's results of a peer (``pedm``, ``onestep``) in a cell; empty if it has not run."""
    return ((c.get(peer) or {}).get("rules") or {}).get(rule, {})


def _peer_f1(c: dict, peer: str) -> str:
    """``mean / median`` snippet OOD F1 of a peer's two rules, or ``n/a``."""
    rules = (c.get(peer) or {}).get("rules", {})
    return " / ".join(_f(rules[k]["metrics"]["ood"]["f1"]) for k in PEER_RULES if k in rules) or "n/a"


def event_rows(results_dir: str) -> list[str]:
    """One row per cell: the alarms of our fitted CUSUM rule, of the thesis's rule, and of the peers',
    then the same rules' false alarms on the group's nominal hour."""
    out = []
    for env, c in _cells(results_dir):
        ev = (c.get("events") or {}).get("intervals", {})
        nh = ((((c.get("nominal_hour") or {}).get("ours") or {}).get("events")) or {}).get("intervals", {})
        f1 = c["ours"]["intervals"]["ood"]["f1"]
        out.append(f"| {TITLES[env]} | {level_label(env, c['level'])} | {c['perturbation']} | {_f(f1)} | "
                   f"{_event(ev.get('cusum'))} | {_event(ev.get('any-detector'))} | "
                   f"{_event(_rule(c, 'pedm').get('events'))} | {_event(_rule(c, 'onestep').get('events'))} | "
                   f"{_nominal(nh.get('cusum'))} | {_nominal(nh.get('any-detector'))} | "
                   f"{_nominal(_nominal_peer(c, 'pedm'))} | {_nominal(_nominal_peer(c, 'onestep'))} |")
    return out


def rows(results_dir: str) -> list[str]:
    out = []
    for env, c in _cells(results_dir):
        ours = c["ours"]
        f1 = " / ".join(_f(ours[m]["ood"]["f1"]) if m in ours else "n/a" for m in METHODS)
        thesis = c.get("thesis", {}).get("ood_f1", {}).get("text", "-")
        pedm = c.get("pedm") or {}
        ts = c["model"].get("train_summary", {})
        cal = (c["model"].get("calibration") or {}).get("rate")
        # CartPole keeps its unperturbed episodes out of the snippet metrics: their false
        # alarms are stored beside them
        fa = ours["intervals"].get("snippet_false_alarm_rate")
        if fa is None:
            fa = (c.get("false_alarms") or {}).get("intervals", {}).get("snippet_rate")
        out.append(
            f"| {TITLES[env]} | {level_label(env, c['level'])} | {c['perturbation']} | {thesis} | {f1} | "
            f"{_f(ours['intervals']['step_auroc'])} / {_f(pedm.get('native_step_auroc'))} | "
            f"{_peer_f1(c, 'pedm')} | {_f((c.get('onestep') or {}).get('native_step_auroc'))} | "
            f"{_peer_f1(c, 'onestep')} | {_f(fa)} | "
            f"{ts.get('best_epoch', '?')}/{ts.get('epochs_run', '?')} | {cal if cal is not None else 'n/a'} |"
        )
    return out


def _rule_settings(results_dir: str) -> list[str]:
    """A sentence on the CUSUM settings the cells' models were fitted with, where they are not
    ``fit``'s current ones (rules stored before the confidence bound had none)."""
    from oodd_logs.detect.config import FitConfig

    now = (FitConfig.alarm_design_score, FitConfig.alarm_confidence)
    cells = [c for _, c in _cells(results_dir)]
    stored = {(float(c["model"]["fit_config"].get("alarm_design_score", 2.0)),
               float(c["model"]["fit_config"].get("alarm_confidence", 0.0)))
              for c in cells if c.get("model", {}).get("fit_config")}
    if not stored or stored == {now}:
        return []
    dates = sorted(c.get("updated", "")[:10] for c in cells if c.get("updated"))
    was = " and ".join(f"design score {d:g}, confidence {c:g}" for d, c in sorted(stored))
    when = f"on {dates[0]}" if dates[0] == dates[-1] else f"from {dates[0]} to {dates[-1]}"
    return [f"These CUSUM columns are the rule as the cells' models were fitted when they ran ({when}: {was});",
            f"`fit` now uses design score {now[0]:g} and confidence {now[1]:g}, measured on models of the same",
            "cells in [alarm_reference.md](../../benchmarks/results/alarm_reference.md)."]


def _seed_pages(results_dir: str) -> list[str]:
    """A line naming the pages of the cells' other training seeds, where they are in the folder."""
    pages = [f"[{name}]({name})" for name in sorted(os.listdir(results_dir))
             if name.startswith("seeds_") and name.endswith(".md")]
    if not pages:
        return []
    return [f"The rows are training seed 0; the same cells over several training seeds: {', '.join(pages)}."]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=RESULTS)
    ap.add_argument("--out", help="write here (default: stdout)")
    args = ap.parse_args()
    lines = [
        "# Every experiment cell: the thesis beside ours",
        "",
        "Written by `python -m benchmarks.experiments.experiments_summary --out docs/results/summary.md` from the",
        "JSON files in this folder; the set-up and the discussion are in",
        "[docs/experiments.md](../experiments.md), every metric per cell in the per-experiment tables.",
        *_seed_pages(args.results),
        "",
        "OOD F1 of the four threshold methods: `intervals` (the thesis's low-density intervals at the",
        "preset's per-detector rate), `intervals_cal` (the same, rate calibrated on validation data so",
        "all M detectors together flag the preset's rate: `fit --false-alarm-rate`), `μ+3σ`, `max`.",
        "The peers: PEDM (a probabilistic ensemble) and one-step (least squares of the state change on a",
        "`poly` feature library, the floor ours must clear); snippet score = mean / median of the",
        "window's per-step scores, threshold = the 0.99 quantile of validation snippet scores.",
        "Per-step AUROC: ours (max score of the snippets ending at a step) / PEDM's own; one-step's",
        "own beside it. ID FA: share of the unperturbed test episodes' snippets flagged by",
        "`intervals`. Epochs: best / run. Cal. rate: the per-detector rate `intervals_cal` chose.",
        "",
        "| experiment | level | perturbation | OOD F1 thesis | OOD F1 ours: intervals / cal. / μ+3σ / max "
        "| per-step AUROC ours / PEDM | PEDM OOD F1 mean / median | one-step per-step AUROC "
        "| one-step OOD F1 mean / median | ID FA (intervals) | epochs | cal. rate |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        *rows(args.results),
        "",
        "## Alarms: false alarms per hour · perturbed episodes detected · median delay (steps)",
        "",
        "The events a person reads, over the cell's perturbed and unperturbed test episodes: false",
        "alarms per hour of nominal operation (before the onset, and whole unperturbed episodes), the",
        "perturbed episodes with an alarm at or after the onset, and the median steps from the onset",
        "to that alarm. CUSUM: the model's fitted alarm rule (`fit --alarms-per-hour`, default 1),",
        "calibrated on 200 more nominal episodes of another seed (`fit --calibrate calib.mcap`);",
        "thesis rule: every run of snippets flagged by any `intervals` detector is one alarm; PEDM and",
        "one-step: the same rule on their mean/quantile snippet verdicts. n/a: the cell ran before",
        "event metrics. Nominal hour: false alarms per hour (count in nominal hours) of the same rules on",
        "`nominal-hour.mcap`, one more unperturbed log per group (seed 7, over an hour at the log's step",
        "rate; the same for every cell of the group), long enough to tell a rate of 1 per hour from 0:",
        "the cells' own nominal time is a fraction of an hour, where one false alarm reads as several.",
        *_rule_settings(args.results),
        "",
        "| experiment | level | perturbation | OOD F1 (intervals) | ours, CUSUM | ours, thesis rule | PEDM, thesis rule "
        "| one-step, thesis rule | nominal hour: ours, CUSUM | nominal hour: ours, thesis rule "
        "| nominal hour: PEDM | nominal hour: one-step |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        *event_rows(args.results),
        "",
    ]
    text = "\n".join(lines)
    emit(text, args.out, append=False)


if __name__ == "__main__":
    main()
