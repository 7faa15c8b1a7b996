"""Alarms: the events a user reads, with the earliest moment the data showed them.

Two decision rules turn a scanned episode's per-snippet results into alarm events:

- ``any-detector`` (the thesis's rule): a snippet is OOD if any detector flags it; flagged
  windows that overlap or touch merge into one event.
- ``cusum``: a one-sided CUSUM on the log of the combined snippet score, ``S_t = max(0,
  S_{t-1} + log(score_t) - k)``, alarming once per excursion when ``S_t > h``. :class:`CusumRule`
  chooses ``k`` and ``h`` on nominal episodes to meet a false-alarm budget per hour. Where the
  nominal score depends on the region of the state space a window visits, the rule first divides
  each score by its region's nominal level (:class:`~oodd_logs.detect.baseline.RegionBaseline`).

A snippet starting at step ``s`` covers steps ``s .. s + Δ - 1``; its evidence exists once step
``s + Δ - 1`` has been observed, so an event is *detected at* the last step of the snippet that
raised it, never earlier. Its *evidence start* is the first step of the first window that
contributed to it. Events are :class:`~oodd_logs.scan.results.Span` objects, the one alarm type
the scan, the sidecar, the viewer and evaluation share.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oodd_logs.detect.baseline import RegionBaseline, log_scores
from oodd_logs.errors import ConfigError
from oodd_logs.scan.results import Span

__all__ = [
    "RULES", "alarm_groups", "events_any_detector", "onset_delay", "CusumRule", "cusum_path", "excursion_peaks",
    "step_seconds", "nominal_hours", "fit_cusum_rules", "alarm_spans", "MIN_BASELINE_R2", "calibration_allowance",
    "tail_fit", "tail_quantile", "tail_survival",
]

#: decision rules, in the order tables show them.
RULES = ("cusum", "any-detector")

#: scan strides a rule fitted on every snippet also gets its own threshold for: judging every
#: s-th snippet with s steps' worth of evidence each turns one high window into an excursion s
#: times as tall, so the stride-1 threshold would raise far more alarms than its budget
FITTED_STRIDES = (2, 3, 4, 5, 6, 8, 10, 12, 16)

#: a region baseline is kept only where it explains at least this share of the variance of
#: held-out nominal log scores; a weaker one lowers the threshold little, adds its own noise and
#: can discount a change that carries the trajectory into regions where the model errs more
MIN_BASELINE_R2 = 0.25


def calibration_allowance(alarms_per_hour: float, hours: float) -> int:
    """The most alarms a rule fitted to ``alarms_per_hour`` may raise on the ``hours`` of nominal
    operation it was fitted on: the budget's expected count there, rounded up (at least one, so
    that under an hour of data no single nominal outlier alone sets the threshold)."""
    return max(1, math.ceil(alarms_per_hour * hours - 1e-9))


def _fired(verdicts: np.ndarray | None, sel: np.ndarray, names: Sequence[str]) -> tuple[str, ...]:
    if verdicts is None or not len(names):
        return ()
    hit = np.asarray(verdicts, dtype=bool)[sel].any(axis=0)
    return tuple(n for n, h in zip(names, hit, strict=False) if h)


def _event(
    episode_id: int, rule: str, idx: np.ndarray, trigger: int, snippet_start: np.ndarray, score: np.ndarray,
    verdicts: np.ndarray | None, names: Sequence[str], snippet_len: int, first_step: int, log_times_ns: np.ndarray,
) -> Span:
    """The event made of windows ``idx``, raised by window ``trigger``."""
    starts = np.asarray(snippet_start)[idx]
    first = int(starts.min())
    last = int(starts.max()) + snippet_len - 1
    at = int(snippet_start[trigger]) + snippet_len - 1
    t = np.asarray(log_times_ns)
    return Span(
        episode_id=int(episode_id),
        first_step=first,
        last_step=last,
        start_ns=int(t[first - first_step]),
        end_ns=int(t[last - first_step]),
        num_snippets=int(idx.size),
        peak_score=float(np.max(np.asarray(score)[idx])),
        detected_at=at,
        detected_at_ns=int(t[at - first_step]),
        detectors=_fired(verdicts, idx, names),
        rule=rule,
    )


def alarm_groups(snippet_start: np.ndarray, flagged: np.ndarray, snippet_len: int) -> list[np.ndarray]:
    """The thesis rule's alarms as snippet indices: flagged windows that overlap or touch, one
    array per alarm, each in start order (its first entry is the window that raised it)."""
    start = np.asarray(snippet_start, dtype=np.int64)
    idx = np.flatnonzero(np.asarray(flagged, dtype=bool))
    if idx.size == 0:
        return []
    idx = idx[np.argsort(start[idx], kind="stable")]
    starts = start[idx]
    ends = starts + snippet_len - 1
    new = np.ones(idx.size, dtype=bool)
    new[1:] = starts[1:] > np.maximum.accumulate(ends)[:-1] + 1
    return np.split(idx, np.flatnonzero(new)[1:])


def onset_delay(
    snippet_start: np.ndarray, flagged: np.ndarray, snippet_len: int, onset: int | None
) -> int | None:
    """Steps from ``onset`` to the first flagged window's last step at or after it (0 = at the
    onset step); None without an onset or such a window.

    That is the ``detected_at`` of the first alarm raised at or after the onset; where an alarm
    raised before the onset runs on past it (a pre-onset alarm), the first of its windows to end
    at or after the onset counts, the evidence after the onset that keeps it raised.
    """
    if onset is None:
        return None
    end = np.asarray(snippet_start, dtype=np.int64) + snippet_len - 1
    hit = end[np.asarray(flagged, dtype=bool) & (end >= onset)]
    return int(hit.min()) - int(onset) if hit.size else None


def events_any_detector(
    episode_id: int,
    snippet_start: np.ndarray,
    flagged: np.ndarray,
    score: np.ndarray,
    snippet_len: int,
    first_step: int,
    log_times_ns: np.ndarray,
    verdicts: np.ndarray | None = None,
    detector_names: Sequence[str] = (),
) -> list[Span]:
    """The thesis rule's events: flagged windows that overlap or touch, merged into spans.

    Args:
        snippet_start: ``(S,)`` first step of each snippet.
        flagged: ``(S,)`` bool, any detector flagged the snippet.
        score: ``(S,)`` combined score.
        first_step: step index of ``log_times_ns[0]``.
        log_times_ns: ``(n + 1,)`` log time of every observation of the episode.
        verdicts: ``(S, M)`` per-detector verdicts, to name the detectors that fired.
    """
    return [
        _event(episode_id, "any-detector", sel, int(sel[0]), snippet_start, score, verdicts,
               detector_names, snippet_len, first_step, log_times_ns)
        for sel in alarm_groups(snippet_start, flagged, snippet_len)
    ]


def cusum_path(score: np.ndarray, k: float, weight: float = 1.0) -> np.ndarray:
    """``(S,)`` CUSUM statistic ``S_t = max(0, S_{t-1} + weight · (log(score_t) - k))``, ``S_{-1} = 0``.

    ``weight`` is the scan's stride over the stride the rule was fitted at: a scan that judges
    every fourth step adds four steps' worth of evidence per snippet.
    """
    x = weight * (log_scores(score) - k)
    # Lindley's recursion in closed form: S_t = C_t - min(0, min_{j <= t} C_j), C the running sum;
    # S_t is exactly 0 wherever C_t is a new minimum
    c = np.cumsum(x)
    return c - np.minimum(np.minimum.accumulate(c), 0.0) if c.size else c


def _excursions(path: np.ndarray) -> list[tuple[int, int]]:
    """``(first, last)`` index of each run where the CUSUM statistic is above 0."""
    pos = np.concatenate([[False], path > 0, [False]])
    d = np.diff(pos.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1).tolist(), (np.flatnonzero(d == -1) - 1).tolist(), strict=True))


def excursion_peaks(scores: Sequence[np.ndarray], k: float) -> np.ndarray:
    """Peak CUSUM value of every excursion above 0, over episodes (each starts at 0)."""
    peaks = []
    for s in scores:
        path = cusum_path(s, k)
        peaks.extend(float(path[a : b + 1].max()) for a, b in _excursions(path))
    return np.asarray(peaks, dtype=np.float64)


#: quantiles of the nominal log scores the reference value ``k`` is chosen among, with a few
#: values just below the design score's log: above the 0.99 quantile the excursions a short
#: calibration log holds become too few to place a threshold by
REFERENCE_QUANTILES = (0.95, 0.98, 0.99)

#: the largest tail shape a fit keeps: beyond it the peaks' mean excess is not finite
MAX_TAIL_SHAPE = 0.9
#: standard errors the shape estimate is lowered by: a tail is taken as heavier than
#: exponential only where its peaks say so
TAIL_SHAPE_MARGIN = 1.0


def tail_fit(excess: np.ndarray) -> tuple[float, float]:
    """``(ξ, σ)`` of a generalized Pareto distribution fitted to excesses over a threshold, by
    probability-weighted moments, with ``ξ`` held to ``[0, MAX_TAIL_SHAPE]``: never lighter than
    the exponential tail a CUSUM's excursions have where nominal windows are alike, heavier where
    a rare kind of nominal window (a wall contact, say) makes its own excursions."""
    y = np.sort(np.asarray(excess, dtype=np.float64))
    if y.size == 0:
        return 0.0, 0.0
    a0 = float(y.mean())
    a1 = float(np.mean((1.0 - (np.arange(1, y.size + 1) - 0.35) / y.size) * y))
    d = a0 - 2.0 * a1
    if y.size < 3 or a0 <= 0 or d <= 0:
        return 0.0, a0
    xi = 2.0 - a0 / d
    k = -min(max(xi, 0.0), 0.45)  # the estimate's standard error, in Hosking and Wallis's k = -ξ
    se = math.sqrt((1 - k) * (2 - k) ** 2 * (1 - k + 2 * k * k) / ((1 - 2 * k) * (3 - 2 * k) * y.size))
    shape = float(np.clip(xi - TAIL_SHAPE_MARGIN * se, 0.0, MAX_TAIL_SHAPE))
    # the scale for the clipped shape, from the mean excess σ / (1 - ξ)
    return shape, a0 * (1.0 - shape)


def tail_quantile(ratio: float, shape: float, scale: float) -> float:
    """Excess over the threshold that a ``1 / ratio`` share of the excursions pass."""
    if shape < 1e-9:
        return scale * math.log(ratio)
    return scale / shape * (ratio**shape - 1.0)


def tail_survival(excess: float, shape: float, scale: float) -> float:
    """Share of the excursions over the threshold that pass it by more than ``excess``."""
    if shape < 1e-9:
        return math.exp(-excess / scale)
    return (1.0 + shape * excess / scale) ** (-1.0 / shape)


@dataclass
class CusumRule:
    """One-sided CUSUM on the log combined score, fitted to a false-alarm budget.

    ``fit`` tries reference values ``k`` (quantiles of the nominal log scores below
    ``log(design_score)``); for each, the excursions of the statistic on the nominal episodes are
    counted and the tail of their peaks above the ``tail_peaks``-th largest is modelled as
    generalized Pareto (:func:`tail_fit`: exponential, as a CUSUM's excursion maxima are where
    nominal windows are alike, or heavier, where rare nominal events make excursions of their
    own), which gives the threshold ``h`` whose expected alarms per hour equal the budget even
    where the calibration data cover far less than an hour. ``h`` is never below the level at
    which the calibration episodes themselves would raise more alarms than the budget's expected
    count over their hours, rounded up (:func:`calibration_allowance`). A budget is a ceiling, so
    ``h`` is then raised to the ``confidence`` quantile of the thresholds the same fit gives on
    bootstrap resamples of the calibration episodes: where a handful of excursions set ``h``, as
    at a large ``k``, it moves up with their uncertainty, and a ``k`` that too many resamples
    cannot fit at all is not tried. The ``k`` kept is the one with the shortest predicted delay
    ``h / (log(design_score) - k)`` for windows whose score stays at ``design_score``.

    Args:
        alarms_per_hour: the false-alarm budget per hour of nominal operation.
        design_score: combined score of the change the rule is tuned to catch fastest (a score
            of 1 is a detector's threshold; 4 is an error four times past it).
        tail_peaks: excursion peaks the tail is fitted on (at least 5).
        confidence: quantile of the resampled thresholds ``h`` is raised to (0: the tail model's
            point estimate, as rules fitted before the bound have).
        resamples, seed: size and seed of the episode bootstrap.

    Attributes:
        k_, h_: the fitted reference value and decision threshold.
        stride_: stride of the calibration snippets (scans at another stride are re-weighted).
        calibration_hours_: hours of nominal operation the rule was fitted on.
        calibration_alarms_: alarms the fitted rule raises on those episodes.
        calibration_excursions_: excursions of the statistic above 0 on those episodes at ``k_``,
            the peaks the threshold's tail model was fitted on (None in rules stored before it was kept).
        tail_h_: the threshold the tail model alone gave; ``h_`` is above it where the calibration
            episodes would otherwise raise more alarms than the budget allows them.
        point_h_: the threshold before the confidence bound (the tail model's, or the floor's
            above it); ``h_`` is above it where the bound raised it (NaN in rules stored before it).
        tail_shape_: the shape ``ξ`` of the fitted tail (0: exponential; NaN where not modelled).
        expected_per_hour_: false alarms per hour the tail model predicts at ``h_``, below the
            budget where the confidence bound raised ``h_`` (NaN where the calibration episodes had
            too few excursions to model the tail).
        predicted_delay_: snippets from the change to the alarm at ``design_score``.
        h_by_stride_: the threshold for scans at another stride (:data:`FITTED_STRIDES`), fitted
            to the same budget on every offset of the calibration snippets taken at that stride.
        baseline_: the region baseline the scores are divided by before the CUSUM, or None where
            the calibration data showed none worth applying (:data:`MIN_BASELINE_R2`).
        baseline_r2_: the held-out R² of the region baseline the fit tried (NaN if it tried none).
    """

    alarms_per_hour: float = 1.0
    design_score: float = 4.0
    tail_peaks: int = 30
    confidence: float = 0.9
    resamples: int = 200
    seed: int = 0
    k_: float = field(default=math.nan, init=False)
    h_: float = field(default=math.nan, init=False)
    stride_: int = field(default=1, init=False)
    calibration_hours_: float = field(default=math.nan, init=False)
    calibration_alarms_: int = field(default=0, init=False)
    calibration_excursions_: int | None = field(default=None, init=False)
    tail_h_: float = field(default=math.nan, init=False)
    point_h_: float = field(default=math.nan, init=False)
    tail_shape_: float = field(default=math.nan, init=False)
    expected_per_hour_: float = field(default=math.nan, init=False)
    predicted_delay_: float = field(default=math.nan, init=False)
    h_by_stride_: dict[int, float] = field(default_factory=dict, init=False)
    baseline_: RegionBaseline | None = field(default=None, init=False, repr=False)
    baseline_r2_: float = field(default=math.nan, init=False)

    def _check_params(self) -> None:
        if not (math.isfinite(self.alarms_per_hour) and self.alarms_per_hour > 0):
            raise ConfigError(f"alarms per hour must be > 0, got {self.alarms_per_hour}")
        if not (math.isfinite(self.design_score) and self.design_score > 0):
            raise ConfigError(f"the CUSUM design score must be > 0, got {self.design_score}")
        if int(self.tail_peaks) < 5:
            raise ConfigError(f"the CUSUM tail needs at least 5 peaks, got {self.tail_peaks}")
        if not (0 <= self.confidence < 1) or (self.confidence > 0 and int(self.resamples) < 10):
            raise ConfigError(f"the CUSUM threshold's confidence must be in [0, 1) with at least 10 resamples, "
                              f"got {self.confidence} with {self.resamples}")

    def _tail(self, peaks: np.ndarray, hours: float) -> tuple[np.ndarray, float, float, float, float]:
        """``(largest peaks in descending order, u, ξ, σ, excursions per hour reaching u)``: the
        generalized Pareto model of the peaks above the ``tail_peaks``-th largest, ``u``."""
        m = max(int(self.tail_peaks), calibration_allowance(self.alarms_per_hour, hours) + 1)
        p = np.asarray(peaks, dtype=np.float64)
        # only the largest peaks enter: the tail's and the floor's
        p = np.sort(np.partition(p, p.size - m)[p.size - m :] if p.size > m else p)[::-1]
        n_u = min(int(self.tail_peaks), len(p))
        u = float(p[n_u - 1])
        shape, scale = tail_fit(p[: n_u - 1] - u)
        if scale <= 0:
            scale = max(abs(u), 1e-3) * 0.1
        # the upper 90% confidence bound of the scale: a budget is a ceiling, so the threshold
        # errs high where few peaks pin the tail down
        scale *= 1.0 + 1.2816 / math.sqrt(max(n_u - 1, 1))
        return p, u, shape, scale, n_u / hours

    @staticmethod
    def _rate(tail: tuple[np.ndarray, float, float, float, float], h: float, hours: float) -> float:
        """Alarms per hour the tail model predicts at threshold ``h``."""
        p, u, shape, scale, rate_u = tail
        return rate_u * tail_survival(h - u, shape, scale) if h > u else float((p > h).sum() / hours)

    def _threshold(self, peaks: np.ndarray, hours: float) -> tuple[float, float, float, float]:
        """``(h, expected alarms per hour at h, the h of the tail model alone, the tail's shape ξ)``
        for these excursion peaks."""
        return self._threshold_of(self._tail(peaks, hours), hours)

    def _threshold_of(self, tail: tuple[np.ndarray, float, float, float, float], hours: float,
                      ) -> tuple[float, float, float, float]:
        """:meth:`_threshold` from the peaks' fitted :meth:`_tail`."""
        p, u, shape, scale, rate_u = tail
        h = u + tail_quantile(rate_u / self.alarms_per_hour, shape, scale) if rate_u > self.alarms_per_hour else u
        h = tail_h = max(h, 1e-9)
        # the floor: the fitted rule's own calibration episodes raise no more alarms than the
        # budget allows over their hours; a tail model that says otherwise is too light there
        allowed = calibration_allowance(self.alarms_per_hour, hours)
        if len(p) > allowed and p[allowed] > h:
            h = float(p[allowed])
        return h, self._rate(tail, h, hours), tail_h, shape

    def _bounded_threshold(
        self, per_episode: Sequence[np.ndarray], episode_hours: np.ndarray, resamples: np.ndarray,
    ) -> tuple[float, float, float, float, float] | None:
        """:meth:`_threshold` on the pooled peaks of every episode with ``h`` raised to the
        ``confidence`` quantile of the thresholds fitted on episode resamples (``resamples``:
        ``(B, n)`` episode indices), and last the point estimate of ``h`` below that bound; None
        with fewer than 5 peaks, or where more than a ``1 - confidence`` share of the resamples
        have fewer."""
        pooled = np.concatenate(per_episode) if len(per_episode) else np.zeros(0)
        if pooled.size < 5:
            return None
        hours = float(episode_hours.sum())
        tail = self._tail(pooled, hours)
        h, expected, tail_h, shape = self._threshold_of(tail, hours)
        if not len(resamples):  # the bound is off
            return h, expected, tail_h, shape, h
        counts = np.array([len(x) for x in per_episode])
        boot = [
            self._threshold(np.concatenate([per_episode[i] for i in pick]), float(episode_hours[pick].sum()))[0]
            if counts[pick].sum() >= 5 else math.inf  # too few peaks to model: no bound from this resample
            for pick in resamples
        ]
        bound = float(np.quantile(np.asarray(boot), self.confidence, method="higher"))
        if not math.isfinite(bound):  # too few peaks for the bound: this k cannot keep the budget
            return None
        if bound <= h:
            return h, expected, tail_h, shape, h
        return bound, self._rate(tail, bound, hours), tail_h, shape, h

    def fit(
        self, scores: Sequence[np.ndarray], hours: float, stride: int = 1, features: Sequence[np.ndarray] | None = None,
        *, reference_quantile: float | None = None, baseline_windows: int | None = None,
    ) -> CusumRule:
        """Fit on the combined scores of nominal episodes.

        Args:
            scores: per episode, ``(S_i,)`` combined snippet scores in snippet order.
            hours: hours of nominal operation those episodes cover.
            stride: steps between the snippets' starts.
            features: per episode, ``(S_i, G)`` region features of the same snippets
                (:func:`~oodd_logs.detect.baseline.region_features`): the rule then tries a region
                baseline and keeps it where it explains the held-out nominal scores.
            reference_quantile: fit ``h`` for the reference value ``k`` at this quantile of the
                nominal log scores instead of choosing ``k`` by the design score (to measure how
                the budget and the delay move with ``k``).
            baseline_windows: nominal windows the region baseline keeps (its ``max_reference``;
                default its own), to measure how finely it needs to resolve thin regions.
        """
        self._check_params()
        if reference_quantile is not None and not 0 < reference_quantile < 1:
            raise ConfigError(f"the CUSUM reference quantile must be in (0, 1), got {reference_quantile}")
        self.baseline_, self.baseline_r2_ = None, math.nan
        if features is not None:
            kept = [(np.asarray(s, dtype=np.float64), f) for s, f in zip(scores, features, strict=True) if len(s)]
            base = RegionBaseline() if baseline_windows is None else RegionBaseline(max_reference=int(baseline_windows))
            if len(kept) >= 2 and sum(len(s) for s, _ in kept) >= 2 * base.neighbours:  # what its fit needs
                base.fit([f for _, f in kept], [s for s, _ in kept])
                self.baseline_r2_ = base.r2_
                if base.r2_ >= MIN_BASELINE_R2:
                    self.baseline_ = base
                    scores = base.held_out_  # each episode judged against the others' regions
        scores = [np.asarray(s, dtype=np.float64) for s in scores if len(s)]
        if not scores or not (hours > 0):
            raise ConfigError("the alarm budget needs nominal episodes with at least one snippet to fit on")
        x = np.concatenate([log_scores(s) for s in scores])
        top = math.log(self.design_score)
        grid = sorted({float(q) for q in np.quantile(x, REFERENCE_QUANTILES) if q < top})
        grid += [top - d for d in (0.5, 0.25, 0.1) if top - d > x.min()]
        if reference_quantile is not None:
            grid = [float(np.quantile(x, reference_quantile))]
        episode_hours, resamples = self._resampling(scores, hours)
        best = None
        for k in sorted(set(grid)):
            fitted = self._bounded_threshold([excursion_peaks([s], k) for s in scores], episode_hours, resamples)
            if fitted is None:
                continue
            h, expected, tail_h, shape, point_h = fitted
            delay = h / (top - k) if top > k else math.inf
            if best is None or delay < best[2]:
                best = (k, h, delay, expected, tail_h, shape, point_h)
        if best is None:  # too few excursions to model a tail: half again above the largest one seen
            k = grid[0] if reference_quantile is not None else float(np.quantile(x, 0.5))
            peaks = excursion_peaks(scores, k)
            h = float(peaks.max()) * 1.5 if len(peaks) else 1.0
            best = (k, h, h / max(top - k, 1e-9), math.nan, h, math.nan, h)
        (self.k_, self.h_, self.predicted_delay_, self.expected_per_hour_, self.tail_h_, self.tail_shape_,
         self.point_h_) = (float(v) for v in best)
        self.stride_ = int(stride)
        self.calibration_hours_ = float(hours)
        peaks = excursion_peaks(scores, self.k_)
        self.calibration_alarms_ = int((peaks > self.h_).sum())
        self.calibration_excursions_ = int(len(peaks))
        self.h_by_stride_ = self._fit_strides(scores, episode_hours, resamples) if self.stride_ == 1 else {}
        return self

    def _resampling(self, scores: Sequence[np.ndarray], hours: float) -> tuple[np.ndarray, np.ndarray]:
        """Each episode's share of ``hours`` (by its snippets) and the ``(resamples, n)`` episode
        indices of the bootstrap behind the threshold's confidence bound (none where it is off)."""
        n = np.array([len(s) for s in scores], dtype=np.float64)
        episode_hours = hours * n / n.sum()
        if self.confidence <= 0:
            return episode_hours, np.zeros((0, len(scores)), dtype=np.int64)
        rng = np.random.default_rng(self.seed)
        return episode_hours, rng.integers(0, len(scores), size=(int(self.resamples), len(scores)))

    def _fit_strides(self, scores: Sequence[np.ndarray], episode_hours: np.ndarray,
                     resamples: np.ndarray) -> dict[int, float]:
        """``h`` per scan stride ``s``: the snippets at each of the ``s`` offsets are one pass over
        the calibration hours, judged with ``s`` steps' evidence each, as a scan at ``s`` judges them."""
        out = {}
        for s in FITTED_STRIDES:
            per_episode = []
            for sc in scores:
                peaks = []
                for o in range(min(s, len(sc))):
                    path = cusum_path(sc[o::s], self.k_, float(s))
                    peaks.extend(float(path[a : b + 1].max()) for a, b in _excursions(path))
                per_episode.append(np.asarray(peaks, dtype=np.float64))
            fitted = self._bounded_threshold(per_episode, episode_hours * s, resamples)
            if fitted is not None:
                out[s] = float(fitted[0])
            else:
                peaks = np.concatenate(per_episode)
                out[s] = max(float(peaks.max()) * 1.5 if peaks.size else self.h_ * s, self.h_)
        return out

    def threshold(self, stride: int | None = None) -> float:
        """The decision threshold for a scan at ``stride``: its own where fitted, else the nearest
        fitted stride below it (``h_`` at the calibration stride)."""
        self._check_fitted()
        s = int(stride or self.stride_)
        below = [k for k in self.h_by_stride_ if k <= s]
        return self.h_by_stride_[max(below)] if below and s != self.stride_ else self.h_

    def _check_fitted(self) -> None:
        if not math.isfinite(self.h_):
            raise ConfigError("the CUSUM rule is not fitted")

    def alarm_score(self, score: np.ndarray, features: np.ndarray | None = None, stride: int | None = None) -> np.ndarray:
        """The scores the CUSUM accumulates: one episode's combined scores over their region's
        baseline where the rule has one (then ``features``, the snippets' region features, are
        needed), looked up every :data:`~oodd_logs.detect.baseline.LOOKUP_STEPS` steps."""
        from oodd_logs.detect.baseline import LOOKUP_STEPS

        if self.baseline_ is None:
            return np.asarray(score, dtype=np.float64)
        if features is None:
            raise ConfigError("this CUSUM rule judges each snippet against its state region; "
                              "it needs the snippets' region features")
        return self.baseline_.adjust(score, features, every=max(1, LOOKUP_STEPS // int(stride or self.stride_)))

    def statistic(self, score: np.ndarray, stride: int | None = None, features: np.ndarray | None = None) -> np.ndarray:
        """``(S,)`` CUSUM statistic of one episode's combined scores at the scan's ``stride``
        (``features``: the snippets' region features, for a rule with a region baseline)."""
        self._check_fitted()
        weight = (stride or self.stride_) / self.stride_
        return cusum_path(self.alarm_score(score, features, stride), self.k_, weight)

    def events(
        self,
        episode_id: int,
        snippet_start: np.ndarray,
        score: np.ndarray,
        snippet_len: int,
        first_step: int,
        log_times_ns: np.ndarray,
        *,
        stride: int | None = None,
        verdicts: np.ndarray | None = None,
        detector_names: Sequence[str] = (),
        features: np.ndarray | None = None,
    ) -> list[Span]:
        """The alarms of one episode: one per excursion whose statistic passes ``h_``.

        An event's windows are those of its excursion from where the statistic left 0 to where it
        returned; it is detected at the first window past ``h_``. ``features``: the snippets'
        region features, needed by a rule with a region baseline.
        """
        path = self.statistic(score, stride, features)
        h = self.threshold(stride)
        out = []
        for a, b in _excursions(path):
            over = np.flatnonzero(path[a : b + 1] > h)
            if over.size == 0:
                continue
            idx = np.arange(a, b + 1)
            out.append(_event(episode_id, "cusum", idx, a + int(over[0]), snippet_start, score, verdicts,
                              detector_names, snippet_len, first_step, log_times_ns))
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain types only: safe inside a ``weights_only`` checkpoint."""
        self._check_fitted()
        return {
            "kind": "cusum",
            "alarms_per_hour": float(self.alarms_per_hour),
            "design_score": float(self.design_score),
            "tail_peaks": int(self.tail_peaks),
            "confidence": float(self.confidence),
            "resamples": int(self.resamples),
            "seed": int(self.seed),
            "k": self.k_,
            "h": self.h_,
            "stride": self.stride_,
            "calibration_hours": self.calibration_hours_,
            "calibration_alarms": self.calibration_alarms_,
            "calibration_excursions": self.calibration_excursions_,
            "tail_h": None if math.isnan(self.tail_h_) else self.tail_h_,
            "point_h": None if math.isnan(self.point_h_) else self.point_h_,
            "tail_shape": None if math.isnan(self.tail_shape_) else self.tail_shape_,
            # None where the tail was not modelled: stored artifacts hold no NaN
            "expected_per_hour": None if math.isnan(self.expected_per_hour_) else self.expected_per_hour_,
            "predicted_delay": self.predicted_delay_,
            "h_by_stride": [[int(k), float(v)] for k, v in sorted(self.h_by_stride_.items())],
            "baseline": None if self.baseline_ is None else self.baseline_.to_dict(),
            "baseline_r2": None if math.isnan(self.baseline_r2_) else self.baseline_r2_,
        }

    def summary(self) -> dict[str, Any]:
        """:meth:`to_dict` with the region baseline as its figures (held-out R², weight, windows
        kept) instead of its arrays: what reports and ``--json`` show."""
        d = self.to_dict()
        d["baseline"] = None if self.baseline_ is None else self.baseline_.summary()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CusumRule:
        """Inverse of :meth:`to_dict`; raises ``ValueError`` on values that cannot be a fitted rule."""
        if d.get("kind") != "cusum":
            raise ValueError(f"not a CUSUM rule: kind {d.get('kind')!r}")
        # rules stored before the threshold had a confidence bound hold the point estimate
        rule = cls(float(d["alarms_per_hour"]), float(d["design_score"]), int(d["tail_peaks"]),
                   float(d.get("confidence", 0.0)), int(d.get("resamples", 200)), int(d.get("seed", 0)))
        rule.k_, rule.h_ = float(d["k"]), float(d["h"])
        rule.stride_ = int(d["stride"])
        rule.calibration_hours_ = float(d["calibration_hours"])
        rule.calibration_alarms_ = int(d["calibration_alarms"])
        n_exc = d.get("calibration_excursions")  # none in rules fitted before it
        rule.calibration_excursions_ = None if n_exc is None else int(n_exc)
        rule.tail_h_ = math.nan if d.get("tail_h") is None else float(d["tail_h"])  # none in rules fitted before it
        rule.tail_shape_ = math.nan if d.get("tail_shape") is None else float(d["tail_shape"])  # nor this
        rule.point_h_ = math.nan if d.get("point_h") is None else float(d["point_h"])  # nor this
        rule.expected_per_hour_ = math.nan if d["expected_per_hour"] is None else float(d["expected_per_hour"])
        rule.predicted_delay_ = float(d["predicted_delay"])
        rule.h_by_stride_ = {int(k): float(v) for k, v in d.get("h_by_stride", [])}  # none in rules fitted before it
        if d.get("baseline") is not None:
            rule.baseline_ = RegionBaseline.from_dict(d["baseline"])
        rule.baseline_r2_ = math.nan if d.get("baseline_r2") is None else float(d["baseline_r2"])
        if not (math.isfinite(rule.k_) and math.isfinite(rule.h_) and rule.h_ > 0 and rule.stride_ >= 1
                and all(k >= 1 and math.isfinite(v) and v > 0 for k, v in rule.h_by_stride_.items())):
            raise ValueError(f"CUSUM rule with k={rule.k_}, h={rule.h_}, stride={rule.stride_}")
        return rule


def step_seconds(log_times_ns: np.ndarray) -> float:
    """An episode's median step time, s (0 for a single observation)."""
    t = np.asarray(log_times_ns, dtype=np.int64)
    return float(np.median(np.diff(t))) / 1e9 if t.size > 1 else 0.0


def nominal_hours(log_times_ns: Sequence[np.ndarray]) -> float:
    """Hours of operation the episodes cover: each episode's observations times its median step."""
    return sum(len(t) * step_seconds(t) for t in log_times_ns) / 3600


def fit_cusum_rules(
    scores: dict[str, Sequence[np.ndarray]],
    hours: float,
    *,
    alarms_per_hour: float,
    design_score: float,
    confidence: float,
    stride: int = 1,
    features: Sequence[np.ndarray] | None = None,
) -> dict[str, CusumRule]:
    """One fitted :class:`CusumRule` per threshold method, from each method's combined scores of
    the same nominal calibration episodes (``scores[method]``: one ``(S_i,)`` array per episode;
    ``features``: their snippets' region features, to try a region baseline)."""
    return {
        method: CusumRule(alarms_per_hour=alarms_per_hour, design_score=design_score, confidence=confidence).fit(
            s, hours, stride, features)
        for method, s in scores.items()
    }


def alarm_spans(
    rule: str,
    cusum: CusumRule | None,
    episode_id: int,
    snippet_start: np.ndarray,
    flagged: np.ndarray,
    score: np.ndarray,
    snippet_len: int,
    first_step: int,
    log_times_ns: np.ndarray,
    *,
    stride: int = 1,
    verdicts: np.ndarray | None = None,
    detector_names: Sequence[str] = (),
    features: np.ndarray | None = None,
) -> list[Span]:
    """The alarms of one judged episode under ``rule`` (``cusum`` needs its fitted ``cusum``, and
    ``features``, the snippets' region features, where that rule has a region baseline)."""
    if rule == "any-detector":
        return events_any_detector(episode_id, snippet_start, flagged, score, snippet_len, first_step,
                                   log_times_ns, verdicts, detector_names)
    if rule != "cusum":
        raise ConfigError(f"unknown alarm rule {rule!r}; use {' or '.join(RULES)}")
    if cusum is None:
        raise ConfigError("the model has no fitted CUSUM alarm rule; refit it or use --alarm-rule any-detector")
    return cusum.events(episode_id, snippet_start, score, snippet_len, first_step, log_times_ns,
                        stride=stride, verdicts=verdicts, detector_names=detector_names, features=features)
