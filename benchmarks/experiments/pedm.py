"""PEDM peer baseline: a probabilistic ensemble dynamics model (Haider et al. 2023), and its benchmark.

The peer method the thesis stands beside: an ensemble of ``B`` MLPs, each trained
on its own bootstrap of the training transitions to predict the next observation as a Gaussian
(PETS-style, Chua et al. 2018). At test time every member samples ``K`` particles for each
transition; a member's error is the mean squared error between its particles and the observed next
observation, and the step's score is the **minimum** over members (the aggregate Haider et al.
found best). Higher = more out-of-distribution.

Choices this file makes, and why:

* **Box observations**: each member predicts the standardised change ``Δobs = obs[t+1] - obs[t]``
  as a diagonal Gaussian. The log-variance is soft-clamped between learned bounds exactly as PETS
  does (``max - softplus(max - v)``, then ``min + softplus(v - min)``, with a small penalty that
  pulls the bounds together), so the variance neither collapses nor explodes early in training.
  Errors are measured in standardised-Δ units, the space the model is trained in, so every feature
  weighs by its own typical change.
* **Discrete observations** (GridWorld's cell): a categorical head per one-hot group, trained with
  cross-entropy; particles are sampled cells, one-hot encoded, and the error is the same squared
  error on the one-hot vectors. A Gaussian on one-hot columns would model a two-point variable as a
  bell curve, and its variance collapses on the never-visited columns; the categorical head is the
  distribution that actually generated the data, and the sampled-particle score keeps PEDM's form.
* **Inputs**: standardised Box features, one-hot discrete ones (observation, then action).
* **Snippet score** (to compare with oodd-logs' per-snippet verdicts): by default the **mean** of
  the step scores whose target observation lies in the snippet's reconstruction window
  ``s+C .. s+Δ-1`` (the part of the snippet our method judges too). The mean, not the max: per-step
  scores are noisy (one unlucky transition in a noisy environment). ``snippet_aggregate="median"``
  is also offered, because rare ID events the model cannot predict (MountainCar's inelastic wall
  at x = -1.2 zeroes the velocity: step scores 100-1000x the median) put single huge steps into a
  few validation snippets, and the mean lets them set the threshold. The aggregate is applied after
  training, so changing it needs only :meth:`PEDM.fit_threshold`, not a new fit.
* **Threshold**: the ``threshold_q`` quantile (default 0.99) of the validation snippet scores, so
  about 1% of ID validation snippets are flagged; ``mean_std`` (``μ + kσ``) and ``max`` are offered
  as the other rules Haider et al. and the thesis discuss.
* **Determinism**: initialisation, bootstraps, minibatch order and particles all come from seeded
  ``torch.Generator`` / ``numpy.random.Generator`` objects; the same seed gives the same model and
  the same scores (on the same thread count). Nothing global is seeded.

Library use::

    model = PEDM(PEDMConfig(snippet_len=32, context_len=5)).fit(train, val, observation_space=obs, action_space=act)
    report = evaluate_arrays(**model.snippet_arrays(test), snippet_len=32, context_len=5)

Benchmark (prints the metrics of :mod:`oodd_logs.evaluation.metrics`, plus PEDM's native per-step AUROC)::

    python -m benchmarks.experiments.pedm --train train.mcap --val val.mcap --test test.mcap --snippet-len 32 --context-len 5

``--smoke`` fits a two-member, one-epoch ensemble (for checking the script runs); ``--out`` writes
the JSON document to a file.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from benchmarks.common import emit
from benchmarks.experiments.peers import AGGREGATES, StepScorePeer, cells, evaluate_peer, one_hot
from oodd_logs.errors import ConfigError
from oodd_logs.io.reader import Episode
from oodd_logs.io.spaces import BOX, SpaceSpec

__all__ = ["PEDMConfig", "PEDM", "evaluate_pedm", "main"]

_MIN_STD = 1e-6


@dataclass(frozen=True)
class PEDMConfig:
    """Hyperparameters of the PEDM baseline (defaults follow Haider et al. / PETS where they say).

    Attributes:
        ensemble_size: ``B`` members; PEDM and PETS use 5.
        hidden: width of each hidden layer; PETS uses 200.
        layers: hidden layers; 3 of 200 suits these low-dimensional tasks (PETS uses 3-4).
        particles: ``K`` particles per member per step; more lowers the score's variance.
        epochs: most passes over each member's bootstrap.
        patience: stop when no member's validation loss improved for this many epochs.
        batch_size: transitions per member per step.
        lr: Adam learning rate (PETS: 1e-3).
        weight_decay: L2 on all weights, against over-confident extrapolation (PETS uses 2.5e-5..1e-4).
        bootstrap: train each member on its own bootstrap (epistemic spread, as in PEDM).
        use_actions: feed the action as an input (dynamics depend on it; off for action-free logs).
        snippet_len: Δ of the snippets the snippet score is taken over (match the artifact compared).
        context_len: C: the snippet's first C steps are context, not scored.
        threshold: ``"quantile"``, ``"mean_std"`` or ``"max"`` of validation snippet scores.
        snippet_aggregate: ``"mean"``, ``"median"`` or ``"max"`` of a window's step scores.
        threshold_q: the quantile for ``"quantile"``.
        threshold_k: ``k`` for ``"mean_std"`` (``μ + kσ``).
        seed: every random draw derives from it.
    """

    ensemble_size: int = 5
    hidden: int = 200
    layers: int = 3
    particles: int = 20
    epochs: int = 50
    patience: int = 8
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 5e-5
    bootstrap: bool = True
    use_actions: bool = True
    snippet_len: int = 32
    context_len: int = 5
    snippet_aggregate: str = "mean"
    threshold: str = "quantile"
    threshold_q: float = 0.99
    threshold_k: float = 3.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.ensemble_size < 1 or self.hidden < 1 or self.layers < 1 or self.particles < 1:
            raise ConfigError("PEDM ensemble_size, hidden, layers and particles must be >= 1")
        if not 0 <= self.context_len < self.snippet_len:
            raise ConfigError(
                f"PEDM snippet: need 0 <= context_len < snippet_len, got C={self.context_len}, Δ={self.snippet_len}"
            )
        if self.snippet_aggregate not in AGGREGATES:
            raise ConfigError(f"PEDM snippet_aggregate {self.snippet_aggregate!r}: expected mean, median or max")
        if self.threshold not in ("quantile", "mean_std", "max"):
            raise ConfigError(f"PEDM threshold {self.threshold!r}: expected quantile, mean_std or max")
        if not 0.0 < self.threshold_q <= 1.0:
            raise ConfigError(f"PEDM threshold_q {self.threshold_q} must be in (0, 1]")


# --------------------------------------------------------------------------- network
class _EnsembleMLP(nn.Module):
    """``B`` independent MLPs evaluated as one batched matmul per layer: ``(B, N, in) -> (B, N, out)``."""

    def __init__(self, *, members: int, d_in: int, hidden: int, layers: int, d_out: int, generator: torch.Generator):
        super().__init__()
        dims = [d_in] + [hidden] * layers + [d_out]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            w = torch.empty(members, a, b)
            # PETS initialisation: truncated normal, std 1 / (2 sqrt(fan_in)).
            nn.init.trunc_normal_(
                w, std=1.0 / (2.0 * math.sqrt(a)), a=-1.0 / math.sqrt(a), b=1.0 / math.sqrt(a), generator=generator
            )
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(members, 1, b)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, x, w)  # (B, N, d_i)
            if i < len(self.weights) - 1:
                x = F.silu(x)
        return x


class _PEDMNet(nn.Module):
    """The ensemble plus its output head: Gaussian (Box states) or categorical (discrete states)."""

    def __init__(
        self,
        *,
        members: int,
        d_in: int,
        hidden: int,
        layers: int,
        state_dim: int,
        groups: Sequence[int],
        generator: torch.Generator,
    ):
        super().__init__()
        self.state_dim = state_dim  # Gaussian dims (0 for discrete states)
        self.groups = tuple(int(g) for g in groups)  # one-hot group sizes (empty for Box states)
        d_out = 2 * state_dim + sum(self.groups)
        self.mlp = _EnsembleMLP(
            members=members, d_in=d_in, hidden=hidden, layers=layers, d_out=d_out, generator=generator
        )
        # PETS' learned log-variance bounds, one pair per member and feature.
        self.max_logvar = nn.Parameter(torch.full((members, 1, state_dim), 0.5))
        self.min_logvar = nn.Parameter(torch.full((members, 1, state_dim), -10.0))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``x (B, N, d_in)`` -> mean ``(B, N, D)``, logvar ``(B, N, D)``, logits ``(B, N, sum(groups))``."""
        out = self.mlp(x)
        d = self.state_dim
        mean, raw = out[..., :d], out[..., d : 2 * d]
        logvar = self.max_logvar - F.softplus(self.max_logvar - raw)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar, out[..., 2 * d :]

    def loss(self, x: torch.Tensor, y_cont: torch.Tensor, y_cells: torch.Tensor) -> torch.Tensor:
        """Per-member training loss ``(B,)``: Gaussian NLL and/or cross-entropy, mean over the batch.

        Args:
            x: ``(B, N, d_in)`` inputs.
            y_cont: ``(B, N, D)`` standardised Δobs targets (D may be 0).
            y_cells: ``(B, N, G)`` int64 next cell index per one-hot group (G may be 0).
        """
        mean, logvar, logits = self(x)
        total = x.new_zeros(x.shape[0])
        if self.state_dim:
            nll = 0.5 * ((y_cont - mean) ** 2 * torch.exp(-logvar) + logvar)  # (B, N, D), constant dropped
            total = total + nll.mean(dim=(1, 2))
            # PETS: keep the bounds tight so the soft clamp stays active.
            total = total + 0.01 * (self.max_logvar.sum(dim=(1, 2)) - self.min_logvar.sum(dim=(1, 2)))
        pos = 0
        for g, size in enumerate(self.groups):
            lg = logits[..., pos : pos + size]  # (B, N, size)
            ce = F.cross_entropy(lg.reshape(-1, size), y_cells[..., g].reshape(-1), reduction="none")
            total = total + ce.view(x.shape[0], -1).mean(dim=1) / max(1, len(self.groups))
            pos += size
        return total


# --------------------------------------------------------------------------- estimator
class PEDM(StepScorePeer):
    """Probabilistic ensemble dynamics model OOD detector, sklearn-style.

    Learned state after :meth:`fit`: ``net_`` (the ensemble), ``in_mean_``/``in_std_`` (input
    standardisation of the Box input columns), ``delta_mean_``/``delta_std_`` (Δobs
    standardisation, Box states only), ``threshold_`` (on the snippet score), ``val_loss_`` (each
    member's best validation loss), ``epochs_run_``.
    """

    def __init__(self, config: PEDMConfig | None = None):
        self.config = config or PEDMConfig()
        self.net_: _PEDMNet | None = None
        self.threshold_: float | None = None

    # ------------------------------------------------------------- encoding
    def _encode(self, ep: Episode) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One episode's transitions: inputs ``(n, d_in)``, Δ targets ``(n, D)``, next cells ``(n, G)``."""
        n = ep.num_steps
        obs = np.asarray(ep.observations).reshape(n + 1, -1)
        parts = []
        if self.obs_space_.kind == BOX:
            parts.append(obs[:-1].astype(np.float64))
        else:
            parts.append(one_hot(obs[:-1], self.obs_space_, "PEDM"))
        if self.use_actions_:
            if ep.actions is None:
                raise ConfigError(f"episode {ep.episode_id} has no actions, but PEDM was trained with actions")
            act = np.asarray(ep.actions).reshape(n, -1)
            parts.append(act.astype(np.float64) if self.act_space_.kind == BOX else one_hot(act, self.act_space_, "PEDM"))
        x = np.concatenate(parts, axis=1)
        if self.obs_space_.kind == BOX:
            delta = (obs[1:] - obs[:-1]).astype(np.float64)
            nxt = np.zeros((n, 0), dtype=np.int64)
        else:
            delta = np.zeros((n, 0))
            nxt = cells(obs[1:], self.obs_space_, "PEDM")
        return x, delta, nxt

    def _stack(self, episodes: Sequence[Episode]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        enc = [self._encode(e) for e in episodes if e.num_steps > 0]
        if not enc:
            raise ConfigError("PEDM: no transitions in the given episodes")
        return tuple(np.concatenate([e[i] for e in enc]) for i in range(3))  # type: ignore[return-value]

    def _standardise(self, x: np.ndarray, delta: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        xs = (x - self.in_mean_) / self.in_std_
        ds = (delta - self.delta_mean_) / self.delta_std_
        return torch.as_tensor(xs, dtype=torch.float32), torch.as_tensor(ds, dtype=torch.float32)

    # ------------------------------------------------------------- fit
    def fit(
        self,
        train: Sequence[Episode],
        val: Sequence[Episode],
        *,
        observation_space: SpaceSpec,
        action_space: SpaceSpec | None = None,
    ) -> PEDM:
        """Train the ensemble on ``train``'s transitions; early-stop and set the threshold on ``val``.

        Args:
            train: training episodes (ID dynamics).
            val: validation episodes (ID dynamics), for model selection and the threshold.
            observation_space: the logs' observation space (Box, Discrete or MultiDiscrete).
            action_space: the logs' action space, or None when the logs record no actions.

        Returns:
            self.
        """
        cfg = self.config
        self.obs_space_ = observation_space
        self.act_space_ = action_space
        self.use_actions_ = bool(cfg.use_actions and action_space is not None)
        rng = np.random.default_rng(cfg.seed)
        gen = torch.Generator().manual_seed(cfg.seed)

        x, delta, cells = self._stack(train)
        vx, vdelta, vcells = self._stack(val)
        # Standardise the Box input columns only; one-hot columns stay 0/1.
        cont = self._continuous_input_mask(x.shape[1])
        self.in_mean_ = np.where(cont, x.mean(axis=0), 0.0)
        sd = x.std(axis=0)
        self.in_std_ = np.where(cont & (sd >= _MIN_STD), sd, 1.0)
        self.delta_mean_ = delta.mean(axis=0) if delta.shape[1] else np.zeros(0)
        dsd = delta.std(axis=0) if delta.shape[1] else np.zeros(0)
        self.delta_std_ = np.where(dsd >= _MIN_STD, dsd, 1.0)

        tx, td = self._standardise(x, delta)
        tc = torch.as_tensor(cells, dtype=torch.int64)
        vtx, vtd = self._standardise(vx, vdelta)
        vtc = torch.as_tensor(vcells, dtype=torch.int64)

        B, N = cfg.ensemble_size, len(tx)
        net = _PEDMNet(
            members=B,
            d_in=tx.shape[1],
            hidden=cfg.hidden,
            layers=cfg.layers,
            state_dim=td.shape[1],
            groups=self.obs_space_.group_sizes if self.obs_space_.kind != BOX else (),
            generator=gen,
        )
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        # Each member's data: a bootstrap (with replacement) or the whole set.
        boot = rng.integers(0, N, size=(B, N)) if cfg.bootstrap else np.tile(np.arange(N), (B, 1))
        best_loss = np.full(B, np.inf)
        best = {k: v.detach().clone() for k, v in net.state_dict().items()}
        stale, epochs_run = 0, 0
        for _epoch in range(cfg.epochs):
            epochs_run += 1
            net.train()
            order = rng.permuted(boot, axis=1)  # each member its own order
            for lo in range(0, N, cfg.batch_size):
                idx = torch.as_tensor(order[:, lo : lo + cfg.batch_size])  # (B, b)
                loss = net.loss(tx[idx], td[idx], tc[idx]).sum()  # members are independent: sum = each its own
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            vl = self._val_loss(net, vtx, vtd, vtc)
            improved = vl < best_loss - 1e-6
            if improved.any():
                stale = 0
                best_loss = np.where(improved, vl, best_loss)
                keep = torch.as_tensor(improved)
                for k, v in net.state_dict().items():  # every parameter has the member axis first
                    best[k][keep] = v.detach()[keep]
            else:
                stale += 1
                if stale >= cfg.patience:
                    break
        net.load_state_dict(best)
        net.eval()
        self.net_ = net
        self.val_loss_ = best_loss
        self.epochs_run_ = epochs_run

        return self.fit_threshold(val)

    def fit_threshold(self, val: Sequence[Episode]) -> PEDM:
        """Set ``threshold_`` from validation snippet scores under the current config's snippet rule."""
        cfg = self.config
        val_scores = np.concatenate([self.snippet_scores(e) for e in val]) if val else np.zeros(0)
        if val_scores.size == 0:
            raise ConfigError(f"PEDM: no validation episode has {cfg.snippet_len} observations; cannot set a threshold")
        self.threshold_ = _threshold(val_scores, cfg)
        return self

    def _continuous_input_mask(self, width: int) -> np.ndarray:
        mask = np.zeros(width, dtype=bool)
        ow = self.obs_space_.encoded_size
        if self.obs_space_.kind == BOX:
            mask[:ow] = True
        if self.use_actions_ and self.act_space_.kind == BOX:
            mask[ow:] = True
        return mask

    @staticmethod
    @torch.no_grad()
    def _val_loss(net: _PEDMNet, vx: torch.Tensor, vd: torch.Tensor, vc: torch.Tensor) -> np.ndarray:
        net.eval()
        B = net.max_logvar.shape[0]
        total = torch.zeros(B)
        for lo in range(0, len(vx), 8192):
            sl = slice(lo, lo + 8192)
            n = len(vx[sl])
            xb = vx[sl].expand(B, -1, -1)
            total += net.loss(xb, vd[sl].expand(B, -1, -1), vc[sl].expand(B, -1, -1)) * n
        return (total / len(vx)).numpy().astype(np.float64)

    # ------------------------------------------------------------- scores
    def _check_fitted(self) -> _PEDMNet:
        if self.net_ is None:
            raise RuntimeError("PEDM used before fit()")
        return self.net_

    @torch.no_grad()
    def step_scores(self, episode: Episode) -> np.ndarray:
        """PEDM's anomaly score of each transition of one episode.

        Score ``t`` judges transition ``t -> t+1`` (i.e. observation ``t + 1``): each member samples
        ``K`` particles of the next observation, its error is the mean over particles of the mean
        squared error to the observed next observation (standardised Δ units for Box states, one-hot
        units for discrete ones), and the score is the minimum over members.

        Returns:
            ``(n,)`` float64, higher = more OOD.
        """
        net = self._check_fitted()
        if episode.num_steps == 0:
            return np.zeros(0)
        x, delta, cells = self._encode(episode)
        tx, td = self._standardise(x, delta)
        B, K, n = net.max_logvar.shape[0], self.config.particles, len(tx)
        # Particles are drawn from a generator seeded by the config alone, so an episode's scores
        # do not depend on which episodes were scored before it.
        gen = torch.Generator().manual_seed(self.config.seed + 1)
        mean, logvar, logits = net(tx.expand(B, -1, -1))
        err = torch.zeros(B, n)
        width = 0
        if net.state_dim:
            eps = torch.randn((B, K, n, net.state_dim), generator=gen)
            particles = mean[:, None] + torch.exp(0.5 * logvar)[:, None] * eps  # (B, K, n, D)
            err += ((particles - td[None, None]) ** 2).sum(dim=-1).mean(dim=1)
            width += net.state_dim
        pos = 0
        tc = torch.as_tensor(cells, dtype=torch.int64)
        for g, size in enumerate(net.groups):
            probs = torch.softmax(logits[..., pos : pos + size], dim=-1)  # (B, n, size)
            drawn = torch.multinomial(probs.reshape(-1, size), K, replacement=True, generator=gen)  # (B*n, K)
            drawn = drawn.view(B, n, K)
            # A sampled one-hot differs from the observed one in 2 columns, or in none.
            err += 2.0 * (drawn != tc[None, :, g, None]).float().mean(dim=-1)
            width += size
            pos += size
        err = err / width  # mean over features
        return err.min(dim=0).values.numpy().astype(np.float64)

def _threshold(scores: np.ndarray, cfg: PEDMConfig) -> float:
    if cfg.threshold == "quantile":
        return float(np.quantile(scores, cfg.threshold_q))
    if cfg.threshold == "mean_std":
        return float(scores.mean() + cfg.threshold_k * scores.std())
    return float(scores.max())


#: the metrics report of a fitted PEDM on labelled episodes, and its native per-step AUROC
evaluate_pedm = evaluate_peer


# --------------------------------------------------------------------------- benchmark
_ROW = "{:<7} {:<9} {:>9} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>7} {:>7} {:>8} {:>6} {:>6} {:>6} {:>6}"


def _fmt(x: Any) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    return f"{x:.3f}" if isinstance(x, float) else str(x)


def main(argv: Sequence[str] | None = None) -> int:
    """Fit PEDM on a training log, then evaluate each snippet rule on labelled test logs."""
    from oodd_logs.errors import OoddError
    from oodd_logs.io.reader import read_log

    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--train", required=True, help="training log (ID episodes)")
    p.add_argument("--val", required=True, help="validation log (ID episodes)")
    p.add_argument("--test", required=True, nargs="+", help="labelled test log(s)")
    p.add_argument("--snippet-len", type=int, default=PEDMConfig.snippet_len)
    p.add_argument("--context-len", type=int, default=PEDMConfig.context_len)
    p.add_argument("--members", type=int, default=PEDMConfig.ensemble_size)
    p.add_argument("--hidden", type=int, default=PEDMConfig.hidden)
    p.add_argument("--epochs", type=int, default=PEDMConfig.epochs)
    p.add_argument("--particles", type=int, default=PEDMConfig.particles)
    p.add_argument("--aggregate", nargs="+", choices=sorted(AGGREGATES), default=[PEDMConfig.snippet_aggregate])
    p.add_argument("--threshold", nargs="+", choices=["quantile", "mean_std", "max"], default=[PEDMConfig.threshold])
    p.add_argument("--threshold-q", type=float, default=PEDMConfig.threshold_q)
    p.add_argument("--no-actions", action="store_true", help="do not feed actions to the model")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2, help="torch threads (the benchmark machine is shared)")
    p.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    p.add_argument("--out", help="write the JSON document to this file")
    p.add_argument("--smoke", action="store_true", help="a two-member, one-epoch ensemble on Δ = 8, C = 3")
    args = p.parse_args(argv)
    if args.smoke:
        args.members, args.hidden, args.epochs, args.particles = 2, 16, 1, 4
        args.snippet_len, args.context_len, args.threads = 8, 3, 1
    torch.set_num_threads(args.threads)
    rules = []
    try:
        cfg = PEDMConfig(
            ensemble_size=args.members,
            hidden=args.hidden,
            epochs=args.epochs,
            particles=args.particles,
            use_actions=not args.no_actions,
            snippet_len=args.snippet_len,
            context_len=args.context_len,
            snippet_aggregate=args.aggregate[0],
            threshold=args.threshold[0],
            threshold_q=args.threshold_q,
            seed=args.seed,
        )
        train, val = read_log(args.train), read_log(args.val)
        tests = [read_log(t) for t in args.test]
        t0 = time.perf_counter()
        model = PEDM(cfg).fit(
            train.episodes,
            val.episodes,
            observation_space=train.header.observation_space,
            action_space=train.header.action_space,
        )
        fit_s = time.perf_counter() - t0
        test_eps = [e for t in tests for e in t.episodes]
        native = model.native_step_auroc(test_eps)
        # The snippet rule is applied after training: each rule needs only a new threshold.
        for agg in args.aggregate:
            for thr in args.threshold:
                model.config = replace(cfg, snippet_aggregate=agg, threshold=thr)
                model.fit_threshold(val.episodes)
                report, _ = evaluate_pedm(model, test_eps)
                rules.append({"aggregate": agg, "threshold": thr, "value": model.threshold_, "metrics": report})
        model.config = cfg
    except OoddError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    doc: dict[str, Any] = {
        "config": asdict(cfg),
        "train": args.train,
        "val": args.val,
        "test": list(args.test),
        "fit_seconds": round(fit_s, 2),
        "epochs_run": model.epochs_run_,
        "native_step_auroc": None if math.isnan(native) else native,
        "rules": [{**r, "metrics": r["metrics"].to_dict(episodes=False)} for r in rules],
    }
    if args.out:
        emit(json.dumps(doc, indent=2), args.out, echo=False)
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    print(
        f"PEDM B={cfg.ensemble_size} hidden={cfg.hidden}x{cfg.layers} K={cfg.particles} Δ={cfg.snippet_len} "
        f"C={cfg.context_len}: fit {fit_s:.1f} s, {model.epochs_run_} epochs; native per-step AUROC {_fmt(doc['native_step_auroc'])}"
    )
    head = ("agg", "threshold", "value", "OOD-P", "OOD-R", "OOD-F1", "ID-P", "ID-R", "mixFl", "stepAUC")
    head += ("snipAUC", "detected", "dMed", "dP90", "FA-ep", "FA-sn")
    print(_ROW.format(*head))
    for r in rules:
        m = r["metrics"]
        print(
            _ROW.format(
                r["aggregate"],
                r["threshold"],
                f"{r['value']:.4g}",
                _fmt(m.ood.precision),
                _fmt(m.ood.recall),
                _fmt(m.ood.f1),
                _fmt(m.id.precision),
                _fmt(m.id.recall),
                _fmt(m.mixed_flagged_share),
                _fmt(m.step_auroc),
                _fmt(m.snippet_auroc),
                f"{m.num_detected}/{m.num_perturbed_episodes}",
                _fmt(m.delay_median),
                _fmt(m.delay_p90),
                _fmt(m.episode_false_alarm_rate),
                _fmt(m.snippet_false_alarm_rate),
            )  # fmt: skip
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
