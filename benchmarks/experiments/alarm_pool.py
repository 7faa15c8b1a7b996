"""Which snippet score should the CUSUM alarm rule accumulate: the largest detector score, or a
consensus of the M masks?

The fitted rule runs on the combined score, the largest of the M detectors' scores. A sustained
change of the dynamics raises the error under every mask, while a one-off nominal event (a wall
contact, a rare state) raises it mostly under the masks that hide the steps around it; a
consensus of the masks (their mean, median, geometric mean, lower quartile or top-3 mean) might
then let the rule fit a lower threshold and alarm sooner. This script measures it on harness
cells (``experiments --work`` folders): it scores ``calib.mcap``, every ``test-*.mcap`` and
``nominal-hour.mcap`` at stride 1 with the cell's fitted model and default detectors, fits a
:class:`~oodd_logs.detect.alarms.CusumRule` per pooling on the calibration episodes (the
model's budget and design score, the region baseline as ``fit`` tries it), and reports per
pooling the perturbed episodes detected at or after their onset, the median delay, pre-onset
alarms and the false alarms of the unperturbed test episodes and of the nominal hour::

    python -m benchmarks.experiments.alarm_pool \\
        "MountainCar σ=0.01=$WORK/exp-mc/mountaincar/noise0.01" "GridWorld p=0.2=$WORK/exp-grid/gridworld/p0.2" \\
        --out "$WORK/alarm_pool.md"

``--smoke`` runs a tiny model on short logs.
"""

from __future__ import annotations

import argparse
import glob
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from benchmarks.common import command_line, emit, labelled, machine, smoke_artifacts, smoke_folder

#: pooling name -> (S, M) detector scores -> (S,) snippet score for the CUSUM
POOLS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "max (the fitted rule's)": lambda s: s.max(axis=1),
    "top-3 mean": lambda s: np.sort(s, axis=1)[:, -3:].mean(axis=1),
    "mean": lambda s: s.mean(axis=1),
    "median": lambda s: np.median(s, axis=1),
    "geometric mean": lambda s: np.exp(np.log(np.maximum(s, 1e-6)).mean(axis=1)),
    "lower quartile": lambda s: np.quantile(s, 0.25, axis=1),
}


@dataclass
class Scored:
    """One episode: per-detector scores ``(S, M)`` and region features of its snippets, and what
    :func:`~oodd_logs.evaluation.events.episode_events` reads of a scanned episode (snippet starts
    in recorded steps, first step, log times, ground truth)."""

    episode_id: int
    scores: np.ndarray
    features: np.ndarray
    snippet_start: np.ndarray
    first_step: int
    log_times_ns: np.ndarray
    observation_perturbed: np.ndarray | None
    #: ``(n + 1, F)`` observations of a Box observation space (None for other spaces)
    states: np.ndarray | None = None

    @property
    def num_snippets(self) -> int:
        return len(self.snippet_start)


def _box_states(observations) -> np.ndarray | None:
    """A Box space's observations as ``(n + 1, F)`` floats; None for discrete or structured ones."""
    try:
        x = np.asarray(observations)
    except (TypeError, ValueError):
        return None
    if x.dtype.kind != "f":
        return None
    return x.reshape(len(x), -1)


def score_log(art, state, method: str, path: str) -> list[Scored]:
    """Every episode of ``path`` long enough for a snippet, scored at stride 1."""
    from oodd_logs.detect.baseline import episode_region_features
    from oodd_logs.detect.inference import judge_errors
    from oodd_logs.io.reader import iter_episodes
    from oodd_logs.model.dynamics import snippet_errors
    from oodd_logs.model.snippets import make_snippets, snippet_starts

    D = state.snippet_len
    dets = state.detectors_for(method)
    out = []
    for i, ep in enumerate(iter_episodes(path)):
        if ep.num_observations < D:
            continue
        encoded = art.encoder.encode(ep)
        rel = snippet_starts(ep.num_observations, D, 1)
        errors = snippet_errors(art.model, make_snippets(encoded, D, 1), state.masks, batch_size=256,
                                precision=state.precision, whitening=state.whitening)
        out.append(Scored(
            episode_id=i,
            scores=judge_errors(errors, dets).scores,
            features=episode_region_features(art.encoder, ep, D, rel, tokens=encoded),
            snippet_start=rel + ep.first_step,
            first_step=ep.first_step,
            log_times_ns=np.asarray(ep.log_times_ns),
            observation_perturbed=ep.observation_perturbed,
            states=_box_states(ep.observations),
        ))
    return out


def judge(rule, pool: Callable[[np.ndarray], np.ndarray], episodes: list[Scored], snippet_len: int) -> dict:
    """Detected / scorable perturbed episodes, their delays, pre-onset and nominal alarms, judged
    as ``evaluate`` judges them (:func:`~oodd_logs.evaluation.events.episode_events`)."""
    from oodd_logs.evaluation.events import episode_events

    detected, scorable, delays, pre, nominal = 0, 0, [], 0, 0
    for e in episodes:
        spans = rule.events(e.episode_id, e.snippet_start, pool(e.scores), snippet_len, e.first_step, e.log_times_ns,
                            features=e.features)
        ev = episode_events(e, spans, snippet_len)
        if ev.onset is None:
            nominal += ev.false_alarms
            continue
        pre += ev.false_alarms
        if ev.scorable:
            scorable += 1
            if ev.delay_steps is not None:
                detected += 1
                delays.append(ev.delay_steps)
    return {"detected": detected, "scorable": scorable, "delays": delays, "pre": pre, "nominal": nominal}


def run_cell(label: str, folder: str) -> list[list[str]]:
    """The table rows of one harness cell folder, one per pooling."""
    from oodd_logs.detect.alarms import CusumRule, nominal_hours
    from oodd_logs.detect.config import FitConfig
    from oodd_logs.detect.inference import fitted_state
    from oodd_logs.model.artifact import Artifact

    for need in ("model.fitted.pt", "calib.mcap"):
        if not os.path.exists(os.path.join(folder, need)):
            raise SystemExit(f"error: {folder}: no {need}; give a harness cell folder (experiments --work)")
    art = Artifact.load(os.path.join(folder, "model.fitted.pt"))
    state = fitted_state(art)
    method = state.resolve_method(None)
    fitted = state.cusum_rule(method)
    budget, design, confidence = ((fitted.alarms_per_hour, fitted.design_score, fitted.confidence) if fitted is not None
                                  else (FitConfig.alarms_per_hour, FitConfig.alarm_design_score, FitConfig.alarm_confidence))
    use_region = bool((state.fit_config or {}).get("region_baseline", True))
    D = state.snippet_len
    tests = sorted(p for p in glob.glob(os.path.join(folder, "test-*.mcap")) if not p.endswith("test-id.mcap"))
    cal = score_log(art, state, method, os.path.join(folder, "calib.mcap"))
    scored = {os.path.basename(p)[5:-5]: score_log(art, state, method, p) for p in tests}
    nominal = {n: score_log(art, state, method, os.path.join(folder, f"{n}.mcap"))
               for n in ("test-id", "nominal-hour") if os.path.exists(os.path.join(folder, f"{n}.mcap"))}
    hours = nominal_hours([e.log_times_ns for e in cal])
    rows = []
    for name, pool in POOLS.items():
        rule = CusumRule(alarms_per_hour=budget, design_score=design, confidence=confidence).fit(
            [pool(e.scores) for e in cal], hours, 1, [e.features for e in cal] if use_region else None)
        cells = []
        for test, eps in scored.items():
            r = judge(rule, pool, eps, D)
            med = f"{np.median(r['delays']):.0f}" if r["delays"] else "-"
            cells.append(f"{test}: {r['detected']}/{r['scorable']} · {med} · {r['pre']}")
        noms = []
        for n in ("test-id", "nominal-hour"):
            eps = nominal.get(n)
            r = judge(rule, pool, eps, D) if eps is not None else None
            noms.append("-" if r is None else f"{r['nominal']} in {nominal_hours([e.log_times_ns for e in eps]):.2f} h")
        base = "yes" if rule.baseline_ is not None else "no"
        rows.append([label, name, f"{rule.k_:.2f}", f"{rule.h_:.2f}", base, "; ".join(cells), *noms])
    return rows


def _smoke_cell(folder: str) -> str:
    """A cell folder with the smoke model and tiny calibration, perturbed and nominal logs."""
    from oodd_logs.recorders.scenarios import record_scenario

    fitted, _ = smoke_artifacts(folder)
    cell = os.path.join(folder, "alarm-pool-cell")
    os.makedirs(cell, exist_ok=True)
    link = os.path.join(cell, "model.fitted.pt")
    if not os.path.exists(link):
        os.symlink(os.path.abspath(fitted), link)
    for name, seed, extra in (("calib", 5, {}), ("test-length=3", 6, {"perturb": "length=3", "onset": (20, 30)}),
                              ("test-id", 7, {}), ("nominal-hour", 8, {})):
        path = os.path.join(cell, f"{name}.mcap")
        if not os.path.exists(path):
            record_scenario("cartpole", path, episodes=3, seed=seed, noise=0.001, max_steps=60, **extra)
    return cell


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cells", nargs="*", help="LABEL=FOLDER of a harness cell (model.fitted.pt, calib.mcap, test-*.mcap)")
    ap.add_argument("--out", help="write the markdown table to this file too")
    ap.add_argument("--smoke", action="store_true", help="a tiny model on short logs: checks the script runs")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    cells = [labelled(c) for c in args.cells]
    if args.smoke:
        cells = [("smoke", _smoke_cell(smoke_folder(args.out)))]
    if not cells:
        ap.error("give LABEL=FOLDER cells (or --smoke)")
    head = ["cell", "pooling", "k", "h", "region baseline",
            "perturbed: detected / scorable · median delay (steps) · pre-onset alarms",
            "unperturbed test episodes: false alarms", "nominal hour: false alarms"]
    lines = [f"{machine()}", "", f"Command: `{command_line('benchmarks.experiments.alarm_pool')}`", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, folder in cells:
        for row in run_cell(label or os.path.basename(folder.rstrip("/")), folder):
            lines.append("| " + " | ".join(row) + " |")
    emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
