"""How close each model's reconstruction comes to the observation noise, and what that buys.

For each fitted model, every nominal snippet of the test log (stride ``--stride``) goes through the
model's own inference masks. Per state variable the table gives the median squared error on the
masked positions, in raw units, over the observation noise's variance ``σ²`` (1 is the floor of a
hidden step seen only through its noisy observation; a hidden step between visible ones can come
within about 1.5 of it). Then, per perturbed test log, the snippet AUROC of the model's combined
score (the scan's: the highest of its detectors' error / threshold, default threshold method) on
snippets starting after the onset against the nominal snippets, and of each variable's error alone.

    python -m benchmarks.experiments.short_masks --work $WORK/noise0.001 --noise 0.001 \\
        --model long=long.fitted.pt short=short.fitted.pt --cells masspole=2 length=1.2 \\
        --out benchmarks/results/short_masks.md

``--work`` holds ``test-id.mcap`` and ``test-CELL.mcap``, as ``benchmarks.experiments.onestep
family`` records them.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.common import command_line, emit, labelled, load_avg, machine, smoke_artifacts, smoke_folder


def _snippets(path: str, art: Any, episodes: int, stride: int, after_onset: bool) -> np.ndarray:
    from oodd_logs.io.reader import iter_episodes
    from oodd_logs.model.snippets import build_snippets

    eps = []
    for ep in iter_episodes(path):
        eps.append(ep)
        if len(eps) == episodes:
            break
    ss = build_snippets(eps, art.encoder, art.snippet_len, stride)
    if not after_onset:
        return ss.snippets
    keep = np.array([bool(eps[e].observation_perturbed[s]) for e, s in zip(ss.episode, ss.start, strict=True)], dtype=bool)
    return ss.snippets[keep]


def _errors(art: Any, snippets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(combined score per snippet, unweighted per-variable error in normalised units)."""
    from oodd_logs.model.dynamics import snippet_errors

    errors, per_var = snippet_errors(art.model, snippets, art.inference.masks, per_variable=True)
    if getattr(art.model, "noise_weighting", False):
        per_var = per_var * art.model.noise_var.double().numpy()
    return art.inference.judge(errors).score, per_var


def profile(art: Any, work: str, cells: Sequence[str], noise: float, episodes: int, stride: int) -> dict[str, Any]:
    """Noise ratio per variable on nominal snippets and AUROC per cell for one fitted model."""
    from oodd_logs.evaluation.metrics import auroc

    nominal, nominal_var = _errors(art, _snippets(os.path.join(work, "test-id.mcap"), art, episodes, stride, False))
    std = np.asarray(art.encoder.obs_std_, dtype=np.float64)[: nominal_var.shape[1]]
    noise_norm = (noise / std) ** 2  # the noise's variance in the model's normalised units
    out: dict[str, Any] = {"noise_ratio": (np.median(nominal_var, axis=0) / noise_norm).tolist(), "cells": {}}
    for cell in cells:
        combined, per_var = _errors(art, _snippets(os.path.join(work, f"test-{cell}.mcap"), art, episodes, stride, True))
        labels = np.r_[np.zeros(len(nominal)), np.ones(len(combined))]
        out["cells"][cell] = {
            "auroc": auroc(np.r_[nominal, combined], labels),
            "per_variable": [auroc(np.r_[nominal_var[:, j], per_var[:, j]], labels) for j in range(per_var.shape[1])],
        }
    return out


def _markdown(rows: list[tuple[str, Any, dict[str, Any]]], cells: Sequence[str], args: Any, seconds: float) -> str:
    names = rows[0][1].feature_names[: rows[0][1].num_state_variables] if rows else []
    lines = [
        "# Reconstruction error against the observation noise, and detection",
        "",
        f"Test logs in `{args.work_label}`: the first {args.episodes} episodes of `test-id.mcap` (nominal) and of each "
        f"`test-CELL.mcap`, snippets every {args.stride} steps, σ = {args.noise}. Each model's own inference masks.",
        "",
        "**Median masked squared error on nominal snippets, over σ²** (1 = the noise itself):",
        "",
        "| model | masks hide | " + " | ".join(names) + " |",
        "|---|---:|" + "---:|" * len(names),
    ]
    for label, art, res in rows:
        hidden = art.inference.masks[:, art.context_len:].sum(axis=1)
        lines.append(f"| {label} | {int(hidden.min())}-{int(hidden.max())} of {art.snippet_len - art.context_len} | "
                     + " | ".join(f"{r:.1f}" for r in res["noise_ratio"]) + " |")
    lines += [
        "",
        "**Snippet AUROC after the onset against nominal**: combined score (per variable in brackets, "
        + ", ".join(names) + "):",
        "",
        "| cell | " + " | ".join(label for label, _, _ in rows) + " |",
        "|---|" + "---|" * len(rows),
    ]
    for cell in cells:
        parts = []
        for _, _, res in rows:
            c = res["cells"][cell]
            parts.append(f"**{c['auroc']:.2f}** ({' / '.join(f'{a:.2f}' for a in c['per_variable'])})")
        lines.append(f"| {cell} | " + " | ".join(parts) + " |")
    lines += ["", "Models:", ""]
    for label, art, _ in rows:
        cfg = art.config
        lines.append(f"- {label}: `{os.path.basename(art.path or '')}`, preset {art.preset}, mask ratios {list(cfg.mask_ratios)}, "
                     f"{art.summary.get('epochs_run', cfg.epochs)} epochs, noise weighting "
                     f"{'on' if getattr(cfg, 'noise_weighting', False) else 'off'}, "
                     f"best validation loss {art.summary.get('best_val_loss', float('nan')):.5g}")
    lines += ["", f"Machine: {machine()}; {seconds:.0f} s; {load_avg()}.",
              f"Command: `{command_line('benchmarks.experiments.short_masks')}`"]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.experiments.short_masks", description=__doc__.split("\n")[0])
    p.add_argument("--model", nargs="+", help="fitted artifact(s), each PATH or LABEL=PATH")
    p.add_argument("--work", help="folder with test-id.mcap and test-CELL.mcap")
    p.add_argument("--cells", nargs="+", default=["masspole=2", "masspole=5", "length=1.2", "force_mag=0.8", "gravity=1.25"])
    p.add_argument("--noise", type=float, default=0.001, help="σ of the logs' observation noise")
    p.add_argument("--episodes", type=int, default=25, help="episodes read from each test log")
    p.add_argument("--stride", type=int, default=8)
    p.add_argument("--out", help="write the markdown table here")
    p.add_argument("--smoke", action="store_true", help="tiny synthetic model and logs (for the tests)")
    args = p.parse_args(argv)
    from oodd_logs.errors import OoddError
    from oodd_logs.model.artifact import Artifact

    t0 = time.perf_counter()
    if args.smoke:
        model, log = smoke_artifacts(smoke_folder(args.out))
        args.work = os.path.dirname(log)
        from oodd_logs.recorders.scenarios import record_scenario

        for name, extra in (("test-id.mcap", {}), ("test-length=3.mcap", {"perturb": "length=3", "onset": (20, 20)})):
            path = os.path.join(args.work, name)
            if not os.path.exists(path):
                record_scenario("cartpole", path, episodes=2, seed=7, noise=0.001, max_steps=60, **extra)
        args.model, args.cells, args.episodes, args.stride = [model], ["length=3"], 2, 2
    if not args.model or not args.work:
        p.error("--model and --work are required (or --smoke)")
    args.work_label = "$WORK/" + os.path.basename(os.path.normpath(args.work))
    rows = []
    try:
        for item in args.model:
            label, path = labelled(item, os.path.basename(item))
            art = Artifact.load(path)
            if art.inference is None:
                raise OoddError(f"{path}: not fitted; run `oodd-logs fit` on it first")
            rows.append((label, art, profile(art, args.work, args.cells, args.noise, args.episodes, args.stride)))
    except OoddError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    emit(_markdown(rows, args.cells, args, time.perf_counter() - t0), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
