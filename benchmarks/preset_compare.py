"""Compare experiment results of model variants cell by cell (e.g. 8 vs 6 gMLP blocks).

Each ``NAME=DIR`` is a results folder written by ``benchmarks/experiments.py --results DIR``
(``<env>.json`` per experiment). For every cell present in all of them, prints OOD F1 with the
thesis's method (``intervals``) and with the calibrated rate (``intervals_cal``), per-step AUROC,
the false-alarm share of snippets in unperturbed test episodes (``intervals``) and the model's best validation
loss, one column group per variant::

    python benchmarks/preset_compare.py "8 blocks=docs/results" "6 blocks=/tmp/res6" \\
        --out benchmarks/results/preset_blocks.md
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from report import emit  # noqa: E402


def _f(x: object, nd: int = 2) -> str:
    return "-" if x is None else f"{float(x):.{nd}f}"


def load(folder: str) -> dict[tuple[str, str], dict]:
    cells = {}
    for env in ("mountaincar", "cartpole", "gridworld"):
        path = os.path.join(folder, f"{env}.json")
        if os.path.exists(path):
            with open(path) as f:
                for key, cell in json.load(f)["cells"].items():
                    cells[(env, key)] = cell
    return cells


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variants", nargs="+", metavar="NAME=DIR")
    ap.add_argument("--out", help="append the table to this file")
    args = ap.parse_args()
    variants = [v.split("=", 1) for v in args.variants]
    results = {name: load(folder) for name, folder in variants}
    keys = [k for k in results[variants[0][0]] if all(k in r for r in results.values())]
    head = "| experiment | cell | " + " | ".join(
        f"{n}: F1 intervals | {n}: F1 intervals_cal | {n}: step AUROC | {n}: ID snippets flagged | {n}: best val loss"
        for n, _ in variants
    ) + " |"
    lines = [head, "|---|---|" + "---:|" * (5 * len(variants))]
    for env, key in keys:
        row = [env, key]
        for name, _ in variants:
            c = results[name][(env, key)]
            ours = c["ours"]
            row += [
                _f(ours["intervals"]["ood"]["f1"]),
                _f(ours.get("intervals_cal", {}).get("ood", {}).get("f1")),
                _f(ours["intervals"]["step_auroc"]),
                _f((c.get("false_alarms") or {}).get("intervals", {}).get("snippet_rate",
                   ours["intervals"].get("snippet_false_alarm_rate")), 3),
                _f(c["model"]["train_summary"]["best_val_loss"], 4),
            ]
        lines.append("| " + " | ".join(row) + " |")
    cmd = "python benchmarks/preset_compare.py " + " ".join(f'"{a}"' for a in args.variants)
    text = "\n".join(lines + ["", f"Command: `{cmd}`", ""])
    emit(text, args.out)


if __name__ == "__main__":
    main()
