"""Tables and figures of the experiments, from ``docs/results/<env>.json``.

``docs/results/<env>.json`` holds one entry per cell (written by :mod:`benchmarks.experiments.experiments`);
this module turns it into ``docs/results/<env>.md`` (thesis beside ours, every metric per threshold
method, the peers PEDM and one-step beside both, error diagnostics) and ``docs/results/<env>.png`` (the thesis's figure
style: a metric against the perturbation multiplier, a line per noise level).
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Sequence
from typing import Any

from benchmarks.experiments.experiments_spec import ENVS

__all__ = ["load_results", "save_results", "write_reports", "render_markdown", "plot_env", "get_path", "cell_sort_key"]

METHODS = ("intervals", "intervals_cal", "mean_std", "max")
METHOD_LABEL = {"intervals": "intervals", "intervals_cal": "intervals, val-cal.", "mean_std": "μ+3σ", "max": "max"}
_TITLES = {"gridworld": "GridWorld 10×10", "mountaincar": "MountainCar-v0", "cartpole": "CartPole-v1"}


def _path(results_dir: str, env: str, ext: str) -> str:
    return os.path.join(results_dir, f"{env}.{ext}")


def load_results(results_dir: str, env: str) -> dict[str, Any]:
    """The stored results of one experiment, or an empty document."""
    p = _path(results_dir, env, "json")
    if os.path.exists(p):
        with open(p) as f:
            return json.load(f)
    return {"env": env, "cells": {}}


def _atomic_write(path: str, text: str | bytes) -> None:
    tmp = path + ".tmp"
    with open(tmp, "wb" if isinstance(text, bytes) else "w") as f:
        f.write(text)
    os.replace(tmp, path)


def save_results(results_dir: str, env: str, doc: dict[str, Any]) -> None:
    _atomic_write(_path(results_dir, env, "json"), json.dumps(doc, indent=1, sort_keys=False, default=str) + "\n")


# --------------------------------------------------------------------------- formatting
def _f(x: Any, nd: int = 3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if isinstance(x, int):
        return str(x)
    return f"{x:.{nd}f}"


def get_path(d: dict, path: str) -> Any:
    """``d[a][b]...`` for the dotted ``path`` ``a.b...``, None where a level is missing."""
    for k in path.split("."):
        if d is None:
            return None
        d = d.get(k)
    return d


def cell_sort_key(cell: dict) -> tuple:
    """Cells in table order: level, then the perturbed parameter and its multiplier."""
    param, _, mult = cell["perturbation"].partition("=")
    return (cell["level"], param, float(mult))


def _cells(doc: dict) -> list[dict]:
    return sorted(doc["cells"].values(), key=cell_sort_key)


def _pedm_rule(cell: dict, rule: str) -> dict | None:
    return get_path(cell, f"pedm.rules.{rule}")


def _peer_rule(cell: dict, peer: str, rule: str) -> dict | None:
    """One snippet rule's results of a peer (``pedm``, ``onestep``), or None where it has not run."""
    return get_path(cell, f"{peer}.rules.{rule}")


#: the peers' snippet rules and the peers, as the tables name them
PEER_RULES = ("mean/quantile", "median/quantile")
PEERS = (("pedm", "PEDM"), ("onestep", "one-step"))


# --------------------------------------------------------------------------- markdown
def render_markdown(env: str, doc: dict) -> str:
    spec = ENVS[env]
    cells = _cells(doc)
    lines = [f"# {_TITLES[env]}: the thesis's experiment at CPU scale", ""]
    lines += [
        "Written by `python -m benchmarks.experiments.experiments` from `" + env + ".json` (same folder); do not edit by hand.",
        "Snippet metrics as defined in [docs/metrics.md](../metrics.md); the set-up, every reduction from the",
        "thesis's scale and the discussion are in [docs/experiments.md](../experiments.md).",
        "",
        f"Test set per cell: {spec.n_test_ood} perturbed episodes (onset uniform in steps "
        f"{spec.onset[0]}-{spec.onset[1]}) and {spec.n_test_id} unperturbed ones"
        + (", pooled in the snippet metrics as in the thesis." if spec.pool_id_in_snippet_metrics else
           "; the snippet metrics use the perturbed episodes only (the thesis's test set), the unperturbed "
           "ones give the false-alarm rates."),
        f"Snippet stride {spec.scan_stride}. Machine: {doc.get('machine', '?')}.",
        "",
        "Commands that produced these results:",
        "",
        "```",
        *doc.get("commands", []),
        "```",
        "",
    ]
    if not cells:
        return "\n".join(lines + ["No cells run yet.", ""])

    # --- headline
    lines += [
        "## Thesis beside ours",
        "",
        "Ours: `intervals / intervals val-cal. / μ+3σ / max`: the thesis's low-density intervals at the preset's",
        "rate, the same with the rate calibrated on validation data so that the M detectors TOGETHER flag",
        "that share (docs/experiments.md), then the two baselines the thesis argues against. The peers:",
        "PEDM (a probabilistic ensemble) and one-step (least squares of the state change on a `poly` feature",
        "library, the floor ours must clear); snippet score = mean / median of the window's step scores,",
        "threshold = 0.99 quantile of validation snippet scores. Thesis values are those its text states (its",
        "figures are missing from our copy); `-` where it gives none.",
        "",
        "| " + spec.level_name + " | perturbation | OOD F1 thesis | OOD F1 ours | ID precision thesis | ID precision ours "
        "| ID recall thesis | ID recall ours | PEDM OOD F1 | per-step AUROC ours / PEDM native "
        "| one-step OOD F1 | one-step per-step AUROC native |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        th = c.get("thesis", {})
        ours = c.get("ours", {})

        def three(metric: str, ours: dict = ours) -> str:
            return " / ".join(_f(get_path(ours.get(m, {}), metric), 2) for m in METHODS)

        def peer_f1(peer: str, c: dict = c) -> str:
            if not c.get(peer):
                return "not run"
            return " / ".join(_f(get_path(_peer_rule(c, peer, r) or {}, "metrics.ood.f1"), 2) for r in PEER_RULES)

        auc = f"{_f(get_path(ours.get('intervals', {}), 'step_auroc'), 2)} / {_f(get_path(c, 'pedm.native_step_auroc'), 2)}"
        lines.append(
            f"| {c['level']:g} | {c['perturbation']} | {th.get('ood_f1', {}).get('text', '-')} | {three('ood.f1')} "
            f"| {th.get('id_precision', {}).get('text', '-')} | {three('id.precision')} "
            f"| {th.get('id_recall', {}).get('text', '-')} | {three('id.recall')} | {peer_f1('pedm')} | {auc} "
            f"| {peer_f1('onestep')} | {_f(get_path(c, 'onestep.native_step_auroc'), 2)} |"
        )
    lines.append("")

    # --- detail
    lines += [
        "## Every metric, per threshold method",
        "",
        "val FA: share of validation snippets the fitted detectors flag (combined over the M detectors).",
        "FA ep / FA snip: false alarms on the unperturbed test episodes (share of episodes with any flag /",
        "share of their snippets flagged). Delays in steps from the onset to the end of the first flagged snippet.",
        "",
        "| " + spec.level_name + " | perturbation | method | OOD P | OOD R | OOD F1 | ID P | ID R | mixed fl. | snip AUROC "
        "| step AUROC | detected | delay med | delay p90 | pre-onset | FA ep | FA snip | val FA |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        vfa = get_path(c, "model.val_flag_share") or {}
        rows = [(METHOD_LABEL[m], c["ours"][m], c["false_alarms"][m], vfa.get(m)) for m in METHODS if m in c.get("ours", {})]
        for peer, label in PEERS:
            for rule in PEER_RULES:
                r = _peer_rule(c, peer, rule)
                if r:
                    rows.append((f"{label} {rule.split('/')[0]}", r["metrics"], r["false_alarms"], None))
        for name, r, fa, v in rows:
            lines.append(
                f"| {c['level']:g} | {c['perturbation']} | {name} | {_f(r['ood']['precision'])} | {_f(r['ood']['recall'])} "
                f"| {_f(r['ood']['f1'])} | {_f(r['id']['precision'])} | {_f(r['id']['recall'])} "
                f"| {_f(r['mixed_flagged_share'])} | {_f(r['snippet_auroc'])} | {_f(r['step_auroc'])} "
                f"| {r['num_detected']}/{r['num_perturbed_episodes']} | {_f(r['delay_median'], 1)} | {_f(r['delay_p90'], 1)} "
                f"| {_f(r['pre_onset_alarm_share'], 2)} | {_f(fa['episode_rate'], 2)} | {_f(fa['snippet_rate'])} | {_f(v)} |"
            )
    lines.append("")

    # --- diagnostics
    lines += [
        "## Error diagnostics (intervals scan, per inference mask)",
        "",
        "Medians over the M masks of: the validation error, the error of the test's ID and OOD snippets,",
        "the raw error's AUROC (OOD vs ID; below 0.5 = the perturbation made snippets *easier* to",
        "reconstruct), the share of OOD snippets below every validation error (only a low-side interval",
        "catches those) and of ID snippets above every validation error (certain false alarms).",
        "",
        "| " + spec.level_name + " | perturbation | val err | ID err | OOD err | error AUROC (min-max over masks) "
        "| OOD < val min | ID > val max | snippets ID / OOD / mixed |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        pm = get_path(c, "diagnostics.per_mask") or []
        if not pm:
            continue

        def med(k: str, pm: list = pm) -> float | None:
            v = [row[k] for row in pm if row.get(k) is not None]
            return float(sorted(v)[len(v) // 2]) if v else None

        aucs = [row["error_auroc"] for row in pm if row.get("error_auroc") is not None]
        r = c["ours"]["intervals"]
        lines.append(
            f"| {c['level']:g} | {c['perturbation']} | {_f(med('val_median'), 4)} | {_f(med('id_median'), 4)} "
            f"| {_f(med('ood_median'), 4)} | {_f(med('error_auroc'), 2)} ({_f(min(aucs) if aucs else None, 2)}-"
            f"{_f(max(aucs) if aucs else None, 2)}) | {_f(med('ood_below_val_min'), 3)} | {_f(med('id_above_val_max'), 3)} "
            f"| {r['num_id']} / {r['num_ood']} / {r['num_mixed']} |"
        )
    lines.append("")

    # --- models
    lines += ["## Models", "", "| " + spec.level_name + " | preset | blocks | d_model | epochs (best) | stride | train s "
              "| masks (visible steps) | detection_err_rate | PEDM fit s (epochs) | one-step fit s (features) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    seen = set()
    for c in cells:
        if c["level"] in seen:
            continue
        seen.add(c["level"])
        m = c.get("model", {})
        tc = m.get("train_config", {})
        ts = m.get("train_summary", {})
        fc = m.get("fit_config") or {}
        masks = m.get("masks") or []
        vis = ",".join(str(s.count(".")) for s in masks) if masks and isinstance(masks[0], str) else "?"
        pedm = c.get("pedm") or {}
        one = c.get("onestep") or {}
        lines.append(
            f"| {c['level']:g} | {m.get('preset', '?')} | {tc.get('n_blocks', '?')} | {tc.get('d_model', '?')} "
            f"| {ts.get('epochs_run', tc.get('epochs', '?'))} ({ts.get('best_epoch', '?')}) | {tc.get('stride', '?')} "
            f"| {_f(ts.get('seconds'), 0)} | {len(masks)} ({vis}) | {fc.get('detection_err_rate', '?')} "
            f"| {_f(pedm.get('fit_seconds'), 0) if pedm else 'n/a'} ({pedm.get('epochs_run', '-')}) "
            f"| {_f(one.get('fit_seconds'), 1) if one else 'n/a'} ({one.get('num_features', '-')}) |"
        )
    lines.append("")
    return "\n".join(lines)


# --------------------------------------------------------------------------- figures
def plot_env(env: str, doc: dict, out: str) -> bool:
    """The thesis-style figure of one experiment; False if there is nothing to plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = _cells(doc)
    if not cells:
        return False
    spec = ENVS[env]
    if spec.level_name == "stochasticity":
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
        levels = sorted({c["level"] for c in cells})
        for ax, (metric, title, thesis_key) in zip(
            axes, [("id.recall", "recall of ID snippets", "id_recall"), ("ood.f1", "F1 of OOD snippets", "ood_f1")],
            strict=True,
        ):
            for m, style in zip(METHODS, ("-o", "-*", "--s", ":^"), strict=True):
                ys = [get_path(next(c for c in cells if c["level"] == lv)["ours"].get(m, {}), metric) for lv in levels]
                if all(y is None for y in ys):
                    continue
                ax.plot(levels, [math.nan if y is None else y for y in ys], style, label=f"ours ({METHOD_LABEL[m]})")
            ys = [get_path(_pedm_rule(next(c for c in cells if c["level"] == lv), "mean/quantile") or {}, "metrics." + metric)
                  for lv in levels]
            if any(y is not None for y in ys):
                ax.plot(levels, [math.nan if y is None else y for y in ys], "-.d", color="grey", label="PEDM (mean)")
            th = [get_path(next(c for c in cells if c["level"] == lv), f"thesis.{thesis_key}.value") for lv in levels]
            ax.plot(levels, [math.nan if y is None else y for y in th], "kx", ms=9, mew=2, label="thesis")
            ax.set_title(title)
            ax.set_xlabel("stochasticity p")
            ax.set_xticks(levels)
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("score")
        axes[1].legend(fontsize=8, loc="lower left")
        fig.suptitle(f"{_TITLES[env]}, rotation 90° (CPU scale)")
    else:
        params = sorted({c["perturbation"].partition("=")[0] for c in cells})
        metrics = [("id.precision", "precision of ID snippets", "id_precision"), ("ood.f1", "F1 of OOD snippets", "ood_f1")]
        fig, axes = plt.subplots(len(metrics), len(params), figsize=(4.6 * len(params), 3.4 * len(metrics)),
                                 squeeze=False, sharey=True)
        levels = sorted({c["level"] for c in cells})
        colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        for j, param in enumerate(params):
            for i, (metric, title, thesis_key) in enumerate(metrics):
                ax = axes[i][j]
                for k, lv in enumerate(levels):
                    sel = sorted((c for c in cells if c["level"] == lv and c["perturbation"].startswith(param + "=")),
                                 key=cell_sort_key)
                    if not sel:
                        continue
                    xs = [float(c["perturbation"].partition("=")[2]) for c in sel]
                    col = colours[k % len(colours)]
                    ys = [get_path(c["ours"]["intervals"], metric) for c in sel]
                    ax.plot(xs, [math.nan if y is None else y for y in ys], "-o", color=col, label=f"σ={lv:g} ours")
                    ys = [get_path(c["ours"].get("intervals_cal", {}), metric) for c in sel]
                    if any(y is not None for y in ys):
                        ax.plot(xs, [math.nan if y is None else y for y in ys], "--*", color=col, alpha=0.8,
                                label=f"σ={lv:g} ours, val-cal.")
                    ys = [get_path(_pedm_rule(c, "median/quantile") or {}, "metrics." + metric) for c in sel]
                    if any(y is not None for y in ys):
                        ax.plot(xs, [math.nan if y is None else y for y in ys], ":", marker="d", color=col, alpha=0.6,
                                label=f"σ={lv:g} PEDM")
                    th = [get_path(c, f"thesis.{thesis_key}.value") for c in sel]
                    if any(t is not None for t in th):
                        ax.plot(xs, [math.nan if t is None else t for t in th], "x", color=col, ms=10, mew=2,
                                label=f"σ={lv:g} thesis")
                ax.set_xscale("log")
                ax.set_xlabel(f"{param} multiplier")
                ax.set_title(f"{param}: {title}", fontsize=10)
                ax.set_ylim(-0.02, 1.02)
                ax.grid(alpha=0.3, which="both")
                mults = sorted({float(c["perturbation"].partition("=")[2]) for c in cells
                                if c["perturbation"].startswith(param + "=")})
                ax.set_xticks(mults)
                ax.set_xticklabels([f"{x:g}" for x in mults])
                ax.minorticks_off()
        handles: dict[str, Any] = {}
        for ax in axes.ravel():  # one legend for every line of every panel
            for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
                handles.setdefault(lab, h)
        axes[0][-1].legend(handles.values(), handles.keys(), fontsize=7, loc="lower right")
        fig.suptitle(f"{_TITLES[env]} (CPU scale)\nours = intervals detector (dashed: rate calibrated on validation); "
                     "x = the thesis's value where its text gives one", fontsize=10)
    fig.tight_layout()
    tmp = out + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, out)
    return True


def write_reports(results_dir: str, envs: Sequence[str]) -> list[str]:
    """Rewrite the markdown table and figure of each experiment that has results; returns the paths."""
    written = []
    for env in envs:
        doc = load_results(results_dir, env)
        if not doc["cells"]:
            continue
        md = render_markdown(env, doc)
        png = _path(results_dir, env, "png")
        if plot_env(env, doc, png):
            md += f"\n![{env}]({os.path.basename(png)})\n"
            written.append(png)
        _atomic_write(_path(results_dir, env, "md"), re.sub(r"\n{3,}", "\n\n", md))
        written.append(_path(results_dir, env, "md"))
    return written


if __name__ == "__main__":  # pragma: no cover
    import sys

    print("\n".join(write_reports(sys.argv[1] if len(sys.argv) > 1 else "docs/results", sorted(ENVS))))
