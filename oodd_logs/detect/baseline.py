"""The nominal score level of a window's region of the state space, so that the alarm rule judges
each window against nominal windows that visited the same states.

A learned model's error is not the same everywhere: where the training logs are thin (a car's
rare second swing at its speed limit, say) nominal windows score far above the rest, in runs as
long as the visit. A false-alarm budget fitted on the raw scores then needs a threshold high
enough to pass those runs, and real changes elsewhere stay below it for a long time. The
baseline is the mean log combined score of the ``neighbours`` nearest nominal windows in a
summary of the window's tokens (each feature's minimum, maximum and mean over the window); the
alarm rule accumulates the score over that baseline instead of the raw score. Where nominal
scores also spread more in some regions than in others (a car's rare hard hit on a wall among
its gentle ones), each window's excess over the baseline is further divided by the spread of
the log scores of a wider set of nearest nominal windows, so that one kind of rare nominal
window does not set the threshold for all.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oodd_logs.errors import ConfigError

__all__ = ["RegionBaseline", "region_features", "episode_region_features", "log_scores", "MIN_SCORE"]

#: queries per distance block: bounds the ``(block, reference, features)`` differences' memory
_BLOCK = 64

#: steps between the windows whose baseline is looked up; the windows between are interpolated.
#: Windows a few steps apart share almost all their steps, and the look-up is the cost.
LOOKUP_STEPS = 4


def region_features(tokens: np.ndarray, length: int, starts: np.ndarray) -> np.ndarray:
    """``(S, 3F)`` summary of each window ``tokens[s : s + length]``: per token feature its
    minimum, maximum and mean, for the windows starting at ``starts`` (token indices)."""
    tokens = np.asarray(tokens, dtype=np.float32)
    starts = np.asarray(starts, dtype=np.int64)
    if starts.size == 0:
        return np.zeros((0, 3 * tokens.shape[1]), dtype=np.float32)
    win = np.lib.stride_tricks.sliding_window_view(tokens, length, axis=0)[starts]  # (S, F, Δ)
    return np.concatenate([win.min(axis=2), win.max(axis=2), win.mean(axis=2, dtype=np.float64)], axis=1).astype(np.float32)


def episode_region_features(
    encoder: Any, episode: Any, length: int, starts: np.ndarray, tokens: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`region_features` of one episode's state tokens (actions left out: a region is where
    the system was, not what the policy chose there), for snippets starting at token ``starts``;
    ``tokens``: the episode's ``encoder.encode`` where the caller has it already."""
    tokens = encoder.encode(episode) if tokens is None else tokens
    return region_features(tokens[:, encoder.layout.state_slice], length, starts)


#: scores are clipped here before the log: a zero score is "as normal as it gets", not -inf
MIN_SCORE = 1e-6


def log_scores(score: np.ndarray) -> np.ndarray:
    """``log(score)`` as the alarm rule and the baseline read it: NaN as the worst score, and
    clipped to ``[MIN_SCORE, 1e300]`` so that every value is finite."""
    s = np.nan_to_num(np.asarray(score, dtype=np.float64), nan=np.inf, posinf=1e300)
    return np.log(np.clip(s, MIN_SCORE, None))


@dataclass
class RegionBaseline:
    """Expected nominal log score of a window from the windows nearest to it in region features.

    Args:
        neighbours: nominal windows averaged per query.
        max_reference: nominal windows kept (an even subsample of those given): bounds the
            artifact's size and the scan's cost, about ``12 · F`` bytes a window.

    Attributes:
        mean_, scale_: the standardisation of the region features (per feature).
        reference_: ``(R, G)`` standardised features of the kept nominal windows.
        log_score_: ``(R,)`` their log combined scores.
        episode_: ``(R,)`` the episode each came from (to leave it out when judging it).
        neighbours_: neighbours averaged over the kept windows.
        centre_: the median nominal log score: a window at its region's baseline scores this.
        weight_: share of the baseline applied, fitted on held-out episodes.
        r2_: share of the nominal log scores' variance the baseline explains on held-out episodes.
        spread_: whether each window's excess is divided by its region's spread: kept where that
            makes the held-out excesses more probable under a normal model than one spread does.
        spread_neighbours_: nominal windows the spread is taken over per query.
        typical_sd_: the median region spread over the given windows: the scale a standardised
            excess is put back on, so that a window of a typical region keeps its score.
        global_var_: the variance of the kept windows' log scores: the prior the neighbours'
            variance is shrunk towards.
        held_out_: after :meth:`fit`, the given episodes' scores over baselines of the other
            episodes (what a scan of new nominal logs sees); not stored.
    """

    neighbours: int = 32
    max_reference: int = 4096
    #: the spread is taken over this many times the neighbours of the mean
    spread_factor: int = 8
    #: pseudo-windows of the global variance the neighbours' variance is shrunk with
    spread_prior: float = 8.0
    mean_: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32), init=False, repr=False)
    scale_: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32), init=False, repr=False)
    reference_: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32), init=False, repr=False)
    log_score_: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32), init=False, repr=False)
    episode_: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32), init=False, repr=False)
    neighbours_: int = field(default=0, init=False)
    centre_: float = field(default=math.nan, init=False)
    weight_: float = field(default=1.0, init=False)
    r2_: float = field(default=math.nan, init=False)
    spread_: bool = field(default=False, init=False)
    spread_neighbours_: int = field(default=0, init=False)
    typical_sd_: float = field(default=math.nan, init=False)
    global_var_: float = field(default=math.nan, init=False)
    held_out_: list[np.ndarray] = field(default_factory=list, init=False, repr=False, compare=False)

    def fit(self, features: Sequence[np.ndarray], scores: Sequence[np.ndarray]) -> RegionBaseline:
        """Fit on nominal episodes: per episode ``(S_i, G)`` region features and ``(S_i,)`` combined scores.

        Each given window is then judged against the other episodes' windows (:attr:`held_out_`),
        which measures how much of the nominal score the region predicts (:attr:`r2_`), sets
        :attr:`weight_`, the least-squares share of the baseline applied (in ``[0, 1]``), and
        decides whether the regions' spreads are applied (:attr:`spread_`).
        """
        if int(self.neighbours) < 1 or int(self.max_reference) < 2 * int(self.neighbours):
            raise ConfigError(f"a region baseline needs 1 <= neighbours <= max_reference / 2, got {self.neighbours}, {self.max_reference}")
        feats = [np.asarray(f, np.float32) for f in features]
        logs = [log_scores(s) for s in scores]
        if len(feats) != len(logs) or any(len(f) != len(y) for f, y in zip(feats, logs, strict=True)):
            raise ConfigError("region features and scores must come one per snippet of the same episodes")
        x = np.concatenate(feats) if feats else np.zeros((0, 0), np.float32)
        y = np.concatenate(logs) if logs else np.zeros(0)
        ep = np.concatenate([np.full(len(v), i, dtype=np.int32) for i, v in enumerate(logs)]) if logs else np.zeros(0, np.int32)
        if len(y) < 2 * int(self.neighbours) or len({int(e) for e in ep}) < 2:
            raise ConfigError(f"the region baseline needs two nominal episodes and {2 * int(self.neighbours)} snippets, got {len(y)}")
        self.mean_ = x.mean(axis=0, dtype=np.float64).astype(np.float32)
        sd = x.std(axis=0, dtype=np.float64)
        self.scale_ = np.where(sd > 1e-9, sd, 1.0).astype(np.float32)  # a constant feature tells no region apart
        # an even subsample; neighbours shrink with it, so a query still averages the same stretch
        # of nominal data (thin regions are only a few windows deep)
        every = max(1, math.ceil(len(y) / int(self.max_reference)))
        self.neighbours_ = max(4, round(int(self.neighbours) / every))
        self.reference_ = ((x[::every] - self.mean_) / self.scale_).astype(np.float32)
        self.log_score_ = y[::every].astype(np.float32)
        self.episode_ = ep[::every]
        self.centre_ = float(np.median(y))
        self.spread_neighbours_ = min(len(self.log_score_), self.neighbours_ * max(1, int(self.spread_factor)))
        self.global_var_ = float(np.var(self.log_score_, dtype=np.float64))
        self.spread_ = False
        stats = [self._stats(f, i, LOOKUP_STEPS, spread=True) for i, f in enumerate(feats)]
        e = np.concatenate([m for m, _ in stats]) - self.centre_
        r = y - self.centre_
        ee = float(np.dot(e, e))
        self.weight_ = float(np.clip(np.dot(r, e) / ee, 0.0, 1.0)) if ee > 0 else 0.0
        var = float(np.dot(r, r))
        excess = r - self.weight_ * e
        self.r2_ = 1.0 - float(np.dot(excess, excess)) / var if var > 0 else 0.0
        sd = np.concatenate([s for _, s in stats])
        self.typical_sd_ = float(np.median(sd))
        one_sd = float(np.std(excess))
        if one_sd > 0 and np.all(sd > 0):
            # normal log-likelihood of the held-out excesses: one spread against each region's own
            centred = excess - excess.mean()
            one = math.log(one_sd) + 0.5
            own = float(np.mean(np.log(sd) + 0.5 * centred**2 / sd**2))
            self.spread_ = own < one
        self.held_out_ = [np.exp(self._standardised(v, m, s)) for v, (m, s) in zip(logs, stats, strict=True)]
        return self

    def _standardised(self, log_score: np.ndarray, mean: np.ndarray, sd: np.ndarray) -> np.ndarray:
        """Log scores over their regions' baseline, divided by the regions' spread where applied."""
        excess = log_score - self.centre_ - self.weight_ * (mean - self.centre_)
        if self.spread_:
            excess = excess * (self.typical_sd_ / sd)
        return self.centre_ + excess

    def _check_fitted(self) -> None:
        if not math.isfinite(self.centre_):
            raise ConfigError("the region baseline is not fitted")

    def expected(self, features: np.ndarray, exclude_episode: int | None = None, every: int = 1) -> np.ndarray:
        """``(S,)`` mean log score of each window's nearest nominal windows, for one episode's
        windows in order; ``exclude_episode`` leaves that reference episode's windows out (a window
        is not its own neighbour); ``every``: look up every so many windows and interpolate."""
        self._check_fitted()
        return self._stats(features, exclude_episode, every, spread=False)[0]

    def _stats(
        self, features: np.ndarray, exclude_episode: int | None, every: int, spread: bool,
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`expected` and, with ``spread``, the standard deviation of the log scores of
        each window's :attr:`spread_neighbours_` nearest nominal windows, shrunk towards the
        global one, from one look-up (without it, the second array is the neighbours' own)."""
        q = (np.asarray(features, np.float32) - self.mean_) / self.scale_
        if q.ndim != 2 or q.shape[1] != self.reference_.shape[1]:
            raise ConfigError(f"region features must be (S, {self.reference_.shape[1]}), got {q.shape}")
        n = len(q)
        at = np.unique(np.r_[np.arange(0, n, max(1, int(every))), n - 1]) if n else np.zeros(0, np.int64)
        q = q[at]
        ref, vals = self.reference_, self.log_score_.astype(np.float64)
        if exclude_episode is not None:
            keep = self.episode_ != exclude_episode
            ref, vals = ref[keep], vals[keep]
        k = min(int(self.neighbours_), len(vals))
        wide = min(max(int(self.spread_neighbours_), k), len(vals)) if spread else k
        # plain numpy broadcasting, no BLAS or torch thread pool: a scan calls this between the
        # worker processes' forward passes, and a pool's idle threads would spin on their cores
        mean = np.empty(len(q), dtype=np.float64)
        sd = np.empty(len(q), dtype=np.float64)
        for i in range(0, len(q), _BLOCK):
            diff = q[i : i + _BLOCK, None, :] - ref[None, :, :]
            d = np.einsum("qrg,qrg->qr", diff, diff)  # (block, R) squared distances
            idx = np.argpartition(d, wide - 1, axis=1)[:, :wide] if wide < d.shape[1] else np.broadcast_to(np.arange(d.shape[1]), d.shape)
            near = np.take_along_axis(idx, np.argsort(np.take_along_axis(d, idx, axis=1), axis=1, kind="stable"), axis=1)
            v = vals[near]
            mean[i : i + _BLOCK] = v[:, :k].mean(axis=1)
            sd[i : i + _BLOCK] = np.sqrt((wide * v.var(axis=1) + self.spread_prior * self.global_var_) / (wide + self.spread_prior))
        if len(at) != n:
            mean, sd = np.interp(np.arange(n), at, mean), np.interp(np.arange(n), at, sd)
        return mean, sd

    def adjust(self, score: np.ndarray, features: np.ndarray, exclude_episode: int | None = None, every: int = 1) -> np.ndarray:
        """``score`` over its region's baseline (to the fitted :attr:`weight_`), on the scale of
        the raw scores: a window of a typical region keeps its score."""
        score = np.asarray(score, dtype=np.float64)
        if len(score) == 0:
            return score
        self._check_fitted()
        mean, sd = self._stats(features, exclude_episode, every, spread=self.spread_)
        return np.exp(self._standardised(log_scores(score), mean, sd))

    def summary(self) -> dict[str, Any]:
        """Its figures, for reports and ``--json``: held-out R², weight, windows and neighbours kept."""
        return {"r2": self.r2_, "weight": self.weight_, "windows": len(self.log_score_), "neighbours": self.neighbours_,
                "spread": self.spread_}

    def to_dict(self) -> dict[str, Any]:
        """Plain types and tensors only: safe inside a ``weights_only`` checkpoint."""
        import torch

        self._check_fitted()
        return {
            "kind": "region-knn",
            "neighbours": int(self.neighbours),
            "max_reference": int(self.max_reference),
            "mean": torch.from_numpy(np.ascontiguousarray(self.mean_)),
            "scale": torch.from_numpy(np.ascontiguousarray(self.scale_)),
            "reference": torch.from_numpy(np.ascontiguousarray(self.reference_)),
            "log_score": torch.from_numpy(np.ascontiguousarray(self.log_score_)),
            "episode": torch.from_numpy(np.ascontiguousarray(self.episode_)),
            "neighbours_kept": int(self.neighbours_),
            "centre": self.centre_,
            "weight": self.weight_,
            "r2": self.r2_,
            "spread": {"applied": self.spread_, "neighbours": self.spread_neighbours_, "prior": float(self.spread_prior),
                       "typical_sd": self.typical_sd_, "global_var": self.global_var_},
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RegionBaseline:
        """Inverse of :meth:`to_dict`; raises ``ValueError`` on values that cannot be a fitted baseline."""
        if d.get("kind") != "region-knn":
            raise ValueError(f"not a region baseline: kind {d.get('kind')!r}")
        b = cls(int(d["neighbours"]), int(d["max_reference"]))
        b.mean_ = np.asarray(d["mean"], dtype=np.float32)
        b.scale_ = np.asarray(d["scale"], dtype=np.float32)
        b.reference_ = np.asarray(d["reference"], dtype=np.float32)
        b.log_score_ = np.asarray(d["log_score"], dtype=np.float32)
        b.episode_ = np.asarray(d["episode"], dtype=np.int32)
        b.neighbours_ = int(d["neighbours_kept"])
        b.centre_ = float(d["centre"])
        b.weight_ = float(d["weight"])
        b.r2_ = float(d["r2"])
        spread = d.get("spread")  # none in baselines fitted before it: no spread applied
        if spread is not None:
            b.spread_ = bool(spread["applied"])
            b.spread_neighbours_ = int(spread["neighbours"])
            b.spread_prior = float(spread["prior"])
            b.typical_sd_ = float(spread["typical_sd"])
            b.global_var_ = float(spread["global_var"])
            if b.spread_ and not (b.typical_sd_ > 0 and b.global_var_ >= 0 and b.spread_prior > 0):
                raise ValueError(f"region baseline spread with sd {b.typical_sd_}, variance {b.global_var_}")
        g = b.mean_.shape
        r = len(b.log_score_)
        if not (b.scale_.shape == g and b.reference_.shape == (r, g[0]) and b.episode_.shape == (r,)
                and r >= b.neighbours_ >= 1 and math.isfinite(b.centre_) and 0.0 <= b.weight_ <= 1.0 and np.all(b.scale_ > 0)
                and np.all(np.isfinite(b.reference_)) and np.all(np.isfinite(b.log_score_))):
            raise ValueError(f"region baseline with {r} reference windows of shapes {b.reference_.shape}, {b.scale_.shape}")
        return b
