"""Detectors: turn one inference mask's validation errors into OOD intervals on the error axis.

One detector per inference mask (thesis 3.2.3). Each follows the scikit-learn / PyOD contract:
``__init__`` stores hyperparameters only, :meth:`fit` takes the ``(n,)`` validation errors of that
mask and returns ``self``, learned state ends in ``_``, :meth:`decision_function` gives one score
per error (higher = more OOD) and :meth:`predict` one bool verdict (True = OOD).

* :class:`IntervalDetector` is the thesis's method: low-density regions of the validation error
  distribution (density score of Algorithm 1, intervals of Algorithm 2), always ending with an
  interval that reaches ``+inf``.
* :class:`MeanStdDetector` (``mu + k * sigma``) and :class:`MaxDetector` (``c * max``) are the
  baselines the thesis argues against, with the same interface so ``scan --threshold`` can switch.

An error that is not finite (the model could not compute it) is OOD for every detector and scores
``+inf``, so no input or damaged model can pass as normal by producing NaN.

Intervals are half-open, ``lo <= error < hi``: an interval built from a run of sorted validation
errors ``e_a .. e_b`` is ``[e_a, e_{b+1})``, so on the fitting errors exactly the run is flagged and
the flagged share equals ``rate`` (less the runs that formed no interval).

Everything here is plain numpy; :meth:`to_dict` / :func:`detector_from_dict` use plain floats,
lists and strings (``inf`` included) so detectors live inside a ``torch.save`` artifact that loads
with ``weights_only=True``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from oodd_logs.errors import ConfigError

__all__ = [
    "IntervalDetector",
    "MeanStdDetector",
    "MaxDetector",
    "METHODS",
    "density_scores",
    "find_intervals",
    "check_intervals",
    "detector_from_dict",
    "combine",
    "combined_score",
]

#: Threshold method names, as used by ``fit`` / ``scan --threshold`` and the artifact.
METHODS = ("intervals", "mean_std", "max")

#: Upper bound on elements of one ``(k-block, n)`` broadcast in :func:`density_scores`; about
#: 16 MiB per float64 temporary, small enough for the cache-unfriendly gathers to stay fast.
_BLOCK_ELEMENTS = 1 << 21


def _as_errors(errors: Any, what: str = "errors") -> np.ndarray:
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim != 1:
        raise ValueError(f"{what} must be a 1-d array (n,), got shape {e.shape}")
    return e


def _check_fit_errors(errors: Any) -> np.ndarray:
    e = _as_errors(errors)
    if len(e) < 2:
        raise ValueError(f"need at least 2 validation errors to fit a detector, got {len(e)}")
    if not np.all(np.isfinite(e)):
        raise ValueError(f"validation errors must be finite ({int(np.sum(~np.isfinite(e)))} are not)")
    return e


def _score(errors: np.ndarray, threshold: float) -> np.ndarray:
    """``errors / threshold``: monotone in the error, 1 at the threshold, comparable across masks.

    Dividing (rather than subtracting) makes detectors with different error scales comparable, so
    the max over detectors is a meaningful combined score. A zero threshold (every validation error
    was 0) is replaced by the smallest positive float: any positive error then scores huge.
    """
    return errors / max(threshold, np.finfo(np.float64).tiny)


# --------------------------------------------------------------------------------------------
# Algorithm 1: density score
# --------------------------------------------------------------------------------------------


def density_scores(sorted_errors: np.ndarray, max_win: int) -> np.ndarray:
    """Low-density score of each sorted error (thesis Algorithm 1). High score = low density.

    For each ``k = 1..max_win`` and each index ``i`` the window is ``[lo, hi] = [max(i - k, 0),
    min(i + k, n - 1)]`` and its value is the mean gap between consecutive errors in it,
    ``(e_hi - e_lo) / (hi - lo)``; the score is the mean of the values over all ``k``.

    Windows are clipped at the ends rather than shifted: at the ends only one side exists, and
    the mean gap of the one-sided window is still a density estimate of that side.

    Vectorised over ``i`` and over blocks of ``k`` (a ``(k-block, n)`` broadcast), so the cost is
    ``n * max_win`` element operations with ``max_win / block`` numpy calls.

    Args:
        sorted_errors: ``(n,)`` ascending errors, ``n >= 2``.
        max_win: largest half-window ``k``, ``>= 1``.

    Returns:
        ``(n,)`` float64 score, in error units per rank.
    """
    e = np.asarray(sorted_errors, dtype=np.float64)
    n = len(e)
    if n < 2:
        raise ValueError(f"need at least 2 errors, got {n}")
    max_win = int(max_win)
    if max_win < 1:
        raise ValueError(f"max_win must be >= 1, got {max_win}")
    idx = np.arange(n, dtype=np.int64)[None, :]  # (1, n)
    total = np.zeros(n, dtype=np.float64)
    block = max(1, _BLOCK_ELEMENTS // n)
    for k0 in range(1, max_win + 1, block):
        ks = np.arange(k0, min(k0 + block, max_win + 1), dtype=np.int64)[:, None]  # (b, 1)
        lo = np.maximum(idx - ks, 0)  # (b, n)
        hi = np.minimum(idx + ks, n - 1)  # (b, n)
        # hi - lo >= 1 for n >= 2 and k >= 1, so no division by zero.
        total += ((e[hi] - e[lo]) / (hi - lo)).sum(axis=0)
    return total / max_win


# --------------------------------------------------------------------------------------------
# Algorithm 2: intervals
# --------------------------------------------------------------------------------------------


def _runs(indices: np.ndarray) -> list[tuple[int, int]]:
    """Runs of consecutive integers in a sorted index array, as ``(first, last)`` pairs."""
    if len(indices) == 0:
        return []
    breaks = np.flatnonzero(np.diff(indices) != 1)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [len(indices) - 1]])
    return [(int(indices[s]), int(indices[t])) for s, t in zip(starts, ends, strict=True)]


def find_intervals(sorted_errors: np.ndarray, ood_index: np.ndarray, min_dist: float) -> list[tuple[float, float]]:
    """OOD intervals from the low-density errors (the intent of thesis Algorithm 2).

    Runs of consecutive sorted indices ``a..b`` among the OOD errors become intervals:

    * a run reaching the largest error (``b = n - 1``) becomes ``[e_a, +inf)``;
    * a run starting at index 0 becomes ``(-inf, e_{b+1})``. Closing it at ``e_b`` would flag the same; both flag
      exactly ``e_0..e_b`` among the fitting errors, and ending at the next in-distribution error
      treats the empty gap after the run the same way a middle run's interval does;
    * any other run of two or more becomes ``[e_a, e_{b+1})``, reaching up to the next
      in-distribution error, as in the thesis;
    * a lone OOD error away from both ends forms no interval: one sparse point is not a region
      (the thesis's pseudocode skips single-element runs the same way).

    Touching or overlapping intervals (possible with tied errors) are merged. Intervals narrower
    than ``min_dist`` are dropped, except the final ``+inf`` one. There is **always** a final
    interval reaching ``+inf``: when no run reaches the largest error it starts just above the
    largest validation error (``nextafter(e_max, inf)``), so anything above all validation errors is
    OOD but the largest validation error itself is not flagged for being the largest.

    Args:
        sorted_errors: ``(n,)`` ascending errors.
        ood_index: indices into ``sorted_errors`` of the low-density errors, any order.
        min_dist: minimum width of a finite interval, error units.

    Returns:
        Sorted, disjoint ``(lo, hi)`` pairs of Python floats; the last has ``hi = inf``.
    """
    e = np.asarray(sorted_errors, dtype=np.float64)
    n = len(e)
    intervals: list[tuple[float, float]] = []
    for a, b in _runs(np.unique(np.asarray(ood_index, dtype=np.int64))):
        if b == n - 1:
            intervals.append((float(e[a]), math.inf))
        elif a == 0:
            intervals.append((-math.inf, float(e[b + 1])))
        elif a < b:
            intervals.append((float(e[a]), float(e[b + 1])))
    if not intervals or intervals[-1][1] != math.inf:
        intervals.append((float(np.nextafter(e[-1], math.inf)), math.inf))

    merged: list[tuple[float, float]] = []
    for lo, hi in intervals:  # already sorted by lo: runs are visited in index order
        if merged and lo <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], hi))
        else:
            merged.append((lo, hi))
    # The min_dist filter runs after merging so it judges the regions a user will see.
    return [(lo, hi) for lo, hi in merged if hi == math.inf or hi - lo >= min_dist]


def _in_intervals(errors: np.ndarray, intervals: list[tuple[float, float]]) -> np.ndarray:
    """True where an error lies in an interval, and where it is not finite: an error the model
    cannot even compute (NaN, overflow) is as far from normal operation as an error can be."""
    los = np.array([lo for lo, _ in intervals], dtype=np.float64)
    his = np.array([hi for _, hi in intervals], dtype=np.float64)
    # Intervals are sorted and disjoint: the candidate is the last one starting at or below x.
    j = np.searchsorted(los, errors, side="right") - 1
    valid = j >= 0
    jj = np.clip(j, 0, len(los) - 1)
    return (valid & (errors < his[jj])) | ~np.isfinite(errors)


def _real(value: Any) -> bool:
    """A plain int or float (not a bool, which is an int to Python but no bound or threshold)."""
    return type(value) in (int, float)


def check_intervals(intervals: Any) -> list[tuple[float, float]]:
    """Saved intervals as ``(lo, hi)`` float pairs, or ValueError saying what is wrong.

    The invariant :func:`find_intervals` guarantees and :meth:`_Detector.predict` relies on: at
    least one interval; every bound a number, not NaN; ``lo <= hi``; sorted and disjoint
    (``hi <= next lo``); only the first may start at ``-inf``; only the last, and the last always,
    reaches ``+inf`` from a finite start (that start is the detector's threshold).
    """
    if not isinstance(intervals, (list, tuple)) or not intervals:
        raise ValueError("intervals must be a non-empty list of [low, high] pairs")
    out: list[tuple[float, float]] = []
    last = len(intervals) - 1
    for i, pair in enumerate(intervals):
        if not isinstance(pair, (list, tuple)) or len(pair) != 2 or not all(_real(x) for x in pair):
            raise ValueError(f"interval {i} is {pair!r:.60}, not a [low, high] pair of numbers")
        lo, hi = float(pair[0]), float(pair[1])
        if math.isnan(lo) or math.isnan(hi):
            raise ValueError(f"interval {i} has a NaN bound ({lo}, {hi})")
        if lo > hi:
            raise ValueError(f"interval {i} is reversed (low {lo} > high {hi})")
        if lo == math.inf or (lo == -math.inf and i > 0) or (lo == -math.inf and i == last):
            raise ValueError(f"interval {i} starts at {lo}; only the first of several may start at -inf")
        if hi == -math.inf:
            raise ValueError(f"interval {i} ends at -inf")
        if (hi == math.inf) != (i == last):
            raise ValueError(f"interval {i} ends at {hi}; the last interval, and only it, must reach +inf")
        if out and lo < out[-1][1]:
            raise ValueError(f"interval {i} ({lo}, {hi}) is not sorted after or overlaps interval {i - 1} {out[-1]}")
        out.append((lo, hi))
    return out


# --------------------------------------------------------------------------------------------
# Detectors
# --------------------------------------------------------------------------------------------


class _Detector:
    """Shared plumbing: interval-based predict, plain-dict serialisation."""

    kind: str = ""
    _params: tuple[str, ...] = ()
    _state: tuple[str, ...] = ("intervals_", "threshold_")

    def get_params(self) -> dict[str, Any]:
        return {p: getattr(self, p) for p in self._params}

    def _check_fitted(self) -> None:
        if not hasattr(self, "threshold_"):
            raise ValueError(f"{type(self).__name__} is not fitted; call fit(errors) first")

    def decision_function(self, errors: Any) -> np.ndarray:
        """Score per error, higher = more OOD: ``errors / threshold_`` (>= 1 at or above the start
        of the final ``+inf`` interval; ``+inf`` for a non-finite error). Monotone and continuous,
        so it ranks snippets for AUROC.

        Args:
            errors: ``(n,)`` errors of this detector's mask (masked positions only).

        Returns:
            ``(n,)`` float64.
        """
        self._check_fitted()
        e = _as_errors(errors)
        # non-finite errors are OOD (see predict): they score above everything, never NaN
        return np.where(np.isfinite(e), _score(e, self.threshold_), math.inf)

    def predict(self, errors: Any) -> np.ndarray:
        """``(n,)`` bool: True where the error lies in one of ``intervals_`` or is not finite (OOD)."""
        self._check_fitted()
        return _in_intervals(_as_errors(errors), self.intervals_)

    def fit_predict(self, errors: Any) -> np.ndarray:
        return self.fit(errors).predict(errors)

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (str, float, int, lists): safe inside a ``weights_only`` checkpoint."""
        self._check_fitted()
        state: dict[str, Any] = {}
        for name in self._state:
            value = getattr(self, name)
            if name == "intervals_":
                value = [[float(lo), float(hi)] for lo, hi in value]
            elif isinstance(value, (float, np.floating)):
                value = float(value)
            elif isinstance(value, (int, np.integer)):
                value = int(value)
            state[name] = value
        return {"kind": self.kind, "params": self.get_params(), "state": state}

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        """Rebuild a fitted detector, checking everything a file could have changed: ValueError
        names the first parameter or state field that is missing, unknown, of the wrong type or
        out of range, so a damaged detector is refused instead of silently flagging nothing."""
        if not isinstance(d, dict):
            raise ValueError(f"a detector must be a dict, got {type(d).__name__}")
        if d.get("kind") != cls.kind:
            raise ValueError(f"not a {cls.kind!r} detector: kind={d.get('kind')!r}")
        params, state = d.get("params"), d.get("state")
        if not isinstance(params, dict) or not isinstance(state, dict):
            raise ValueError("a detector needs 'params' and 'state' dicts")
        for what, got, want in (("parameter", params, cls._params), ("state field", state, cls._state)):
            if set(got) != set(want):
                missing, unknown = sorted(set(want) - set(got)), sorted(set(got) - set(want), key=str)
                raise ValueError(f"{cls.kind} detector {what}s: missing {missing}, unknown {unknown}")
        cls._check_params(params)
        det = cls(**params)
        intervals = check_intervals(state["intervals_"])
        for name, value in state.items():
            if name == "intervals_":
                value = intervals
            elif name in cls._int_state:
                if type(value) is not int or value < cls._int_state[name]:
                    raise ValueError(f"{cls.kind} detector {name} is {value!r:.40}, not an integer >= {cls._int_state[name]}")
            elif not _real(value) or not math.isfinite(value):
                raise ValueError(f"{cls.kind} detector {name} is {value!r:.40}, not a finite number")
            else:
                value = float(value)
            setattr(det, name, value)
        det._check_state()
        return det

    #: integer state fields and their smallest valid value
    _int_state: dict[str, int] = {}

    @classmethod
    def _check_params(cls, params: dict[str, Any]) -> None:
        """ValueError unless the hyperparameters are in range (subclasses)."""

    def _check_state(self) -> None:
        """ValueError unless the restored state is consistent: threshold where the last interval starts."""
        if self.threshold_ != self.intervals_[-1][0]:
            raise ValueError(
                f"{self.kind} detector threshold {self.threshold_} is not the start of its last interval "
                f"({self.intervals_[-1][0]})"
            )

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"


class IntervalDetector(_Detector):
    """Low-density interval detector (thesis 3.2.3, Algorithms 1 and 2).

    Args:
        rate: share of validation errors treated as lying in low-density regions (thesis 0.05 for
            its figure, 0.01 in the grid world). ``2 * max(1, floor(rate * n / 2))`` errors are
            chosen.
        min_dist: minimum width of a finite interval. In ``"relative"`` mode a fraction of the
            validation errors' central 90% range ``q95 - q5`` (default 0.05 = 5%); in ``"absolute"``
            mode error units (the thesis's ``min_error_dist = 0.05``).
        min_dist_mode: ``"relative"`` (default) or ``"absolute"``. Relative because an absolute
            width means different things for MSE on standardised features and for cross-entropy
            on one-hot groups, and for models that reconstruct well or badly; the central 90% range
            is scale-equivariant and shift-invariant, and leaves out the tails the detector is
            looking for. If that range is 0 (mostly tied errors) the full range is used.

    Attributes:
        intervals_: sorted, disjoint ``(lo, hi)`` pairs, half-open ``[lo, hi)``; the last has
            ``hi = inf``.
        threshold_: start of the final ``+inf`` interval.
        min_dist_: the minimum width actually applied, error units.
        max_win_: the largest half-window of the density score.
        n_samples_: number of fitting errors.
    """

    kind = "intervals"
    _params = ("rate", "min_dist", "min_dist_mode")
    _state = ("intervals_", "threshold_", "min_dist_", "max_win_", "n_samples_")

    def __init__(self, rate: float = 0.05, min_dist: float = 0.05, min_dist_mode: str = "relative") -> None:
        self.rate = rate
        self.min_dist = min_dist
        self.min_dist_mode = min_dist_mode

    _int_state = {"max_win_": 1, "n_samples_": 2}

    @classmethod
    def _check_params(cls, params: dict[str, Any]) -> None:
        rate, dist, mode = params["rate"], params["min_dist"], params["min_dist_mode"]
        if not _real(rate) or not 0.0 < rate < 1.0:
            raise ValueError(f"intervals detector rate is {rate!r:.40}, not a number in (0, 1)")
        if not _real(dist) or not 0.0 <= dist < math.inf:
            raise ValueError(f"intervals detector min_dist is {dist!r:.40}, not a finite number >= 0")
        if mode not in ("relative", "absolute"):
            raise ValueError(f"intervals detector min_dist_mode is {mode!r:.40}, not 'relative' or 'absolute'")

    def _check_state(self) -> None:
        super()._check_state()
        if self.min_dist_ < 0:
            raise ValueError(f"intervals detector min_dist_ is {self.min_dist_}, below 0")

    def fit(self, errors: Any) -> IntervalDetector:
        """Fit on ``(n,)`` validation errors of one mask; returns ``self``."""
        if not 0.0 < float(self.rate) < 1.0:
            raise ConfigError(f"detection rate must be in (0, 1), got {self.rate}")
        if not float(self.min_dist) >= 0.0:
            raise ConfigError(f"min_dist must be >= 0, got {self.min_dist}")
        if self.min_dist_mode not in ("relative", "absolute"):
            raise ConfigError(f"min_dist_mode must be 'relative' or 'absolute', got {self.min_dist_mode!r}")
        e = np.sort(_check_fit_errors(errors))
        n = len(e)
        max_win = max(1, int(0.5 * float(self.rate) * n))
        scores = density_scores(e, max_win)
        n_ood = min(2 * max_win, n)
        # Stable sort on -score: among tied scores the lower index wins, so results do not
        # depend on the sort implementation.
        ood = np.argsort(-scores, kind="stable")[:n_ood]
        if self.min_dist_mode == "relative":
            q05, q95 = np.quantile(e, [0.05, 0.95])
            scale = float(q95 - q05) if q95 > q05 else float(e[-1] - e[0])
            self.min_dist_ = float(self.min_dist) * scale
        else:
            self.min_dist_ = float(self.min_dist)
        self.intervals_ = find_intervals(e, ood, self.min_dist_)
        self.threshold_ = float(self.intervals_[-1][0])
        self.max_win_ = max_win
        self.n_samples_ = n
        return self


class MeanStdDetector(_Detector):
    """Baseline: OOD at or above ``mu + k * sigma`` of the validation errors.

    Args:
        k: number of standard deviations above the mean (default 3).

    Attributes:
        threshold_: ``mean + k * std`` (population std, ``ddof=0``).
        intervals_: ``[(threshold_, inf)]``.
        mean_, std_: statistics of the fitting errors.
    """

    kind = "mean_std"
    _params = ("k",)
    _state = ("intervals_", "threshold_", "mean_", "std_")

    def __init__(self, k: float = 3.0) -> None:
        self.k = k

    @classmethod
    def _check_params(cls, params: dict[str, Any]) -> None:
        if not _real(params["k"]) or not math.isfinite(params["k"]):
            raise ValueError(f"mean_std detector k is {params['k']!r:.40}, not a finite number")

    def _check_state(self) -> None:
        super()._check_state()
        if len(self.intervals_) != 1 or self.std_ < 0:
            raise ValueError("a mean_std detector has one interval [threshold, inf) and std >= 0")

    def fit(self, errors: Any) -> MeanStdDetector:
        e = _check_fit_errors(errors)
        self.mean_ = float(e.mean())
        self.std_ = float(e.std())
        self.threshold_ = self.mean_ + float(self.k) * self.std_
        self.intervals_ = [(self.threshold_, math.inf)]
        return self


class MaxDetector(_Detector):
    """Baseline: OOD at or above ``c * max`` of the validation errors.

    Args:
        c: multiple of the largest validation error (default 1: anything at least as bad as the
            worst validation snippet).

    Attributes:
        threshold_: ``c * max``.
        intervals_: ``[(threshold_, inf)]``.
        max_: largest fitting error.
    """

    kind = "max"
    _params = ("c",)
    _state = ("intervals_", "threshold_", "max_")

    def __init__(self, c: float = 1.0) -> None:
        self.c = c

    @classmethod
    def _check_params(cls, params: dict[str, Any]) -> None:
        if not _real(params["c"]) or not 0.0 < params["c"] < math.inf:
            raise ValueError(f"max detector c is {params['c']!r:.40}, not a finite number > 0")

    def _check_state(self) -> None:
        super()._check_state()
        if len(self.intervals_) != 1:
            raise ValueError("a max detector has one interval [threshold, inf)")

    def fit(self, errors: Any) -> MaxDetector:
        if not float(self.c) > 0.0:
            raise ConfigError(f"max multiple c must be > 0, got {self.c}")
        e = _check_fit_errors(errors)
        self.max_ = float(e.max())
        self.threshold_ = float(self.c) * self.max_
        self.intervals_ = [(self.threshold_, math.inf)]
        return self


_KINDS: dict[str, type[_Detector]] = {
    IntervalDetector.kind: IntervalDetector,
    MeanStdDetector.kind: MeanStdDetector,
    MaxDetector.kind: MaxDetector,
}


def detector_from_dict(d: dict[str, Any]) -> _Detector:
    """Rebuild a fitted detector from :meth:`to_dict` output; ValueError if it is damaged."""
    try:
        cls = _KINDS[d["kind"]]
    except (KeyError, TypeError):
        raise ValueError(f"not a detector dict: {d!r:.80}") from None
    return cls.from_dict(d)


# --------------------------------------------------------------------------------------------
# Combining detectors (:func:`oodd_logs.detect.inference.judge_errors` applies both)
# --------------------------------------------------------------------------------------------


def combine(verdicts: Any) -> np.ndarray:
    """``(S, M)`` per-detector verdicts -> ``(S,)``: a snippet is OOD if any detector says so."""
    v = np.asarray(verdicts, dtype=bool)
    if v.ndim != 2:
        raise ValueError(f"verdicts must be (S, M), got shape {v.shape}")
    return v.any(axis=1)


def combined_score(scores: Any) -> np.ndarray:
    """``(S, M)`` per-detector scores -> ``(S,)`` max over detectors (higher = more OOD).

    The max matches :func:`combine`: each score is ``error / threshold``, so the combined score is
    >= 1 exactly when some detector's error is past its final threshold.
    """
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] == 0:
        raise ValueError(f"scores must be (S, M) with M >= 1, got shape {s.shape}")
    return s.max(axis=1)
