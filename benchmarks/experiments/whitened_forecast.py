"""Whitened forecast errors: a window's residuals judged against their nominal covariance.

A fitted model's error for a mask is the mean squared residual over the hidden steps. When a
mask hides a whole stretch after the context (a forecast), the residuals of one window are
strongly correlated: a noisy last visible step sends the whole rollout off in one direction that
nominal windows share. Judging the residual vector by its Mahalanobis norm under the covariance
of nominal validation windows discounts that direction and keeps what no nominal start explains,
which is what a likelihood ratio on the window does (see ``cartpole_ceiling.md``).

This script measures that lever on fitted models and labelled logs, beside the model's own
chosen masks: for each change, the snippet-end AUROC (the project's per-step AUROC) and the
clean AUROC (windows wholly after the onset against nominal windows) of

* ``chosen``: the model's inference masks, each error's validation quantile, the largest of them;
* ``forecast``: one mask hiding every step after the context, mean squared (weighted) residual;
* ``..., whitened``: the same masks' residuals judged by their Mahalanobis norm per dimension
  (``fit --whiten``, :func:`oodd_logs.model.dynamics.fit_whitening`), covariance from the
  validation log with shrinkage ``--shrink`` (share of the mean variance added to the diagonal).

Command::

    python -m benchmarks.experiments.whitened_forecast --model LABEL=FITTED.pt ... --logs LABEL=DIR ... \\
        --cells masspole=2 gravity=1.25 --out benchmarks/results/whitened_forecast.md

Each model's ``DIR`` holds ``val.mcap``, ``test-id.mcap`` and ``test-CELL.mcap`` (the CartPole
family's ``noiseS/`` folders or an experiment group's folder). ``--smoke`` runs on a toy model
and log.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.common import command_line, emit, labelled, load_avg, machine

__all__ = ["forecast_mask", "main"]


def forecast_mask(snippet_len: int, context_len: int) -> np.ndarray:
    """``(Δ,)`` bool: every step after the context hidden."""
    m = np.zeros(snippet_len, dtype=bool)
    m[context_len:] = True
    return m


def _windows(path: str, art: Any, stride: int) -> tuple[list[Any], Any]:
    from oodd_logs.io.reader import iter_episodes
    from oodd_logs.model.snippets import build_snippets

    eps = list(iter_episodes(path))
    return eps, build_snippets(eps, art.encoder, art.snippet_len, stride)


def _per_episode(eps: Sequence[Any], ss: Any, score: np.ndarray) -> tuple[list, list, list]:
    starts, scores, labels = [], [], []
    for i, ep in enumerate(eps):
        sel = ss.episode == i
        starts.append(ss.start[sel])
        scores.append(score[sel])
        labels.append(np.asarray(ep.observation_perturbed, dtype=bool))
    return starts, scores, labels


def evaluate_model(art: Any, folder: str, cells: Sequence[str], *, stride: int, val_stride: int,
                   shrink: float) -> list[dict[str, Any]]:
    """Rows of AUROCs per cell and score for one fitted model on ``folder``'s logs."""
    from oodd_logs.evaluation.metrics import auroc, evaluate_arrays
    from oodd_logs.model.dynamics import fit_whitening, snippet_errors

    model, D, C = art.model, art.snippet_len, art.context_len
    _, val = _windows(os.path.join(folder, "val.mcap"), art, val_stride)
    kinds = {"chosen": art.inference.masks, "forecast": forecast_mask(D, C)[None]}
    setups = {}
    for name, masks in kinds.items():
        white = fit_whitening(model, val.snippets, masks, shrink=shrink)
        for label, w in ((name, None), (f"{name}, whitened", white)):
            setups[label] = (masks, w, np.sort(snippet_errors(model, val.snippets, masks, whitening=w), axis=0))

    def scores(snippets: np.ndarray) -> dict[str, np.ndarray]:
        out = {}
        for label, (masks, w, ref) in setups.items():
            e = snippet_errors(model, snippets, masks, whitening=w)
            q = np.stack([np.searchsorted(ref[:, j], e[:, j]) for j in range(e.shape[1])], axis=1)
            out[label] = q.max(axis=1) / len(ref)
        return out

    id_eps, id_ss = _windows(os.path.join(folder, "test-id.mcap"), art, stride)
    id_scores = scores(id_ss.snippets)
    rows = []
    for cell in cells:
        eps, ss = _windows(os.path.join(folder, f"test-{cell}.mcap"), art, stride)
        sc = scores(ss.snippets)
        post = np.array([eps[e].observation_perturbed[s] for e, s in zip(ss.episode, ss.start, strict=True)])
        pre = np.array([not eps[e].observation_perturbed[s + D - 1] for e, s in zip(ss.episode, ss.start, strict=True)])
        for name in sc:
            neg = np.concatenate([id_scores[name], sc[name][pre]])
            pos = sc[name][post]
            clean = auroc(np.r_[neg, pos], np.r_[np.zeros(len(neg), bool), np.ones(len(pos), bool)])
            s1, v1, l1 = _per_episode(eps, ss, sc[name])
            s2, v2, l2 = _per_episode(id_eps, id_ss, id_scores[name])
            starts, vals, labels = [*s1, *s2], [*v1, *v2], [*l1, *l2]
            rep = evaluate_arrays(starts, [np.zeros(len(s), bool) for s in starts], vals, labels,
                                  snippet_len=D, context_len=C)
            rows.append({"cell": cell, "score": name, "clean": clean, "snippet_end": rep.step_auroc})
    return rows


def _table(results: dict[str, list[dict[str, Any]]]) -> str:
    names = ("chosen", "chosen, whitened", "forecast", "forecast, whitened")
    lines = ["| model | change | " + " | ".join(f"{n}: snippet-end / clean" for n in names) + " |",
             "|---|---|" + "---|" * len(names)]
    for label, rows in results.items():
        by_cell: dict[str, dict[str, dict[str, float]]] = {}
        for r in rows:
            by_cell.setdefault(r["cell"], {})[r["score"]] = r
        for cell, s in by_cell.items():
            cols = [f"{s[k]['snippet_end']:.3f} / {s[k]['clean']:.3f}" for k in names]
            lines.append(f"| {label} | {cell} | " + " | ".join(cols) + " |")
    return "\n".join(lines)


def _smoke(args: argparse.Namespace) -> dict[str, tuple[Any, str, list[str]]]:
    """A toy CartPole model and logs in a temporary folder: checks the script runs end to end."""
    from oodd_logs.detect.fitting import fit_from_files
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.train.loop import train_from_files
    from recorders.scenarios import record_scenario

    work = tempfile.mkdtemp(prefix="whiten-smoke-")
    for name, n, seed, pert in (("train", 4, 0, None), ("val", 3, 1, None), ("test-id", 2, 3, None),
                                ("test-length=2", 2, 2, "length=2")):
        record_scenario("cartpole", os.path.join(work, f"{name}.mcap"), episodes=n, seed=seed, noise=0.001,
                        perturb=pert, onset=(40, 60) if pert else None, max_steps=120)
    art = train_from_files([os.path.join(work, "train.mcap")], [os.path.join(work, "val.mcap")], preset="tiny",
                           overrides={"epochs": 1, "num_threads": 1})
    path = os.path.join(work, "model.pt")
    art.save(path)
    fit_from_files(path, [os.path.join(work, "val.mcap")], os.path.join(work, "model.fitted.pt"),
                   overrides={"num_threads": 1})
    args.cells = ["length=2"]
    return {"smoke": (Artifact.load(os.path.join(work, "model.fitted.pt")), work, args.cells)}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.experiments.whitened_forecast", description=__doc__.split("\n")[0])
    p.add_argument("--model", nargs="+", default=[], metavar="LABEL=FITTED.pt", help="fitted models")
    p.add_argument("--logs", nargs="+", default=[], metavar="LABEL=DIR",
                   help="each model's folder of logs (val, test-id, test-CELL .mcap)")
    p.add_argument("--cells", nargs="+", default=["masspole=2", "gravity=1.25"],
                   help="perturbation cells (test-CELL.mcap; a model's folder without one skips it)")
    p.add_argument("--stride", type=int, default=4, help="stride of the test windows")
    p.add_argument("--val-stride", type=int, default=2, help="stride of the validation windows the covariance comes from")
    p.add_argument("--shrink", type=float, default=0.05, help="covariance shrinkage (share of the mean variance)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", help="markdown file to write (default: stdout)")
    p.add_argument("--smoke", action="store_true", help="run on a toy model and log recorded on the spot")
    args = p.parse_args(argv)
    import torch

    from oodd_logs.model.artifact import Artifact

    torch.set_num_threads(max(1, args.threads))
    t0 = time.perf_counter()
    if args.smoke:
        models = _smoke(args)
    else:
        if not args.model:
            p.error("give --model LABEL=FITTED.pt and --logs LABEL=DIR (or --smoke)")
        logs = dict(labelled(x) for x in args.logs)
        models = {}
        for spec in args.model:
            label, path = labelled(spec)
            folder = logs.get(label)
            if folder is None:
                p.error(f"--model {spec!r}: no --logs {label}=DIR")
            for f in ["val.mcap", "test-id.mcap"]:
                if not os.path.exists(os.path.join(folder, f)):
                    print(f"error: {os.path.join(folder, f)}: no such log", file=sys.stderr)
                    return 1
            cells = [c for c in args.cells if os.path.exists(os.path.join(folder, f"test-{c}.mcap"))]
            if not cells:
                print(f"error: {folder}: none of the cells' logs (test-CELL.mcap) is there", file=sys.stderr)
                return 1
            models[label] = (Artifact.load(path), folder, cells)
    results = {label: evaluate_model(art, folder, cells, stride=args.stride, val_stride=args.val_stride,
                                     shrink=args.shrink) for label, (art, folder, cells) in models.items()}
    text = "\n".join([
        "# Whitened forecast errors against the chosen masks",
        "",
        "Per-step AUROC (snippet-end: a step's score is the largest of the windows ending there) and clean "
        "AUROC (windows wholly after the onset against nominal windows) of four scores of the same fitted "
        f"model; each score is its validation quantile. Test windows at stride {args.stride}, covariance from "
        f"validation windows at stride {args.val_stride}, shrinkage {args.shrink}.",
        "",
        _table(results),
        "",
        f"Machine: {machine()}; {time.perf_counter() - t0:.0f} s; {load_avg()}.",
        f"Command: `{command_line('benchmarks.experiments.whitened_forecast')}`",
    ])
    emit(text, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
