"""Every evaluation metric of oodd-logs, computed from arrays (thesis chapter 4).

Ground truth comes per observation: ``observation_perturbed[t]`` says observation ``t`` was
produced by perturbed dynamics. A snippet starting at step ``s`` covers observations
``s .. s + Δ - 1``; its reconstruction window is ``s + C .. s + Δ - 1``. Snippets are labelled

* **ID** (:data:`ID`) if no observation of the whole snippet is perturbed,
* **OOD** (:data:`OOD`) if every observation of its reconstruction window is perturbed,
* **MIXED** (:data:`MIXED`) otherwise (the onset falls inside it, or the perturbation only
  touches its context window).

Snippet metrics treat a flagged snippet as predicted OOD and compare ID against OOD snippets;
mixed snippets are left out of them and reported on their own (how many, and the share flagged).

Conventions (also in ``docs/metrics.md``):

* precision = TP / (TP + FP) is NaN when nothing is predicted positive; recall = TP / (TP + FN) is
  NaN when the class is absent; F1 = 2TP / (2TP + FP + FN) is NaN only when the class is absent
  *and* nothing is predicted as it (so flagging snippets of ID-only data gives OOD F1 = 0, not NaN).
* The "ID" scores take ID as the positive class: ID precision = TN / (TN + FN) (of the snippets
  left unflagged, the share that really are ID), ID recall = TN / (TN + FP).
* AUROC is the Mann-Whitney statistic with average ranks for ties (a tie counts one half); NaN when
  only one class is present. Scores: higher = more OOD.
* Step indices are recorded-episode indices (``first_step`` already added), as in
  :mod:`oodd_logs.scan.results`.
* In :meth:`EvalReport.to_dict` every NaN becomes ``None`` (JSON has no NaN).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from oodd_logs.detect.alarms import onset_delay
from oodd_logs.errors import ConfigError, LogFormatError
from oodd_logs.scan.results import FileScan

__all__ = [
    "ID",
    "OOD",
    "MIXED",
    "LABEL_NAMES",
    "snippet_labels",
    "auroc",
    "PRF",
    "precision_recall_f1",
    "step_scores_from_snippets",
    "EpisodeEval",
    "EvalReport",
    "evaluate_arrays",
    "evaluate_scans",
]

ID = 0
OOD = 1
MIXED = 2
LABEL_NAMES = ("id", "ood", "mixed")


def _check_window(snippet_start: np.ndarray, snippet_len: int, context_len: int, first_step: int, n_obs: int) -> None:
    if snippet_len < 1 or not 0 <= context_len < snippet_len:
        raise ConfigError(f"snippet length {snippet_len} / context length {context_len}: need 0 <= C < Δ")
    if snippet_start.size and (
        snippet_start.min() < first_step or snippet_start.max() + snippet_len > first_step + n_obs
    ):
        raise ValueError(
            f"snippets starting at {snippet_start.min()}..{snippet_start.max()} with Δ={snippet_len} do not fit "
            f"in observations {first_step}..{first_step + n_obs - 1}"
        )


def snippet_labels(
    observation_perturbed: np.ndarray,
    snippet_start: np.ndarray,
    snippet_len: int,
    context_len: int,
    first_step: int = 0,
) -> np.ndarray:
    """Ground-truth label of each snippet.

    Args:
        observation_perturbed: ``(n + 1,)`` bool, observation ``t`` came from perturbed dynamics.
        snippet_start: ``(S,)`` int, first step of each snippet (recorded-episode index).
        snippet_len: Δ, steps per snippet.
        context_len: C, steps of the context window.
        first_step: recorded-episode step of ``observation_perturbed[0]``.

    Returns:
        ``(S,)`` int8 of :data:`ID` / :data:`OOD` / :data:`MIXED`.
    """
    pert = np.asarray(observation_perturbed, dtype=bool)
    start = np.asarray(snippet_start, dtype=np.int64) - int(first_step)
    _check_window(start + int(first_step), snippet_len, context_len, int(first_step), len(pert))
    # Perturbed observations in [a, b) = cs[b] - cs[a]: one cumulative sum labels every snippet.
    cs = np.concatenate([[0], np.cumsum(pert, dtype=np.int64)])
    in_snippet = cs[start + snippet_len] - cs[start]
    in_window = cs[start + snippet_len] - cs[start + context_len]
    out = np.full(start.shape, MIXED, dtype=np.int8)
    out[in_snippet == 0] = ID
    out[in_window == snippet_len - context_len] = OOD
    return out


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` (higher = positive) against boolean ``labels``.

    Rank-based (Mann-Whitney U) with average ranks, so tied scores count one half:
    ``(R_pos - n_pos (n_pos + 1) / 2) / (n_pos n_neg)``. ``±inf`` scores rank normally.

    Args:
        scores: ``(N,)`` float, no NaN.
        labels: ``(N,)`` bool, True = positive (OOD).

    Returns:
        AUROC in [0, 1]; NaN when only one class (or nothing) is present.
    """
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels, dtype=bool).ravel()
    if s.shape != y.shape:
        raise ValueError(f"scores {s.shape} and labels {y.shape} differ in shape")
    if np.isnan(s).any():
        raise ValueError("scores contain NaN")
    n_pos = int(y.sum())
    n_neg = int(y.size - n_pos)
    if n_pos == 0 or n_neg == 0:
        return math.nan
    # Average rank of each distinct value: ranks first..last of its run, 1-based.
    _, inverse, counts = np.unique(s, return_inverse=True, return_counts=True)
    last = np.cumsum(counts)
    avg_rank = last - (counts - 1) / 2.0
    r_pos = float(avg_rank[inverse[y]].sum())
    return (r_pos - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg)


@dataclass(frozen=True)
class PRF:
    """Precision, recall and F1 of one class, with the counts behind them."""

    precision: float
    recall: float
    f1: float
    tp: int
    fp: int
    fn: int

    @property
    def support(self) -> int:
        """Members of the class in the ground truth (TP + FN)."""
        return self.tp + self.fn


def precision_recall_f1(tp: int, fp: int, fn: int) -> PRF:
    """Precision, recall, F1 from counts, with the NaN conventions of this module's docstring."""
    precision = tp / (tp + fp) if tp + fp else math.nan
    recall = tp / (tp + fn) if tp + fn else math.nan
    f1 = 2 * tp / (2 * tp + fp + fn) if tp + fn else (0.0 if fp else math.nan)
    return PRF(precision, recall, f1, int(tp), int(fp), int(fn))


def step_scores_from_snippets(
    snippet_start: np.ndarray,
    score: np.ndarray,
    snippet_len: int,
    num_observations: int,
    first_step: int = 0,
) -> np.ndarray:
    """Per-step score: the maximum score over the snippets *ending* at each step.

    A snippet starting at ``s`` ends at ``s + Δ - 1``, the first step at which a detector could
    have raised it, so this is the score an online detector would have shown at that step.

    Args:
        snippet_start: ``(S,)`` int, recorded-episode step of each snippet's first observation.
        score: ``(S,)`` float, combined snippet score (higher = more OOD).
        snippet_len: Δ.
        num_observations: ``n + 1`` of the episode.
        first_step: recorded-episode step of observation 0.

    Returns:
        ``(n + 1,)`` float64, NaN at steps where no snippet ends.
    """
    start = np.asarray(snippet_start, dtype=np.int64)
    sc = np.asarray(score, dtype=np.float64)
    if start.shape != sc.shape:
        raise ValueError(f"snippet_start {start.shape} and score {sc.shape} differ in shape")
    end = start + snippet_len - 1 - int(first_step)
    if end.size and (end.min() < snippet_len - 1 or end.max() >= num_observations):
        raise ValueError(f"snippets ending at {end.min()}..{end.max()} do not fit in {num_observations} observations")
    out = np.full(num_observations, -np.inf)
    np.maximum.at(out, end, sc)
    hit = np.zeros(num_observations, dtype=bool)
    hit[end] = True
    out[~hit] = np.nan
    return out


@dataclass
class EpisodeEval:
    """What evaluation found in one episode.

    Attributes:
        source: the file the episode came from (``""`` when evaluated from bare arrays).
        episode_id: id within that file.
        first_step: recorded-episode step of its first observation.
        num_snippets: snippets scanned.
        num_flagged: snippets flagged.
        num_id, num_ood, num_mixed: snippets of each ground-truth label.
        onset: recorded-episode step of the first perturbed observation, or None (unperturbed).
        delay: steps from ``onset`` to the last step of the first flagged snippet that ends at or
            after the onset (:func:`oodd_logs.detect.alarms.onset_delay`, the scan summary's
            definition too): the ``detected_at`` of the first alarm raised after the onset;
            None if no such snippet (or unperturbed).
        pre_onset_alarm: this perturbed episode has an alarm detected before the onset (a
            flagged snippet that ends before it).
        scorable: for a perturbed episode, some snippet ends at or after the onset, so a delay
            can be measured; unscorable episodes are left out of the detection statistics.
    """

    source: str
    episode_id: int
    first_step: int
    num_snippets: int
    num_flagged: int
    num_id: int
    num_ood: int
    num_mixed: int
    onset: int | None
    delay: int | None
    pre_onset_alarm: bool
    scorable: bool

    @property
    def perturbed(self) -> bool:
        return self.onset is not None


@dataclass
class EvalReport:
    """Every metric over a set of scanned episodes (all files pooled).

    Attributes:
        snippet_len, context_len: Δ and C the snippets were labelled with.
        num_episodes, num_snippets: totals.
        num_id, num_ood, num_mixed: snippets per ground-truth label.
        ood: precision / recall / F1 with OOD as the positive class (flagged = predicted OOD),
            mixed snippets excluded.
        id: the same with ID as the positive class (unflagged = predicted ID).
        mixed_flagged_share: share of mixed snippets flagged (NaN if none).
        snippet_auroc: AUROC of the combined snippet score, OOD vs ID snippets (mixed excluded).
        step_auroc: per-step AUROC: a step's score is the maximum score of the snippets ending
            there, its label ``observation_perturbed``; steps with no snippet ending there are out.
        num_scored_steps, num_scored_perturbed_steps: steps that entered ``step_auroc``.
        num_perturbed_episodes: perturbed episodes with a measurable delay (``scorable``).
        num_unscorable_perturbed: perturbed episodes with no snippet ending at or after the onset.
        num_detected: scorable perturbed episodes with a flagged snippet ending at or after onset.
        detected_share: ``num_detected / num_perturbed_episodes``.
        delay_median, delay_p90, delay_mean: over detected episodes, in steps (p90 by linear
            interpolation, numpy's default); NaN if none detected.
        pre_onset_alarm_share: share of scorable perturbed episodes with an alarm detected before
            the onset (a flagged snippet ending before it: a false alarm in the ID part).
        num_unperturbed_episodes: unperturbed episodes with at least one snippet.
        episode_false_alarm_rate: share of those with any flagged snippet.
        snippet_false_alarm_rate: share of their snippets flagged.
        episodes: one :class:`EpisodeEval` per episode.
    """

    snippet_len: int
    context_len: int
    num_episodes: int
    num_snippets: int
    num_id: int
    num_ood: int
    num_mixed: int
    ood: PRF
    id: PRF
    mixed_flagged_share: float
    snippet_auroc: float
    step_auroc: float
    num_scored_steps: int
    num_scored_perturbed_steps: int
    num_perturbed_episodes: int
    num_unscorable_perturbed: int
    num_detected: int
    detected_share: float
    delay_median: float
    delay_p90: float
    delay_mean: float
    pre_onset_alarm_share: float
    num_unperturbed_episodes: int
    episode_false_alarm_rate: float
    snippet_false_alarm_rate: float
    episodes: list[EpisodeEval] = field(default_factory=list)

    def to_dict(self, episodes: bool = True) -> dict[str, Any]:
        """A JSON-ready dict (NaN -> None); ``episodes=False`` leaves out the per-episode rows."""
        d = asdict(self)
        for key in ("ood", "id"):
            d[key]["support"] = getattr(self, key).support
        if episodes:
            for row, ep in zip(d["episodes"], self.episodes, strict=True):
                row["perturbed"] = ep.perturbed
        else:
            del d["episodes"]
        return _nan_to_none(d)


def _nan_to_none(x: Any) -> Any:
    if isinstance(x, float) and math.isnan(x):
        return None
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_nan_to_none(v) for v in x]
    return x


def _share(num: int, den: int) -> float:
    return num / den if den else math.nan


def evaluate_arrays(
    snippet_start: Sequence[np.ndarray],
    flagged: Sequence[np.ndarray],
    score: Sequence[np.ndarray],
    observation_perturbed: Sequence[np.ndarray],
    *,
    snippet_len: int,
    context_len: int,
    first_step: Sequence[int] | None = None,
    episode_id: Sequence[int] | None = None,
    source: Sequence[str] | None = None,
) -> EvalReport:
    """Evaluate per-snippet verdicts and scores of many episodes against ground truth.

    Each argument sequence has one entry per episode (all the same length).

    Args:
        snippet_start: per episode ``(S,)`` int, recorded-episode step of each snippet's start.
        flagged: per episode ``(S,)`` bool, the detector's combined verdict.
        score: per episode ``(S,)`` float, the combined score (higher = more OOD).
        observation_perturbed: per episode ``(n + 1,)`` bool ground truth.
        snippet_len: Δ.
        context_len: C.
        first_step: per episode, step of observation 0 (default 0).
        episode_id: per episode id for the report (default its position).
        source: per episode file name for the report (default ``""``).

    Returns:
        The pooled :class:`EvalReport`.
    """
    n_ep = len(snippet_start)
    for name, seq in (("flagged", flagged), ("score", score), ("observation_perturbed", observation_perturbed)):
        if len(seq) != n_ep:
            raise ValueError(f"{name} has {len(seq)} episodes, snippet_start has {n_ep}")
    first = [0] * n_ep if first_step is None else [int(f) for f in first_step]
    ids = list(range(n_ep)) if episode_id is None else [int(i) for i in episode_id]
    src = [""] * n_ep if source is None else list(source)
    if not len(first) == len(ids) == len(src) == n_ep:
        raise ValueError("first_step, episode_id and source need one entry per episode")

    rows: list[EpisodeEval] = []
    all_labels, all_flags, all_scores = [], [], []
    step_scores, step_labels = [], []
    for k in range(n_ep):
        start = np.asarray(snippet_start[k], dtype=np.int64)
        flag = np.asarray(flagged[k], dtype=bool)
        sc = np.asarray(score[k], dtype=np.float64)
        pert = np.asarray(observation_perturbed[k], dtype=bool)
        if not start.shape == flag.shape == sc.shape:
            raise ValueError(
                f"episode {ids[k]}: snippet_start {start.shape}, flagged {flag.shape}, score {sc.shape} differ"
            )
        lab = snippet_labels(pert, start, snippet_len, context_len, first[k])
        all_labels.append(lab)
        all_flags.append(flag)
        all_scores.append(sc)
        per_step = step_scores_from_snippets(start, sc, snippet_len, len(pert), first[k])
        has = ~np.isnan(per_step)
        step_scores.append(per_step[has])
        step_labels.append(pert[has])

        onset_idx = np.flatnonzero(pert)
        onset = int(onset_idx[0]) + first[k] if onset_idx.size else None
        delay, scorable, pre_alarm = None, False, False
        if onset is not None:
            end = start + snippet_len - 1
            after = end >= onset
            scorable = bool(after.any())
            delay = onset_delay(start, flag, snippet_len, onset)  # the scan summary's definition too
            # Snippets ending before the onset hold no perturbed step, so they are all ID: such a
            # flagged one means an alarm was raised before the onset.
            pre_alarm = bool((flag & ~after).any())
        rows.append(
            EpisodeEval(
                source=src[k],
                episode_id=ids[k],
                first_step=first[k],
                num_snippets=int(start.size),
                num_flagged=int(flag.sum()),
                num_id=int((lab == ID).sum()),
                num_ood=int((lab == OOD).sum()),
                num_mixed=int((lab == MIXED).sum()),
                onset=onset,
                delay=delay,
                pre_onset_alarm=pre_alarm,
                scorable=scorable,
            )
        )

    lab = np.concatenate(all_labels) if all_labels else np.zeros(0, dtype=np.int8)
    flag = np.concatenate(all_flags) if all_flags else np.zeros(0, dtype=bool)
    sc = np.concatenate(all_scores) if all_scores else np.zeros(0)
    is_id, is_ood, is_mixed = lab == ID, lab == OOD, lab == MIXED
    tp = int((is_ood & flag).sum())
    fn = int((is_ood & ~flag).sum())
    fp = int((is_id & flag).sum())
    tn = int((is_id & ~flag).sum())
    clean = is_id | is_ood

    st_s = np.concatenate(step_scores) if step_scores else np.zeros(0)
    st_l = np.concatenate(step_labels) if step_labels else np.zeros(0, dtype=bool)

    pert_rows = [r for r in rows if r.perturbed and r.scorable]
    delays = np.array([r.delay for r in pert_rows if r.delay is not None], dtype=np.float64)
    clean_rows = [r for r in rows if not r.perturbed and r.num_snippets > 0]
    clean_snippets = sum(r.num_snippets for r in clean_rows)

    return EvalReport(
        snippet_len=int(snippet_len),
        context_len=int(context_len),
        num_episodes=n_ep,
        num_snippets=int(lab.size),
        num_id=int(is_id.sum()),
        num_ood=int(is_ood.sum()),
        num_mixed=int(is_mixed.sum()),
        ood=precision_recall_f1(tp, fp, fn),
        id=precision_recall_f1(tn, fn, fp),
        mixed_flagged_share=_share(int((is_mixed & flag).sum()), int(is_mixed.sum())),
        snippet_auroc=auroc(sc[clean], is_ood[clean]),
        step_auroc=auroc(st_s, st_l),
        num_scored_steps=int(st_s.size),
        num_scored_perturbed_steps=int(st_l.sum()),
        num_perturbed_episodes=len(pert_rows),
        num_unscorable_perturbed=sum(1 for r in rows if r.perturbed and not r.scorable),
        num_detected=int(delays.size),
        detected_share=_share(int(delays.size), len(pert_rows)),
        delay_median=float(np.median(delays)) if delays.size else math.nan,
        delay_p90=float(np.percentile(delays, 90)) if delays.size else math.nan,
        delay_mean=float(delays.mean()) if delays.size else math.nan,
        pre_onset_alarm_share=_share(sum(r.pre_onset_alarm for r in pert_rows), len(pert_rows)),
        num_unperturbed_episodes=len(clean_rows),
        episode_false_alarm_rate=_share(sum(r.num_flagged > 0 for r in clean_rows), len(clean_rows)),
        snippet_false_alarm_rate=_share(sum(r.num_flagged for r in clean_rows), clean_snippets),
        episodes=rows,
    )


def evaluate_scans(scans: Sequence[FileScan]) -> EvalReport:
    """Evaluate the scans of labelled logs (all files pooled).

    Every scan must share Δ and C (they come from one artifact), and every episode must carry
    ground truth (``observation_perturbed``); otherwise an :class:`~oodd_logs.errors.OoddError`
    names the file.
    """
    if not scans:
        raise ConfigError("no scans to evaluate")
    delta, ctx = scans[0].snippet_len, scans[0].context_len
    starts, flags, scores, perts, firsts, ids, srcs = [], [], [], [], [], [], []
    for fs in scans:
        if (fs.snippet_len, fs.context_len) != (delta, ctx):
            raise ConfigError(
                f"{fs.path}: scanned with Δ={fs.snippet_len}, C={fs.context_len} but {scans[0].path} "
                f"with Δ={delta}, C={ctx}; evaluate scans of one artifact together"
            )
        for ep in fs.episodes:
            if ep.observation_perturbed is None:
                raise LogFormatError(
                    f"{fs.path}: episode {ep.episode_id} has no ground-truth perturbation labels; "
                    "evaluate needs a log recorded with them"
                )
            starts.append(ep.snippet_start)
            flags.append(ep.flagged)
            scores.append(ep.score)
            perts.append(ep.observation_perturbed)
            firsts.append(ep.first_step)
            ids.append(ep.episode_id)
            srcs.append(fs.path)
    return evaluate_arrays(
        starts,
        flags,
        scores,
        perts,
        snippet_len=delta,
        context_len=ctx,
        first_step=firsts,
        episode_id=ids,
        source=srcs,
    )
