"""Flag share by snippet start position on nominal logs: are episode starts over-flagged?

For each model, every nominal log is scanned at stride 1 and each snippet is put in a bin by its
first step. Per bin the table gives the snippets, the share the thesis's any-detector verdict
flags, the median combined score, the median masked error of the first detector relative to its
median over all snippets, and the alarms of the model's default rule whose ``detected_at`` falls
in the bin. A model that reads episode starts as well as the rest of an episode has the same
flag share and relative error in every bin.

    python -m benchmarks.experiments.episode_starts --model samples/cartpole.oodd.pt \\
        --logs samples/cartpole-test-nominal.mcap --out benchmarks/results/episode_starts.md
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.common import command_line, emit, labelled, load_avg, machine, smoke_artifacts, smoke_folder

#: first-step bins (inclusive lower, exclusive upper); the last bin is open-ended
DEFAULT_EDGES = (0, 10, 20, 30, 60, 120)


def _bin_labels(edges: Sequence[int]) -> list[str]:
    labels = [f"{a}-{b - 1}" for a, b in zip(edges[:-1], edges[1:], strict=True)]
    return [*labels, f"{edges[-1]}+"]


def start_profile(scans: Sequence[Any], edges: Sequence[int]) -> list[dict[str, Any]]:
    """Per start bin of ``scans`` (:class:`~oodd_logs.scan.results.FileScan` with arrays): snippets,
    flag share, median score, median relative error of detector 0, alarms detected in the bin."""
    starts, flagged, score, err, alarms = [], [], [], [], []
    for scan in scans:
        for ep in scan.episodes:
            starts.append(np.asarray(ep.snippet_start, dtype=np.int64))
            flagged.append(np.asarray(ep.flagged, dtype=bool))
            score.append(np.asarray(ep.score, dtype=np.float64))
            err.append(np.asarray(ep.errors, dtype=np.float64)[:, 0])
            alarms += [int(sp.detected_at) for sp in ep.spans]
    s, f, sc, e = (np.concatenate(x) if x else np.zeros(0) for x in (starts, flagged, score, err))
    ref = float(np.median(e)) if len(e) else float("nan")
    bins = np.searchsorted(np.asarray(edges), s, side="right") - 1
    alarm_bins = np.searchsorted(np.asarray(edges), np.asarray(alarms, dtype=np.int64), side="right") - 1
    rows = []
    for k, label in enumerate(_bin_labels(edges)):
        sel = bins == k
        n = int(sel.sum())
        rows.append({
            "bin": label,
            "snippets": n,
            "flagged": float(f[sel].mean()) if n else float("nan"),
            "median_score": float(np.median(sc[sel])) if n else float("nan"),
            "relative_error": float(np.median(e[sel]) / ref) if n and ref > 0 else float("nan"),
            "alarms": int((alarm_bins == k).sum()),
        })
    return rows


def _markdown(results: list[tuple[str, list[dict[str, Any]]]], logs: Sequence[str], seconds: float) -> str:
    lines = [
        "# Episode starts: flag share by snippet start position on nominal logs",
        "",
        "Each snippet of the nominal logs is binned by its first step (stride 1). **flagged**: share of",
        "the bin's snippets the any-detector verdict flags; **rel. error**: median masked error of",
        "detector 0 in the bin over its median on all snippets; **alarms**: alarms of the model's",
        "default rule detected in the bin. Even bins mean the start of an episode reads like the rest.",
        "",
        "Logs: " + ", ".join(f"`{p}`" for p in logs),
        "",
    ]
    for model, rows in results:
        lines += [f"## {model}", "", "| first step | snippets | flagged | median score | rel. error | alarms |",
                  "|---|---:|---:|---:|---:|---:|"]
        for r in rows:
            lines.append(f"| {r['bin']} | {r['snippets']:,} | {100 * r['flagged']:.1f}% | {r['median_score']:.3f} | "
                         f"{r['relative_error']:.2f} | {r['alarms']} |")
        lines.append("")
    lines += [f"Machine: {machine()}; {seconds:.0f} s; {load_avg()}.",
              f"Command: `{command_line('benchmarks.experiments.episode_starts')}`"]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.experiments.episode_starts", description=__doc__.split("\n")[0])
    p.add_argument("--model", nargs="+", help="fitted artifact(s), each PATH or LABEL=PATH")
    p.add_argument("--logs", nargs="+", help="nominal logs")
    p.add_argument("--edges", type=int, nargs="+", default=list(DEFAULT_EDGES), help="bin lower edges (first steps)")
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--out", help="write the markdown table here")
    p.add_argument("--smoke", action="store_true", help="tiny synthetic model and log (for the tests)")
    args = p.parse_args(argv)
    from oodd_logs.errors import OoddError
    from oodd_logs.evaluation.evaluate import scan_for_evaluation

    t0 = time.perf_counter()
    if args.smoke:
        model, log = smoke_artifacts(smoke_folder(args.out))
        args.model, args.logs, args.edges = [model], [log], [0, 5, 10, 20]
    if not args.model or not args.logs:
        p.error("--model and --logs are required (or --smoke)")
    results = []
    try:
        for item in args.model:
            label, model = labelled(item)
            from oodd_logs.detect.inference import fitted_state
            from oodd_logs.model.artifact import Artifact

            art = Artifact.load(model)
            method = fitted_state(art).resolve_method(None)
            scans = scan_for_evaluation(args.logs, art, methods=[method], stride=args.stride)[method]
            results.append((f"{label}: `{model}`" if label else f"`{model}`", start_profile(scans, sorted(set(args.edges)))))
    except OoddError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    emit(_markdown(results, args.logs, time.perf_counter() - t0), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
