"""Validation-only analysis of the detectors: how many ID snippets M detectors at rate r flag.

A snippet is OOD if ANY of the M detectors says so, so the combined false-alarm rate of
M detectors that each flag a share r of ID errors lies between r (all masks flag the same
snippets) and ``1 - (1 - r)^M`` (independent masks): for the classic-control default r = 0.05 and
M = 10, between 5% and 40%. This script measures where the fitted models sit, on validation data
only (never the test sets): it refits each mask's interval detector on the first half of the
validation snippets at several rates and counts what they flag on the held-out second half.

    python -m benchmarks.experiments.experiments_analysis --work "$WORK" --out docs/results/false_alarms.md

``--work`` is the cache of :mod:`benchmarks.experiments.experiments` (its ``--work``).
"""

from __future__ import annotations

import argparse
import glob
import os
from collections.abc import Sequence

from benchmarks.common import emit
from benchmarks.experiments.experiments import DEFAULT_WORK

__all__ = ["main"]

RATES = (0.002, 0.005, 0.01, 0.02, 0.05)


def main(argv: Sequence[str] | None = None) -> int:
    import numpy as np

    from oodd_logs.detect.fitting import rate_sweep
    from oodd_logs.model.artifact import Artifact

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", default=DEFAULT_WORK, help="the experiments' cache of models (default %(default)s)")
    ap.add_argument("--out", default=None, help="markdown file to write (default: stdout)")
    ap.add_argument("--rates", type=float, nargs="+", default=list(RATES))
    args = ap.parse_args(argv)
    lines = [
        "# Held-out validation false alarms of M interval detectors at rate r",
        "",
        "Validation data only. Each fitted model's M validation-error columns are split in half (episode",
        "order); each mask's interval detector is refitted on the first half at rate r and applied to the",
        "second. per-det = mean share one detector flags; any = share flagged by at least one (what a scan",
        "reports as OOD); indep. = `1 - prod(1 - p_m)`, the share if the masks were independent.",
        "",
        "Command: `python -m benchmarks.experiments.experiments_analysis --work WORK --out docs/results/false_alarms.md`,",
        "`WORK` being the experiments' `--work` cache.",
        "",
        "| model | M | S val | " + " | ".join(f"r={r:g}: per-det / any / indep." for r in args.rates) + " |",
        "|---|---|---|" + "---|" * len(args.rates),
    ]
    for path in sorted(glob.glob(os.path.join(args.work, "*", "*", "model.fitted.pt"))):
        art = Artifact.load(path)
        inf = art.inference
        if inf is None or inf.val_errors is None:
            continue
        fc = inf.fit_config or {}
        errs = inf.val_errors.astype(np.float64)
        rows = rate_sweep(errs, args.rates, min_dist=fc.get("min_error_dist", 0.05),
                          min_dist_mode=fc.get("min_error_dist_mode", "relative"))
        name = os.path.relpath(os.path.dirname(path), args.work)
        lines.append(f"| {name} | {errs.shape[1]} | {errs.shape[0]} | "
                     + " | ".join(f"{r['per_detector']:.3f} / {r['combined']:.3f} / {r['independent']:.3f}" for r in rows)
                     + " |")
    emit("\n".join(lines) + "\n", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
