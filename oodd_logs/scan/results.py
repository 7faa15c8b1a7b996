"""What a scan produces: plain dataclasses of arrays, shared by scan, annotations, viewer, evaluate.

Step indices are positions in the recorded episode (``Episode.first_step`` already added).
A snippet starting at step ``s`` covers steps ``s .. s + snippet_len - 1``; its context window is
the first ``context_len`` of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Span", "EpisodeScan", "FileScan", "normalised_feature_errors", "span_attribution"]


@dataclass(frozen=True)
class Span:
    """One alarm: a run of flagged snippets merged into one interval of steps, with the moment
    the data first showed it.

    A snippet starting at step ``s`` covers steps ``s .. s + Δ - 1`` and can only be judged once
    step ``s + Δ - 1`` has been observed, so a span is *detected at* the last step of the window
    that raised it, never at its ``first_step`` (the *evidence start*).
    """

    episode_id: int
    first_step: int  #: evidence start: first step of the first contributing window
    last_step: int  #: last step of the last contributing window
    start_ns: int  #: log time of ``first_step``, ns
    end_ns: int  #: log time of ``last_step``, ns
    num_snippets: int  #: flagged snippets merged into the span
    peak_score: float  #: highest combined score inside the span (higher = more OOD)
    detected_at: int  #: last step of the window that raised the alarm: the earliest moment
    detected_at_ns: int  #: log time of ``detected_at``, ns
    detectors: tuple[str, ...] = ()  #: detectors that flagged at least one window of the span
    rule: str = "any-detector"  #: the decision rule that raised it
    #: ``(feature name, share)`` of every model input feature, largest share first; the shares sum
    #: to 1 (see :func:`span_attribution`); empty when the scan computed none
    attribution: tuple[tuple[str, float], ...] = ()

    def top_features(self, n: int = 2, min_share: float = 0.05) -> list[tuple[str, float]]:
        """The ``n`` leading features of :attr:`attribution` with at least ``min_share`` (the first always)."""
        return [(k, v) for i, (k, v) in enumerate(self.attribution[:n]) if i == 0 or v >= min_share]

    def driven_by(self, n: int = 2) -> str:
        """The leading features as text, e.g. ``pole angular velocity 71%, cart velocity 20%``."""
        return ", ".join(f"{k} {v:.0%}" for k, v in self.top_features(n))

    @property
    def evidence_start(self) -> int:
        return self.first_step

    @property
    def evidence_start_ns(self) -> int:
        return self.start_ns

    @property
    def length(self) -> int:
        return self.last_step - self.first_step + 1

    @property
    def duration_steps(self) -> int:
        return self.length

    @property
    def duration_s(self) -> float:
        """Log time from the evidence start to the span's last step, s."""
        return (self.end_ns - self.start_ns) / 1e9

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, keys in the documented order (``peak_score`` None where not finite)."""
        peak = float(self.peak_score)
        return {
            "episode_id": int(self.episode_id),
            "rule": self.rule,
            "detected_at": int(self.detected_at),
            "detected_at_ns": int(self.detected_at_ns),
            "evidence_start": int(self.first_step),
            "first_step": int(self.first_step),
            "last_step": int(self.last_step),
            "start_ns": int(self.start_ns),
            "end_ns": int(self.end_ns),
            "length": int(self.length),
            "duration_s": self.duration_s,
            "num_snippets": int(self.num_snippets),
            "peak_score": peak if math.isfinite(peak) else None,
            "detectors": list(self.detectors),
            "attribution": [{"name": k, "share": float(v)} for k, v in self.attribution],
        }


@dataclass
class EpisodeScan:
    """One scanned episode (or valid run of one).

    Attributes:
        episode_id: id within the file.
        first_step: step index of ``observations[0]``.
        observations: ``(n + 1, obs_dim)`` float, raw (unnormalised) observation features; a
            discrete observation is its integer value(s) as float.
        actions: ``(n, act_dim)`` float or None.
        log_times_ns: ``(n + 1,)`` int64.
        snippet_start: ``(S,)`` int64, first step of each snippet (recorded-episode index).
        errors: ``(S, M)`` float64, each detector's error (masked positions only).
        verdicts: ``(S, M)`` bool, each detector's OOD verdict.
        scores: ``(S, M)`` float64, each detector's score (higher = more OOD).
        flagged: ``(S,)`` bool, combined verdict (any detector).
        score: ``(S,)`` float64, combined score (max over detectors).
        spans: merged flagged spans.
        observation_perturbed: ``(n + 1,)`` bool ground truth if the log has it, else None.
        feature_errors: ``(S, len(FileScan.feature_names))`` float64, each model input feature's
            error divided by its nominal level (:func:`normalised_feature_errors`); NaN for
            action components, which the model takes as inputs and does not reconstruct. None
            when the scan did not compute them.
        region: ``(S, G)`` float32 region features of the snippets
            (:func:`~oodd_logs.detect.baseline.region_features`), which a CUSUM rule with a region
            baseline judges against; None where the model's rules have none.
    """

    episode_id: int
    first_step: int
    observations: np.ndarray
    actions: np.ndarray | None
    log_times_ns: np.ndarray
    snippet_start: np.ndarray
    errors: np.ndarray
    verdicts: np.ndarray
    scores: np.ndarray
    flagged: np.ndarray
    score: np.ndarray
    spans: list[Span] = field(default_factory=list)
    observation_perturbed: np.ndarray | None = None
    feature_errors: np.ndarray | None = None
    region: np.ndarray | None = None

    @property
    def num_snippets(self) -> int:
        return int(len(self.snippet_start))

    @property
    def steps(self) -> np.ndarray:
        """``(n + 1,)`` recorded-episode step index of each observation."""
        return np.arange(self.first_step, self.first_step + len(self.observations), dtype=np.int64)


@dataclass
class FileScan:
    """The scan of one log file.

    Attributes:
        path: the scanned log.
        snippet_len: Δ = C + R.
        context_len: C.
        detector_names: one per inference mask, e.g. ``"mask0"``.
        masks: ``(M, Δ)`` bool, 1 = masked.
        intervals: per detector, its OOD intervals on the error axis as ``(lo, hi)`` (``hi`` may be inf).
        thresholds: per detector, the error where its final (+inf) interval starts.
        threshold_method: ``"intervals"``, ``"mean_std"`` or ``"max"``.
        alarm_rule: the rule that made the spans: ``"cusum"`` or ``"any-detector"``.
        episodes: scanned episodes.
        unscanned: ``(episode_id, num_observations)`` of runs shorter than Δ.
        warnings: reader warnings (damage, salvage), each naming the file.
        observation_names: one name per observation component, e.g. ``["cart position", ...]``.
        action_names: same for actions.
        feature_names: the model's input features: the state variables, then the action
            components when the model takes actions (the column order of ``feature_errors``).
        artifact_sha256: hash of the artifact used.
        input_sha256: hash of the input log.
        damaged: the reader found damage (see the warnings).
        integrity: the reader's step counts (``lost_steps``, ``duplicate_steps``, ...;
            :meth:`oodd_logs.io.reader.ReadReport.integrity`).
    """

    path: str
    snippet_len: int
    context_len: int
    detector_names: list[str]
    masks: np.ndarray
    intervals: list[list[tuple[float, float]]]
    thresholds: list[float]
    threshold_method: str
    episodes: list[EpisodeScan] = field(default_factory=list)
    unscanned: list[tuple[int, int]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    observation_names: list[str] = field(default_factory=list)
    action_names: list[str] = field(default_factory=list)
    artifact_sha256: str = ""
    input_sha256: str = ""
    damaged: bool = False
    alarm_rule: str = "any-detector"
    #: the log carries ground truth (perturbation labels); without it every alarm reads as false
    has_ground_truth: bool = True
    integrity: dict[str, int] = field(default_factory=dict)
    feature_names: list[str] = field(default_factory=list)

    @property
    def spans(self) -> list[Span]:
        return [s for e in self.episodes for s in e.spans]


def normalised_feature_errors(variable_errors: np.ndarray, scale: np.ndarray, num_features: int) -> np.ndarray:
    """``(S, num_features)`` float64: each state variable's error ``(S, V)`` divided by its
    nominal level ``scale`` (``(V,)``, floored at 1e-12), NaN in the action columns after them."""
    v = np.asarray(variable_errors, dtype=np.float64)
    out = np.full((len(v), num_features), np.nan)
    out[:, : v.shape[1]] = v / np.maximum(np.asarray(scale, dtype=np.float64), 1e-12)
    return out


def span_attribution(
    names: list[str], feature_errors: np.ndarray, snippet_start: np.ndarray, flagged: np.ndarray,
    span: Span, snippet_len: int,
) -> tuple[tuple[str, float], ...]:
    """Each feature's share of a span: the mean normalised error of the span's flagged snippets
    (all its snippets when none is flagged, as a CUSUM alarm's may not be), divided by the sum
    over features; action components (NaN errors) get 0, and infinite errors share it all.
    Largest share first, ties in feature order; empty when every error is 0."""
    start = np.asarray(snippet_start, dtype=np.int64)
    inside = (start >= span.first_step) & (start + snippet_len - 1 <= span.last_step)
    sel = inside & np.asarray(flagged, dtype=bool)
    if not sel.any():
        sel = inside
    if not sel.any() or not names:
        return ()
    fe = np.asarray(feature_errors, dtype=np.float64)[sel]
    level = np.where(np.isnan(fe), 0.0, fe).mean(axis=0)
    if np.isinf(level).any():  # an error the model could not compute outweighs every finite one
        level = np.isinf(level).astype(np.float64)
    total = float(level.sum())
    if not total > 0:
        return ()
    shares = level / total
    order = np.argsort(-shares, kind="stable")
    return tuple((names[i], float(shares[i])) for i in order)
