"""Every experiment cell over several training seeds: per-seed values and mean ± std.

    python -m benchmarks.experiments.experiments_seeds --env cartpole \\
        "seed 0=docs/results" "seed 1=$WORK/res-cp-s1" "seed 2=$WORK/res-cp-s2" --out benchmarks/results/seeds_cartpole.md

Each ``NAME=DIR`` is a results folder the experiment harness wrote for one training seed
(``--train-override seed=K --results DIR``) on the same seeded logs, or for one variant of the
recipe (``--what`` names what differs). Only cells present in every
folder are shown. Metrics: OOD F1 of ``intervals`` and ``intervals_cal``, per-step AUROC, and the
fitted CUSUM rule's events (share of perturbed test episodes detected, median delay in steps,
false alarms in the group's nominal hour). The std is the population std over the seeds.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics

from benchmarks.common import command_line, emit, labelled
from benchmarks.experiments.experiments_report import cell_sort_key, get_path, load_results
from benchmarks.experiments.experiments_spec import ENVS


def _num(cell: dict, path: str) -> float | None:
    v = get_path(cell, path)
    return None if v is None else float(v)


#: (column title, digits, dotted path of one cell's value)
METRICS = (
    ("OOD F1 intervals", 3, "ours.intervals.ood.f1"),
    ("OOD F1 intervals_cal", 3, "ours.intervals_cal.ood.f1"),
    ("per-step AUROC", 3, "ours.intervals.step_auroc"),
    ("CUSUM detected", 2, "events.intervals.cusum.detected_share"),
    ("CUSUM median delay (steps)", 0, "events.intervals.cusum.delay_steps_median"),
    ("nominal hour: CUSUM false alarms / h", 2, "nominal_hour.ours.events.intervals.cusum.false_alarms_per_hour"),
)


def load_cells(results_dir: str, env: str) -> dict[str, dict]:
    """Cell key -> cell of the experiment's results in ``results_dir``; SystemExit naming the file
    if it holds none."""
    try:
        cells = load_results(results_dir, env)["cells"]
    except (OSError, ValueError, KeyError) as exc:
        cells, why = {}, f" ({exc})"
    else:
        why = ""
    if not cells:
        raise SystemExit(f"{os.path.join(results_dir, env + '.json')}: not an experiment results file{why}")
    return cells


def spread(values: list[float | None]) -> tuple[float, float] | None:
    """Mean and population std of the values, or None if any seed lacks it."""
    if not values or any(v is None or math.isnan(v) for v in values):
        return None
    return statistics.fmean(values), statistics.pstdev(values)


def _fmt(v: float | None, nd: int) -> str:
    return "n/a" if v is None or math.isnan(v) else f"{v:.{nd}f}"


def seed_table(runs: list[tuple[str, dict[str, dict]]]) -> tuple[str, dict[str, float]]:
    """Markdown table of every shared cell, and each metric's largest std over the cells."""
    names = [n for n, _ in runs]
    first = runs[0][1]
    keys = sorted((k for k in first if all(k in cells for _, cells in runs)), key=lambda k: cell_sort_key(first[k]))
    head = ["cell"]
    for title, _, _ in METRICS:
        head += [f"{title}: {' / '.join(names)}", f"{title}: mean ± std"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    worst: dict[str, float] = {}
    for k in keys:
        row = [k]
        for title, nd, path in METRICS:
            vals = [_num(cells[k], path) for _, cells in runs]
            row.append(" / ".join(_fmt(v, nd) for v in vals))
            s = spread(vals)
            row.append("n/a" if s is None else f"{s[0]:.{nd}f} ± {s[1]:.{nd or 1}f}")
            if s is not None:
                worst[title] = max(worst.get(title, 0.0), s[1])
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines), worst


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", required=True, choices=sorted(ENVS))
    p.add_argument("runs", nargs="+", metavar="NAME=DIR", help="one results folder per training seed")
    p.add_argument("--out", help="write the table here (markdown)")
    p.add_argument("--what", default="training seeds",
                   help="what tells the folders apart, for the heading (default: %(default)s)")
    args = p.parse_args(argv)
    if len(args.runs) < 2:
        p.error("give at least two results folders")
    runs = []
    for item in args.runs:
        name, folder = labelled(item)
        runs.append((name or folder, load_cells(folder, args.env)))
    table, worst = seed_table(runs)
    largest = "; ".join(f"{t} {v:.3f}" for t, v in worst.items())
    text = "\n".join([
        f"# {args.env}: every cell over {len(runs)} {args.what}", "",
        f"Same seeded logs, same fit; only the {args.what} differ. std: population std over the {len(runs)} runs.", "",
        table, "",
        f"Largest std over the cells: {largest}.", "",
        f"Command: `{command_line('benchmarks.experiments.experiments_seeds')}`", "",
    ])
    emit(text, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
