"""What the peer baselines (PEDM, the one-step model) share: snippet scores windowed like oodd-logs'
snippets from per-transition scores, their metrics, and one-hot encoding of discrete spaces."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from oodd_logs.errors import ConfigError
from oodd_logs.evaluation.events import EventReport, event_report
from oodd_logs.evaluation.metrics import EvalReport, auroc, evaluate_arrays
from oodd_logs.io.reader import Episode
from oodd_logs.io.spaces import DISCRETE, SpaceSpec

#: how a snippet's step scores combine into its score
AGGREGATES = {"mean": np.mean, "median": np.median, "max": np.max}


def cells(values: np.ndarray, space: SpaceSpec, who: str) -> np.ndarray:
    """``(n, ...)`` integer values -> ``(n, G)`` int64 zero-based index per one-hot group."""
    flat = np.asarray(values).reshape(len(values), -1).astype(np.int64)
    if space.kind == DISCRETE:
        flat = flat - space.start
    sizes = np.asarray(space.group_sizes)
    if ((flat < 0) | (flat >= sizes)).any():
        raise ConfigError(f"{who}: a value is outside {space.describe()}")
    return flat


def one_hot(values: np.ndarray, space: SpaceSpec, who: str, *, drop_first: bool = False) -> np.ndarray:
    """One-hot columns of every group; ``drop_first`` leaves out each group's first value."""
    idx = cells(values, space, who)
    sizes = np.asarray(space.group_sizes)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    out = np.zeros((len(idx), int(sizes.sum())))
    out[np.arange(len(idx))[:, None], offsets + idx] = 1.0
    return np.delete(out, offsets, axis=1) if drop_first else out


class StepScorePeer:
    """Snippet-level scoring for a peer that scores transitions: subclasses provide ``config``
    (``snippet_len``, ``context_len``, ``snippet_aggregate``), ``threshold_``, ``_check_fitted()``
    and ``step_scores(episode)`` (one score per transition, higher = more OOD)."""

    def step_scores(self, episode: Episode) -> np.ndarray:  # pragma: no cover - the subclass's
        raise NotImplementedError

    def _check_fitted(self) -> object:  # pragma: no cover - the subclass's
        raise NotImplementedError

    def snippet_scores(self, episode: Episode, snippet_start: np.ndarray | None = None) -> np.ndarray:
        """Each snippet's score: the aggregate (default mean) of its reconstruction window's step scores.

        Args:
            episode: the episode.
            snippet_start: ``(S,)`` recorded-episode step of each snippet's first observation;
                default every start (stride 1), as a scan produces.

        Returns:
            ``(S,)`` float64. The window is observations ``s + C .. s + Δ - 1``, scored by the
            transitions into them (with C = 0 the snippet's first observation has no transition
            inside the snippet and is left out).
        """
        cfg = self.config
        starts = self.default_starts(episode) if snippet_start is None else np.asarray(snippet_start, dtype=np.int64)
        if starts.size == 0:
            return np.zeros(0)
        step = self.step_scores(episode)
        rel = starts - episode.first_step
        if rel.min() < 0 or rel.max() + cfg.snippet_len > episode.num_observations:
            raise ValueError(
                f"episode {episode.episode_id}: snippets do not fit in its {episode.num_observations} observations"
            )
        # Observation j is judged by transition j - 1: window observations a..b -> transitions a-1..b-1.
        first = max(cfg.context_len, 1)
        windows = np.lib.stride_tricks.sliding_window_view(step, cfg.snippet_len - first)  # (n - L + 1, L)
        return AGGREGATES[cfg.snippet_aggregate](windows[rel + first - 1], axis=1)

    def default_starts(self, episode: Episode) -> np.ndarray:
        """Every snippet start of an episode (stride 1), recorded-episode steps: ``(S,)`` int64."""
        S = episode.num_observations - self.config.snippet_len + 1
        return episode.first_step + np.arange(max(S, 0), dtype=np.int64)

    def decision_function(self, episode: Episode) -> np.ndarray:
        """Alias of :meth:`snippet_scores` with every start (PyOD naming)."""
        return self.snippet_scores(episode)

    def snippet_arrays(self, episodes: Sequence[Episode]) -> dict[str, list]:
        """Per-snippet arrays of many episodes, keyed as :func:`oodd_logs.evaluation.metrics.evaluate_arrays` takes them.

        ``evaluate_arrays(**model.snippet_arrays(eps), snippet_len=Δ, context_len=C)`` gives the
        peer's snippet metrics and per-step AUROC on the same footing as a scan's.
        """
        self._check_fitted()
        out: dict[str, list] = {
            k: [] for k in ("snippet_start", "flagged", "score", "observation_perturbed", "first_step", "episode_id")
        }
        for ep in episodes:
            starts = self.default_starts(ep)
            sc = self.snippet_scores(ep, starts)
            out["snippet_start"].append(starts)
            out["score"].append(sc)
            out["flagged"].append(sc > self.threshold_)
            out["observation_perturbed"].append(ep.observation_perturbed)
            out["first_step"].append(ep.first_step)
            out["episode_id"].append(ep.episode_id)
        return out

    def native_step_auroc(self, episodes: Sequence[Episode]) -> float:
        """The per-transition AUROC: each transition's score against its ``perturbed`` label."""
        scores = [self.step_scores(e) for e in episodes]
        labels = [np.asarray(e.perturbed, dtype=bool) for e in episodes]
        return auroc(np.concatenate(scores), np.concatenate(labels)) if scores else math.nan


def evaluate_peer(model: StepScorePeer, episodes: Sequence[Episode]) -> tuple[EvalReport, float]:
    """The metrics report of a fitted peer on labelled episodes, and its per-transition AUROC."""
    cfg = model.config
    report = evaluate_arrays(**model.snippet_arrays(episodes), snippet_len=cfg.snippet_len, context_len=cfg.context_len)
    return report, model.native_step_auroc(episodes)


def peer_events(model: StepScorePeer, episodes: Sequence[Episode]) -> EventReport:
    """Event metrics of a fitted peer on labelled episodes under the thesis's rule: every run of
    flagged snippets is one alarm, raised at the last step of its first flagged window."""
    from oodd_logs.detect.alarms import alarm_spans
    from oodd_logs.scan.results import EpisodeScan

    cfg = model.config
    arrays = model.snippet_arrays(episodes)
    scans = []
    for k, ep in enumerate(episodes):
        starts, flagged, score = arrays["snippet_start"][k], arrays["flagged"][k], arrays["score"][k]
        empty = np.zeros((len(starts), 0))
        es = EpisodeScan(
            episode_id=ep.episode_id, first_step=ep.first_step, observations=ep.observations, actions=ep.actions,
            log_times_ns=ep.log_times_ns, snippet_start=starts, errors=empty, verdicts=empty.astype(bool),
            scores=empty, flagged=flagged, score=score, observation_perturbed=ep.observation_perturbed,
        )
        es.spans = alarm_spans("any-detector", None, ep.episode_id, starts, flagged, score, cfg.snippet_len,
                               ep.first_step, ep.log_times_ns)
        scans.append(es)
    return event_report(scans, cfg.snippet_len, "any-detector")
