"""Ensembles over training seeds: do several models of one recipe detect better than one?

Each fitted model scans the same labelled test logs; a snippet's ensemble score is the geometric
mean of the models' combined scores (each is ``error / threshold`` of its own fitted detectors,
so 1 is every model's own threshold), and the ensemble flags a snippet where that mean passes 1.
The table gives each model's and the ensemble's snippet-end AUROC and OOD F1, from the same
scans.

Commands::

    python -m benchmarks.experiments.ensembles --models A.pt B.pt C.pt --test perturbed.mcap nominal.mcap \\
        --label "masspole=2" --out table.md
    python -m benchmarks.experiments.ensembles --smoke --out table.md    # a toy set, end to end
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.common import command_line, emit, machine

__all__ = ["ensemble_scores", "main"]


def ensemble_scores(scores: Sequence[np.ndarray]) -> np.ndarray:
    """The geometric mean of several models' combined scores of the same snippets: ``(S,)``."""
    logs = [np.log(np.maximum(np.asarray(s, dtype=np.float64), 1e-12)) for s in scores]
    return np.exp(np.mean(logs, axis=0))


def _scans(models: Sequence[str], tests: Sequence[str], stride: int) -> list[list[Any]]:
    """Per model, the episodes of every test log as ``intervals`` judged them."""
    from oodd_logs.evaluation.evaluate import scan_for_evaluation

    out = []
    for path in models:
        files = scan_for_evaluation(tests, path, methods=["intervals"], stride=stride, device="cpu")["intervals"]
        out.append([es for f in files for es in f.episodes])
    return out


def _report(episodes: Sequence[Any], scores: Sequence[np.ndarray], snippet_len: int, context_len: int) -> dict[str, float]:
    from oodd_logs.evaluation.metrics import evaluate_arrays

    rep = evaluate_arrays(
        [e.snippet_start for e in episodes], [s > 1.0 for s in scores], list(scores),
        [e.observation_perturbed for e in episodes], snippet_len=snippet_len, context_len=context_len,
        first_step=[e.first_step for e in episodes],
    )
    return {"auroc": rep.step_auroc, "f1": rep.ood.f1}


def evaluate(models: Sequence[str], tests: Sequence[str], stride: int) -> dict[str, dict[str, float]]:
    """Snippet-end AUROC and OOD F1 of each model and of their ensemble."""
    from oodd_logs.model.artifact import Artifact

    art = Artifact.load(models[0])
    D, C = int(art.snippet_len), int(art.context_len)
    scans = _scans(models, tests, stride)
    n = {len(s) for s in scans}
    if len(n) != 1:
        raise SystemExit("the models scanned different episodes; give models of one recipe")
    rows = {}
    for path, eps in zip(models, scans, strict=True):
        rows[os.path.basename(path)] = _report(eps, [e.score for e in eps], D, C)
    combined = [ensemble_scores([scans[m][i].score for m in range(len(models))]) for i in range(len(scans[0]))]
    rows[f"ensemble of {len(models)}"] = _report(scans[0], combined, D, C)
    return rows


def _markdown(label: str, rows: dict[str, dict[str, float]], args: argparse.Namespace) -> str:
    lines = [
        "# Ensembles over training seeds",
        "",
        f"Test set: {', '.join(os.path.basename(t) for t in args.test)} ({label}), `intervals` method, scan stride "
        f"{args.stride}; ensemble score = geometric mean of the models' combined scores, flagged above 1.",
        "",
        "| model | snippet-end AUROC | OOD F1 |",
        "|---|---:|---:|",
        *(f"| {k} | {v['auroc']:.3f} | {v['f1']:.3f} |" for k, v in rows.items()),
        "",
        f"Machine: {machine()}.",
        f"Command: `{command_line('benchmarks.experiments.ensembles')}`",
        "",
    ]
    return "\n".join(lines)


def _smoke(folder: str) -> tuple[list[str], list[str]]:
    """Two tiny models of one recipe (seeds 0, 1) and a small labelled CartPole test set."""
    from oodd_logs.detect.fitting import FitConfig, fit_inference
    from oodd_logs.io.reader import read_log
    from oodd_logs.recorders.scenarios import record_scenario
    from oodd_logs.train.loop import train_model
    from oodd_logs.train.presets import get_preset

    logs = {}
    for name, seed, eps, pert in (("train", 0, 4, None), ("val", 1, 2, None), ("ood", 2, 2, "masspole=5"), ("id", 3, 2, None)):
        path = os.path.join(folder, f"{name}.mcap")
        record_scenario("cartpole", path, episodes=eps, seed=seed, noise=0.001, perturb=pert,
                        onset=(150, 250) if pert else None, max_steps=260)
        logs[name] = path
    train, val = read_log(logs["train"]), read_log(logs["val"])
    models = []
    for seed in (0, 1):
        art = train_model(train.episodes, val.episodes, train.header,
                          get_preset("tiny").train_config(num_threads=1, epochs=1, seed=seed))
        fit_inference(art, val.episodes, FitConfig.from_preset("tiny", num_threads=1, device="cpu"))
        models.append(art.save(os.path.join(folder, f"seed{seed}.pt")))
    return models, [logs["ood"], logs["id"]]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", help="fitted artifacts of one recipe, other training seeds")
    p.add_argument("--test", nargs="+", help="labelled test logs (perturbed and nominal)")
    p.add_argument("--label", default="", help="what the test set is, for the table")
    p.add_argument("--stride", type=int, default=8, help="snippet stride of the scans")
    p.add_argument("--out", help="write the markdown table here")
    p.add_argument("--smoke", action="store_true", help="two tiny models on a toy CartPole set")
    args = p.parse_args(argv)
    if args.smoke:
        folder = tempfile.mkdtemp(prefix="oodd-ensembles-")
        args.models, args.test, args.label = *_smoke(folder), "toy masspole=5"
        args.stride = 4
    if not args.models or not args.test:
        p.error("give --models and --test, or --smoke")
    from oodd_logs.errors import OoddError

    try:
        rows = evaluate(args.models, args.test, args.stride)
    except OoddError as exc:  # a clear line, never a traceback, for a bad model or log
        print(f"error: {exc}", file=sys.stderr)
        return 1
    emit(_markdown(args.label or "labelled", rows, args), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
