"""Mutation fuzzing of every command that reads a file, at a larger count than the test suite.

Builds the seed files (a small episode log, a foreign JSON log, a tiny fitted model and its
sidecar), then runs ``oodd-logs`` in-process on COUNT seeded mutants of them (see
:mod:`oodd_logs.testing.mutations` for the classes) under a per-run watchdog, and prints a
table: runs by mutation class, exit codes, tracebacks (including the CLI's last-resort handler),
hangs, inputs changed and other problems (temporary files left, incomplete sidecars, error lines
that do not name the file, raw Python warnings). Exits 1 when any run was not clean.

    python -m benchmarks.robustness.fuzz_inputs --count 1000 --seed 0 --out benchmarks/results/fuzz_inputs.md

``--smoke`` runs 37 mutants: the first that take every command in turn (evaluate's first is the 37th).
"""

from __future__ import annotations

import argparse
import collections
import sys
import tempfile
import time

from benchmarks.common import command_line, emit
from oodd_logs.testing.harness import Campaign
from oodd_logs.testing.mutations import CLASSES

#: Mutants of ``--smoke``: the fewest that run every command at least once.
SMOKE_COUNT = 37


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=1000, help="mutants (each goes through one to four commands)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first mutant; mutant k has seed + k")
    ap.add_argument("--timeout", type=float, default=20.0, help="seconds one command may run before it counts as a hang")
    ap.add_argument("--out", default=None, help="write the markdown table here too")
    ap.add_argument("--smoke", action="store_true", help=f"{SMOKE_COUNT} mutants: checks the script runs")
    args = ap.parse_args()
    if args.smoke:
        args.count = SMOKE_COUNT

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        campaign = Campaign(folder, timeout_s=args.timeout)
        setup_s = time.perf_counter() - t0
        results = campaign.run(args.count, seed=args.seed)
    wall = time.perf_counter() - t0

    rows: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for r in results:
        o = r.outcome
        c = rows[r.kind]
        c["mutants"] += 0  # counted below, once per mutant
        c["runs"] += 1
        c[f"exit {o.exit_code}"] += 1
        c["tracebacks"] += o.traceback is not None
        c["hangs"] += o.hang
        c["inputs changed"] += any("changed" in p for p in o.problems)
        c["other problems"] += any("changed" not in p for p in o.problems)
    for kind in {(r.source, r.kind, r.seed) for r in results}:
        rows[kind[1]]["mutants"] += 1
    per_cmd = collections.Counter(r.outcome.command for r in results)
    cols = ["mutants", "runs", "exit 0", "exit 1", "tracebacks", "hangs", "inputs changed", "other problems"]
    lines = [
        "# Fuzzing the inputs",
        "",
        f"Command: `{command_line('benchmarks.robustness.fuzz_inputs')}`",
        "",
        f"{args.count} mutants of three seed files (an episode log, a foreign JSON log, a scan sidecar), "
        f"{len(results)} command runs in-process ({', '.join(f'{k} {v}' for k, v in sorted(per_cmd.items()))}), "
        f"watchdog {args.timeout:g} s per run; {wall:.0f} s in all ({setup_s:.0f} s to build the seeds and a tiny model).",
        "",
        "| class | " + " | ".join(cols) + " |",
        "|---|" + "---:|" * len(cols),
    ]
    total = collections.Counter()
    for kind in CLASSES:
        c = rows.get(kind, collections.Counter())
        total.update(c)
        lines.append(f"| {kind} | " + " | ".join(str(c[k]) for k in cols) + " |")
    lines.append("| **all** | " + " | ".join(f"**{total[k]}**" for k in cols) + " |")
    bad = [r for r in results if not r.outcome.clean]
    if bad:
        lines += ["", "Runs that were not clean (first 20):", ""]
        lines += [f"- {r.describe()}" for r in bad[:20]]
    emit("\n".join(lines), args.out)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
