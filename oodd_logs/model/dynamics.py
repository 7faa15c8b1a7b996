"""The dynamics module (thesis 3.2.1): masked reconstruction of snippets with the gMLP.

:class:`MaskedDynamics` wraps the network of :mod:`oodd_logs.model.gmlp` with the feature layout of a
:class:`~oodd_logs.model.snippets.FeatureEncoder`. It owns

* **masking**: a mask has one bit per step (``True`` = masked); masked tokens are set to zero and
  every token gets one extra channel holding its mask bit;
* **the loss**: per position, MSE averaged over the continuous state features plus cross-entropy
  averaged over the discrete state groups (the two add when a state has both). Action columns are
  inputs only. Training averages it over the whole snippet (visible positions included); the
  detectors average it over the masked positions only (:meth:`MaskedDynamics.masked_errors`);
* **inference**: :func:`snippet_errors` (numpy in, numpy out, batched over masks) and
  :meth:`MaskedDynamics.reconstruct`.

Shapes: ``B`` snippets, ``M`` masks, ``Δ`` snippet length, ``F`` token width, ``O`` output width.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from oodd_logs.errors import ConfigError
from oodd_logs.io.spaces import DISCRETE
from oodd_logs.model.gmlp import GMLP
from oodd_logs.model.snippets import FeatureEncoder

#: Bytes of one chunk's widest activation (the ``U`` output, rows x Δ x d_ffn float32) that a CPU
#: forward pass in :meth:`MaskedDynamics.masked_errors` aims for: about one core's L2 cache, so
#: the chunk's activations stay in it (benchmarks/results/chunk_size.md).
CPU_CHUNK_BYTES = 4 << 20
GPU_CHUNK_ROWS = 16384
#: share of the way ``noise_var`` moves to a training batch's error level per step (a time
#: constant of 100 steps, about one epoch of the CPU presets)
NOISE_MOMENTUM = 0.01

#: a predicted log error level is held within this bound (a factor of about 400 either way), so
#: that no position can be written off entirely nor dominate the loss on its own
LOG_SCALE_BOUND = 6.0

#: one-step prior feature maps: ``linear`` (state, action, 1) or ``poly`` (a closed library of
#: products of state, sin / cos of the raw state and squares, each also times each action)
PRIOR_FEATURES = ("linear", "poly")
#: ``poly`` leaves out the pairwise products above this many base columns (4 per state)
_MAX_PAIR_BASE = 48

__all__ = ["MaskedDynamics", "PRIOR_FEATURES", "linear_prior_unsupported", "snippet_errors", "mask_residuals",
           "fit_whitening", "cpu_chunk_rows", "training_masks", "num_masked", "check_masks", "autocast_context"]


def linear_prior_unsupported(encoder: Any, mask_actions: bool, context_len: int) -> str | None:
    """Why a model over ``encoder``'s features cannot use the one-step prior, or None when it
    can: the prior rolls continuous states forward with a linear map, or one discrete state with
    a transition table per action, from a visible step with the recorded actions."""
    lay = encoder.layout
    continuous = lay.num_continuous > 0 and not lay.groups
    discrete = lay.num_continuous == 0 and len(lay.groups) == 1
    if not (continuous or discrete):
        return "needs continuous (Box) states or one discrete state"
    if discrete and lay.action_width and (encoder.action_space is None or encoder.action_space.kind != DISCRETE):
        return "needs a Discrete action (or none) for a discrete state's transition table"
    if mask_actions and lay.action_width:
        return "needs actions that masks never hide (or no actions)"
    if context_len < 1:
        return "needs a context step (context_len >= 1) to roll forward from"
    return None


def cpu_chunk_rows(snippet_len: int, d_ffn: int, itemsize: int = 4) -> int:
    """(snippet, mask) rows per CPU forward pass: :data:`CPU_CHUNK_BYTES` of ``U`` output at
    ``itemsize`` bytes a number (4 float32, 2 bf16), 32 to 4096."""
    return int(min(4096, max(32, CPU_CHUNK_BYTES // (itemsize * snippet_len * d_ffn))))


def num_masked(ratio: float, recon_len: int) -> int:
    """Masked positions for a masking ratio: ``round(ratio * R)`` (half up), at least 1, at most R."""
    return int(min(recon_len, max(1, np.floor(ratio * recon_len + 0.5))))


def training_masks(
    num: int, context_len: int, recon_len: int, ratios: Sequence[float], rng: np.random.Generator
) -> np.ndarray:
    """Random training masks: ``(num, C + R)`` bool, ``True`` = masked.

    Per mask a ratio is drawn uniformly from ``ratios`` and ``num_masked(ratio, R)`` positions of
    the reconstruction window are masked at random; the ``C`` context positions are never masked.
    """
    ratios = np.asarray(ratios, dtype=np.float64)
    if ratios.size == 0 or np.any((ratios <= 0) | (ratios > 1)):
        raise ConfigError(f"mask ratios must be in (0, 1], got {ratios.tolist()}")
    counts = np.array([num_masked(r, recon_len) for r in ratios])[rng.integers(0, len(ratios), size=num)]  # (num,)
    keys = rng.random((num, recon_len))  # (num, R)
    rank = np.argsort(np.argsort(keys, axis=1), axis=1)  # (num, R): a uniformly random permutation per row
    out = np.zeros((num, context_len + recon_len), dtype=bool)
    out[:, context_len:] = rank < counts[:, None]
    return out


def check_masks(masks: torch.Tensor | np.ndarray, context_len: int, snippet_len: int) -> None:
    """Raise :class:`ConfigError` unless ``masks`` is ``(M, Δ)``, masks no context position and
    masks at least one position per row."""
    shape = tuple(masks.shape)
    if len(shape) != 2 or shape[1] != snippet_len:
        raise ConfigError(f"masks must have shape (M, {snippet_len}), got {shape}")
    m = masks.cpu().numpy() if isinstance(masks, torch.Tensor) else np.asarray(masks)
    m = m.astype(bool)
    if m[:, :context_len].any():
        rows = np.flatnonzero(m[:, :context_len].any(axis=1)).tolist()
        raise ConfigError(f"mask(s) {rows} mask context positions (the first {context_len} steps are always visible)")
    if not m.any(axis=1).all():
        rows = np.flatnonzero(~m.any(axis=1)).tolist()
        raise ConfigError(f"mask(s) {rows} mask nothing; an error on masked positions needs at least one")


def autocast_context(device: torch.device | str, enabled: bool) -> contextlib.AbstractContextManager[Any]:
    """bf16 autocast on ``device`` when ``enabled`` (matmuls in bf16, losses stay float32)."""
    if not enabled:
        return contextlib.nullcontext()
    dev = torch.device(device).type
    return torch.autocast(device_type=dev, dtype=torch.bfloat16)


class MaskedDynamics(nn.Module):
    """Masked-reconstruction dynamics model over snippets of ``Δ = C + R`` tokens.

    Args:
        encoder: the fitted feature encoder; gives the layout (which columns are targets) and the
            standardisation used by :meth:`reconstruct`. Not part of the state dict (the artifact
            stores its plain dict).
        context_len: ``C``, always-visible leading positions.
        recon_len: ``R``.
        n_blocks, d_model, d_ffn: the gMLP's size (see :class:`~oodd_logs.model.gmlp.GMLP`).
        mask_actions: a masked step hides its action columns too; False hides only state columns,
            so actions stay visible inputs at every step.
        noise_weighting: divide each continuous state variable's squared error by its error level
            (the buffer ``noise_var``, a running mean of that variable's squared error over the
            training batches), so every variable counts in units of its own noise.
        relative: continuous state columns the dynamics do not depend on the absolute value of (a
            cart's position on a flat track): the network reads them relative to the last context
            step and its predictions get that value back, so a position the training episodes
            never reached reads like any other.
        linear_prior: predict each state as a least-squares linear one-step model rolled forward
            from the last visible step (the buffer ``prior_w``, set by :meth:`fit_prior`) plus
            the network's correction, and hold the network's inputs to the range the training
            tokens spanned (``input_lo`` / ``input_hi``): a state beyond that range is then
            extrapolated by the linear dynamics instead of by a network that never saw it. Needs
            continuous states only, a context step, and actions that masks never hide.
        prior_features: the continuous prior's regressors: ``linear`` (the previous token and 1)
            or ``poly`` (of the previous state ``s``: ``s``, ``sin``/``cos`` of its raw value,
            ``s²`` and their pairwise products, each also times each action column), which holds
            smooth nonlinear physics such as a pendulum's ``sin θ`` or a hill's slope, so a long
            hidden stretch rolls forward without the drift of a linear map. Its nonlinear terms
            read the state held to the training range; the linear term extrapolates beyond it.
        predicted_noise: the network also predicts, per position, each continuous state's error
            level against ``noise_var`` (a log level, the last outputs), and every squared error
            at a hidden position counts against it; training adds the log level, so the loss
            stays a Gaussian likelihood. A hidden stretch whose reconstruction is uncertain
            however well the model knows the dynamics (a car that nearly stops on a hilltop) can
            then score like the rest of nominal operation instead of like a change.
        generator: seeds the initial weights.
    """

    @classmethod
    def from_config(cls, encoder: Any, config: Any, generator: torch.Generator | None = None) -> MaskedDynamics:
        """The network a :class:`~oodd_logs.train.loop.TrainConfig` describes, for ``encoder``'s features."""
        return cls(
            encoder,
            context_len=config.context_len,
            recon_len=config.recon_len,
            n_blocks=config.n_blocks,
            d_model=config.d_model,
            d_ffn=config.d_ffn,
            mask_actions=getattr(config, "mask_actions", True),
            noise_weighting=getattr(config, "noise_weighting", False),
            relative=tuple(getattr(config, "relative_features", None) or ()),
            linear_prior=bool(getattr(config, "linear_prior", False)),
            prior_features=getattr(config, "prior_features", "linear"),
            predicted_noise=bool(getattr(config, "predicted_noise", False)),
            generator=generator,
        )

    def __init__(
        self,
        encoder: FeatureEncoder,
        *,
        context_len: int,
        recon_len: int,
        n_blocks: int,
        d_model: int,
        d_ffn: int,
        mask_actions: bool = True,
        noise_weighting: bool = False,
        relative: Sequence[int] = (),
        linear_prior: bool = False,
        prior_features: str = "linear",
        predicted_noise: bool = False,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        if context_len < 0 or recon_len < 1:
            raise ConfigError(f"context_len must be >= 0 and recon_len >= 1 (got {context_len}, {recon_len})")
        self.encoder = encoder
        self.layout = encoder.layout
        self.context_len = int(context_len)
        self.recon_len = int(recon_len)
        self.snippet_len = self.context_len + self.recon_len
        self.arch = {"n_blocks": int(n_blocks), "d_model": int(d_model), "d_ffn": int(d_ffn)}
        lay = self.layout
        self.mask_actions = bool(mask_actions) or lay.action_width == 0
        # per token column: 1 where a mask hides it (state columns, and action columns when masked)
        self.register_buffer("_hidden_cols", torch.ones(lay.token_width), persistent=False)
        self.predicted_noise = bool(predicted_noise) and lay.num_continuous > 0
        self.net = GMLP(
            d_in=lay.token_width + 1,
            d_out=lay.output_width + (lay.num_continuous if self.predicted_noise else 0),
            seq_len=self.snippet_len,
            n_blocks=n_blocks,
            d_model=d_model,
            d_ffn=d_ffn,
            generator=generator,
        )
        self._n_cont = lay.num_continuous
        # Box states are the first num_continuous token columns (FeatureEncoder puts them there).
        assert lay.continuous == tuple(range(self._n_cont))
        self._groups = list(zip(lay.groups, lay.output_groups(), strict=True))  # ((token_col, size), (output_col, size))
        self.noise_weighting = bool(noise_weighting) and self._n_cont > 0
        if self.noise_weighting:
            self.register_buffer("noise_var", torch.ones(self._n_cont))
        self.relative = tuple(sorted({int(i) for i in relative}))
        if self.relative:
            if any(not 0 <= i < self._n_cont for i in self.relative):
                raise ConfigError(f"relative features {list(self.relative)} must be continuous state columns 0-{self._n_cont - 1}")
            if self.context_len < 1:
                raise ConfigError("relative features need a context step (context_len >= 1) to be relative to")
            self.register_buffer("_rel_cols", torch.zeros(lay.token_width), persistent=False)
        self.linear_prior = bool(linear_prior)
        if self.linear_prior:
            why = linear_prior_unsupported(encoder, self.mask_actions, self.context_len)
            if why:
                raise ConfigError(f"linear prior: {why}")
            if self._groups:  # log transition probabilities per action (the last row: no action)
                size = self._groups[0][0][1]
                self.register_buffer("prior_logp", torch.full((lay.action_width + 1, size, size), -math.log(size)))
            else:
                self.register_buffer("input_lo", torch.full((lay.token_width,), -torch.inf))
                self.register_buffer("input_hi", torch.full((lay.token_width,), torch.inf))
        if prior_features not in PRIOR_FEATURES:
            raise ConfigError(f"prior features must be one of {', '.join(PRIOR_FEATURES)}, got {prior_features!r}")
        self.prior_features = prior_features if self.linear_prior and not self._groups else "linear"
        if self.linear_prior and not self._groups:
            if self.prior_features == "linear":
                self.register_buffer("prior_w", torch.zeros(lay.token_width + 1, self._n_cont))
            else:
                c, A = self._n_cont, lay.action_width
                n_feat = self._poly_width(c)
                self.register_buffer("prior_w", torch.zeros(n_feat + 1, (A + 1) * c))  # (1, φ) x (1, actions) x state
                self.register_buffer("prior_mu", torch.zeros(n_feat))
                self.register_buffer("prior_sd", torch.ones(n_feat))
                self.register_buffer("prior_raw", torch.tensor(np.stack([encoder.obs_std_[:c], encoder.obs_mean_[:c]]), dtype=torch.float32))
                pairs = n_feat - 4 * c  # filled by reset_column_buffers
                self.register_buffer("_pair_i", torch.zeros(pairs, dtype=torch.long), persistent=False)
                self.register_buffer("_pair_j", torch.zeros(pairs, dtype=torch.long), persistent=False)
        self.reset_column_buffers()

    @staticmethod
    def _poly_width(c: int) -> int:
        """Columns of the ``poly`` feature map of ``c`` continuous states (without the constant)."""
        base = 4 * c
        return base + (base * (base + 1) // 2 if base <= _MAX_PAIR_BASE else 0)

    def reset_column_buffers(self) -> None:
        """Fill the column buffers that follow from the layout (not stored in the state dict): call
        it again after ``to_empty``, which leaves them uninitialised."""
        lay = self.layout
        with torch.no_grad():
            self._hidden_cols.fill_(1.0)
            if not self.mask_actions:
                self._hidden_cols[lay.action_slice] = 0.0
            if self.relative:
                self._rel_cols.zero_()
                self._rel_cols[list(self.relative)] = 1.0
            if self.prior_features == "poly" and len(self._pair_i):
                iu, ju = torch.triu_indices(4 * self._n_cont, 4 * self._n_cont)
                self._pair_i.copy_(iu)
                self._pair_j.copy_(ju)

    # ----------------------------------------------------------------- core
    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Predictions for every position: ``(B, Δ, O)`` float32.

        Args:
            tokens: ``(B, Δ, F)`` float32 tokens.
            mask: ``(B, Δ)`` bool, ``True`` = masked (its token is hidden from the network).
        """
        return self._predict(self.net, tokens, mask)

    def _predict(self, net: GMLP, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` through ``net`` (this model's network or a copy of it in another dtype)."""
        tokens, ref = self._relative(tokens)
        m = mask.to(tokens.dtype).unsqueeze(-1)  # (B, Δ, 1)
        keep = 1.0 - m if self.mask_actions else 1.0 - m * self._hidden_cols.to(tokens.dtype)  # (B, Δ, 1 or F)
        x = torch.cat([self._held(tokens) * keep, m], dim=-1)  # (B, Δ, F + 1): hidden columns are zero, the last channel is the mask bit
        pred = net(x).float()  # (B, Δ, O); float so losses stay float32 under autocast
        if self.linear_prior:
            pred = self._add_prior(pred, self.prior(tokens, mask))
        return self._absolute(pred, ref)

    # ----------------------------------------------------------------- linear prior
    def _held(self, tokens: torch.Tensor) -> torch.Tensor:
        """The network's view of ``tokens``: with the linear prior, each column held to the range
        the training tokens spanned; unchanged without it."""
        if not self.linear_prior or self._groups:
            return tokens
        return torch.clamp(tokens, self.input_lo.to(tokens.dtype), self.input_hi.to(tokens.dtype))

    def _add_prior(self, pred: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        """Predictions plus the prior: added to the continuous outputs, or as log probabilities to
        the discrete state's logits (which follow the continuous outputs, none here)."""
        if self._groups:
            return pred + prior
        c = self._n_cont
        return torch.cat([pred[..., :c] + prior, pred[..., c:]], dim=-1)

    def _action_index(self, tokens: torch.Tensor) -> torch.Tensor:
        """Each token's action as an index of the transition table, ``tokens.shape[:-1]`` long:
        its one-hot action column, or the last row where it has none (an episode's final step,
        or a log without actions)."""
        A = self.layout.action_width
        if not A:
            return torch.zeros(tokens.shape[:-1], dtype=torch.long, device=tokens.device)
        act = tokens[..., self.layout.action_slice]
        return torch.where(act.sum(dim=-1) > 0, act.argmax(dim=-1), torch.full_like(act[..., 0], A, dtype=torch.long))

    def _discrete_prior(self, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The transition table rolled over hidden steps: ``(B, Δ, K)`` log probabilities of the
        discrete state's cells (a visible step's own cell has probability 1)."""
        (col, size), _ = self._groups[0]
        t32 = tokens.float()
        cells = t32[..., col : col + size]  # (B, Δ, K) one-hot
        A = self.layout.action_width
        a_idx = self._action_index(t32)  # (B, Δ)
        table = self.prior_logp.exp()  # (A + 1, K, K): row = current cell, column = next cell
        flat = table.permute(1, 0, 2).reshape(size, -1)  # (K, (A + 1)·K)
        hidden = mask.unsqueeze(-1)
        probs = [cells[:, 0]]
        for t in range(1, self.snippet_len):
            nxt = (probs[-1] @ flat).view(-1, A + 1, size)  # (B, A + 1, K): next-cell probabilities under each action
            step = nxt.gather(1, a_idx[:, t - 1].view(-1, 1, 1).expand(-1, 1, size)).squeeze(1)
            probs.append(torch.where(hidden[:, t], step, cells[:, t]))
        return torch.stack(probs, dim=1).clamp_min(1e-6).log()

    def prior(self, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The linear prior's state predictions ``(B, Δ, c)`` float32: a visible step's own state, a
        masked step's state rolled forward by ``prior_w`` from the previous step's prediction
        and action. ``tokens (B, Δ, F)`` in the network's frame (relative columns applied),
        ``mask (B, Δ)`` bool."""
        if self._groups:
            return self._discrete_prior(tokens, mask)
        t32 = tokens.float()
        truth = t32[..., : self._n_cont].transpose(0, 1)  # (Δ, B, c)
        drive = self._drive(t32).transpose(0, 1)
        return self._roll(truth, drive, mask.t().unsqueeze(-1), mask.any(dim=0)).transpose(0, 1)

    def prior_per_mask(self, tokens: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
        """:meth:`prior` of every snippet under every mask, ``(b·M, Δ, c)`` float32 (row ``i·M + j``
        for snippet ``i`` under mask ``j``): the actions' part is computed once per snippet, not
        once per mask."""
        b, D, Fw = tokens.shape
        M = masks.shape[0]
        if self._groups:
            rows = tokens.unsqueeze(1).expand(b, M, D, Fw).reshape(b * M, D, Fw)
            return self._discrete_prior(rows, masks.unsqueeze(0).expand(b, M, D).reshape(b * M, D))
        c = self._n_cont
        t32 = tokens.float()
        truth = t32[..., :c].transpose(0, 1).unsqueeze(2)  # (Δ, b, 1, c)
        drive = self._drive(t32).transpose(0, 1).unsqueeze(2)  # (Δ, b, 1, c)
        states = self._roll(truth, drive, masks.t().reshape(D, 1, M, 1), masks.any(dim=0))  # (Δ, b, M, c)
        return states.permute(1, 2, 0, 3).reshape(b * M, D, c)

    def _drive(self, tokens: torch.Tensor) -> torch.Tensor:
        """What every step's prediction of the next state takes from its action, computed once
        per snippet: for ``linear`` the action and intercept term ``(B, Δ, c)``, for ``poly`` the
        weights ``(1, action columns)`` ``(B, Δ, A + 1)`` of the per-action maps."""
        B, D, Fw = tokens.shape
        c = self._n_cont
        if self.prior_features == "poly":
            return torch.cat([tokens.new_ones(B, D, 1), tokens[..., c:]], dim=-1)
        w = self.prior_w
        return torch.addmm(w[-1], tokens[..., c:].reshape(B * D, Fw - c), w[c:-1]).view(B, D, c)

    def _poly(self, states: torch.Tensor) -> torch.Tensor:
        """The ``poly`` feature map of states ``(..., c)`` in the network's frame, standardised with
        the training statistics and led by a constant column: ``(..., 1 + width)``."""
        held = torch.clamp(states, self.input_lo[: self._n_cont], self.input_hi[: self._n_cont])
        raw = held * self.prior_raw[0] + self.prior_raw[1]
        base = torch.cat([held, torch.sin(raw), torch.cos(raw), held * held], dim=-1)
        feats = torch.cat([states, base[..., self._n_cont :], base[..., self._pair_i] * base[..., self._pair_j]], dim=-1)
        feats = (feats - self.prior_mu) / self.prior_sd
        return torch.cat([feats.new_ones(*feats.shape[:-1], 1), feats], dim=-1)

    def _step(self, states: torch.Tensor, drive: torch.Tensor) -> torch.Tensor:
        """One step of the prior from ``states (..., c)`` with that step's ``drive`` (:meth:`_drive`)."""
        c = self._n_cont
        if self.prior_features == "linear":
            return torch.matmul(states, self.prior_w[:c]) + drive
        per_action = torch.matmul(self._poly(states), self.prior_w)  # (..., (A + 1)·c)
        per_action = per_action.unflatten(-1, (-1, c))
        return (per_action * drive.unsqueeze(-1)).sum(dim=-2)

    def _roll(self, truth: torch.Tensor, drive: torch.Tensor, hidden: torch.Tensor, rolled: torch.Tensor) -> torch.Tensor:
        """The prior's rollout, time first: ``truth (Δ, ..., c)`` and ``drive`` (:meth:`_drive`), ``hidden``
        ``(Δ, ..., 1)`` broadcasting against them, ``rolled (Δ,)`` whether any row hides that step
        (the others are their own truth). Returns ``(Δ, *broadcast shape, c)``."""
        shape = torch.broadcast_shapes(truth.shape[1:], hidden.shape[1:])
        states = [truth[0].expand(shape)]
        for t, roll in enumerate(rolled.tolist()[1:], start=1):
            if not roll:
                states.append(truth[t].expand(shape))
                continue
            step = self._step(states[-1], drive[t - 1])
            states.append(torch.where(hidden[t], step, truth[t]))
        return torch.stack(states)

    @torch.no_grad()
    def _fit_transition_table(self, tokens: torch.Tensor, pseudo_count: float = 1.0) -> float:
        """``prior_logp`` from the training snippets' transition counts per action, each row
        smoothed by ``pseudo_count`` spread evenly over the cells (a row never seen is uniform).
        Returns the share of transitions whose most likely next cell is the one observed."""
        (col, size), _ = self._groups[0]
        A = self.layout.action_width
        cur = tokens[:, :-1, col : col + size].argmax(dim=-1).reshape(-1)
        nxt = tokens[:, 1:, col : col + size].argmax(dim=-1).reshape(-1)
        a_idx = self._action_index(tokens[:, :-1]).reshape(-1)
        counts = torch.zeros(A + 1, size, size, dtype=torch.float64, device=tokens.device)
        counts.index_put_((a_idx, cur, nxt), torch.ones_like(cur, dtype=torch.float64), accumulate=True)
        counts += pseudo_count / size
        probs = counts / counts.sum(dim=-1, keepdim=True)
        self.prior_logp.copy_(probs.log().float())
        return float((probs[a_idx, cur].argmax(dim=-1) == nxt).double().mean())

    @torch.no_grad()
    def fit_prior(self, tokens: torch.Tensor, max_pairs: int = 200_000, ridge: float = 1e-6) -> float:
        """Fit the prior on training snippets ``(S, Δ, F)``: for continuous states ``prior_w`` by
        ridge least squares of each step's state on the previous token, and the network's input
        range, returning the one-step R² over the state columns; for a discrete state the
        transition table (:meth:`_fit_transition_table`), returning its one-step accuracy."""
        if self._groups:
            return self._fit_transition_table(tokens.float())
        t, _ = self._relative(tokens.float())
        c = self._n_cont
        flat = t.reshape(-1, t.shape[-1])
        self.input_lo.copy_(flat.min(dim=0).values)
        self.input_hi.copy_(flat.max(dim=0).values)
        x = t[:, :-1].reshape(-1, t.shape[-1])
        y = t[:, 1:, :c].reshape(-1, c).double()
        if len(x) > max_pairs:
            keep = torch.linspace(0, len(x) - 1, max_pairs, device=x.device).long()
            x, y = x[keep], y[keep]
        design = self._design(x)
        n, width = len(y), design(0, 1).shape[1]
        gram = torch.zeros(width, width, dtype=torch.float64, device=x.device)
        rhs = torch.zeros(width, c, dtype=torch.float64, device=x.device)
        for i in range(0, n, 16_384):
            d = design(i, i + 16_384)
            gram += d.T @ d
            rhs += d.T @ y[i : i + 16_384]
        w = torch.linalg.solve(gram + ridge * n * torch.eye(width, dtype=torch.float64, device=x.device), rhs)  # (width, c)
        if self.prior_features == "linear":
            self.prior_w.copy_(w.float())
        else:  # rows: (feature, action weight) pairs -> columns: (action weight, state)
            self.prior_w.copy_(w.view(-1, x.shape[1] - c + 1, c).reshape(self.prior_w.shape).float())
        # the residual sum of squares from the same sums: |y - Dw|² = y·y - 2 w·Dᵀy + wᵀ DᵀD w
        resid = float((y * y).sum() - 2 * (w * rhs).sum() + (w * (gram @ w)).sum())
        total = float((y - y.mean(dim=0)).pow(2).sum().clamp_min(1e-30))
        return 1.0 - max(resid, 0.0) / total

    def _design(self, x: torch.Tensor) -> Callable[[int, int], torch.Tensor]:
        """The prior's least-squares design over previous tokens ``x (N, F)``, as a function of a
        row range (float64): ``(token, 1)`` for ``linear``; for ``poly`` every standardised
        feature times every action weight ``(1, action columns)``, whose statistics it sets."""
        c = self._n_cont
        if self.prior_features == "linear":
            return lambda i, j: torch.cat([x[i:j], x.new_ones(len(x[i:j]), 1)], dim=1).double()
        self.prior_mu.zero_()
        self.prior_sd.fill_(1.0)
        sample = self._poly(x[:, :c])[:, 1:].double()
        mu, sd = sample.mean(dim=0), sample.std(dim=0)
        self.prior_mu.copy_(mu.float())
        self.prior_sd.copy_(torch.where(sd > 1e-6 * mu.abs().clamp_min(1.0), sd, torch.ones_like(sd)).float())
        drive = torch.cat([x.new_ones(len(x), 1), x[:, c:]], dim=1)

        def rows(i: int, j: int) -> torch.Tensor:
            f = self._poly(x[i:j, :c]).double()
            return (f.unsqueeze(-1) * drive[i:j].double().unsqueeze(1)).flatten(1)

        return rows

    def _relative(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``tokens`` with the relative columns minus their value at the last context step, and
        that value ``(B, 1, F)`` (zero in the other columns); unchanged and None without them."""
        if not self.relative:
            return tokens, None
        ref = tokens[:, self.context_len - 1 : self.context_len] * self._rel_cols.to(tokens.dtype)
        return tokens - ref, ref

    def _absolute(self, pred: torch.Tensor, ref: torch.Tensor | None) -> torch.Tensor:
        """Predictions ``(B, Δ, O)`` with the reference of :meth:`_relative` added back (the
        relative columns are continuous, so their outputs are the same first columns)."""
        if ref is None:
            return pred
        c = self._n_cont
        return torch.cat([pred[..., :c] + ref[..., :c].to(pred.dtype), pred[..., c:]], dim=-1)

    def _visible_cols(self) -> int:
        """Trailing token columns that masks never hide (the action columns when actions stay visible)."""
        return 0 if self.mask_actions else self.layout.action_width

    @property
    def num_state_variables(self) -> int:
        """State variables the model reconstructs: one per continuous feature, one per discrete group."""
        return self._n_cont + len(self._groups)

    def log_scale(self, pred: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, Δ, c)`` predicted log error level of each continuous state against ``noise_var``
        (held within ``±LOG_SCALE_BOUND``); zeros without :attr:`predicted_noise`. With ``mask``
        ``(B, Δ)``, zero at the visible positions: a level says how well a hidden state can be
        reconstructed, and a visible state's prediction is its own input."""
        c = self._n_cont
        if not self.predicted_noise:
            return pred.new_zeros(*pred.shape[:-1], c)
        s = LOG_SCALE_BOUND * torch.tanh(pred[..., -c:].float() / LOG_SCALE_BOUND)
        return s if mask is None else s * mask.unsqueeze(-1).to(s.dtype)

    def level_term(self, pred: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor | float:
        """The likelihood's variance term per position ``(B, Δ)``: the mean predicted log level
        with :attr:`predicted_noise`, else 0."""
        return self.log_scale(pred, mask).mean(dim=-1) if self.predicted_noise else 0.0

    def position_nll(self, pred: torch.Tensor, tokens: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-position training loss ``(B, Δ)``: :meth:`position_losses` plus :meth:`level_term`."""
        return self.position_losses(pred, tokens, mask) + self.level_term(pred, mask)

    def position_losses(self, pred: torch.Tensor, tokens: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-position loss ``(B, Δ)``: MSE over continuous state features (mean) + CE over
        discrete state groups (mean); targets are the state columns of ``tokens``. ``mask``: the
        hidden positions, where predicted error levels apply (all positions when None)."""
        return self._position_terms(pred, tokens, False, mask)[0]

    def _position_terms(
        self, pred: torch.Tensor, tokens: torch.Tensor, per_variable: bool, mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The per-position loss ``(B, Δ)`` and, when ``per_variable``, each state variable's own
        term ``(B, Δ, V)`` (squared error or cross-entropy), taken from the same tensors so the
        loss itself is computed exactly as without them."""
        B, D = tokens.shape[:2]
        total = torch.zeros(B, D, device=tokens.device, dtype=torch.float32)
        parts: list[torch.Tensor] = []
        c = self._n_cont
        if c:
            sq = (pred[..., :c] - tokens[..., :c].float()).pow(2)  # (B, Δ, c)
            if self.noise_weighting:
                sq = sq / self.noise_var
            if self.predicted_noise:
                sq = sq * torch.exp(-self.log_scale(pred, mask))
            total = total + sq.mean(dim=-1)  # (B, Δ)
            if per_variable:
                parts.append(sq)
        if self._groups:
            ce = torch.zeros_like(total)
            for (tcol, size), (ocol, _) in self._groups:
                logits = pred[..., ocol : ocol + size].reshape(-1, size)  # (B·Δ, size)
                target = tokens[..., tcol : tcol + size].argmax(dim=-1).reshape(-1)  # (B·Δ,)
                term = F.cross_entropy(logits, target, reduction="none").view(B, D)
                ce = ce + term
                if per_variable:
                    parts.append(term.unsqueeze(-1))
            total = total + ce / len(self._groups)
        if not per_variable:
            return total, None
        return total, parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)

    def loss(self, tokens: torch.Tensor, mask: torch.Tensor, *, per_snippet: bool = False) -> torch.Tensor:
        """Training loss: the per-position loss averaged over the WHOLE snippet (visible positions
        included, as the thesis does) and the batch. Scalar; with ``per_snippet``, ``(B,)``, each
        snippet's own (their mean is the scalar loss).

        With noise weighting, a call in training mode first moves ``noise_var`` 1% of the way to
        this batch's squared error per variable, and the loss adds :meth:`loss_offset`, so it is
        the Gaussian negative log-likelihood whose minimum over ``noise_var`` is that error level."""
        pred = self(tokens, mask)
        if self.noise_weighting and self.training:
            c = self._n_cont
            with torch.no_grad():
                level = (pred[..., :c].detach() - tokens[..., :c].float()).pow(2).mean(dim=(0, 1))  # (c,)
                self.noise_var.lerp_(level.clamp_min(1e-12), NOISE_MOMENTUM)
        pos = self.position_nll(pred, tokens, mask)
        loss = pos.mean(dim=1) if per_snippet else pos.mean()
        return loss + self.noise_var.log().mean() if self.noise_weighting else loss

    def loss_offset(self) -> float:
        """The log-variance half of the noise-weighted loss, the mean of ``log noise_var``; 0 without
        weighting. Added to the weighted errors it makes losses under different levels comparable."""
        return float(self.noise_var.log().mean()) if self.noise_weighting else 0.0

    def inference_net(self, precision: str = "fp32") -> GMLP:
        """The network that computes ``precision``'s errors: :attr:`net` for fp32, for bf16 its
        :meth:`~oodd_logs.model.gmlp.GMLP.bf16_copy`, made once and remade when a weight changes."""
        if precision == "fp32":
            return self.net
        if precision != "bf16":
            raise ConfigError(f"precision must be fp32 or bf16, got {precision!r}")
        key = tuple((p.data_ptr(), p._version, p.device) for p in self.net.parameters())
        cached = self.__dict__.get("_bf16_net")  # a plain attribute: not a submodule, not in the state dict
        if cached is None or cached[0] != key:
            cached = (key, self.net.bf16_copy())
            self.__dict__["_bf16_net"] = cached
        return cached[1]

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state.pop("_bf16_net", None)  # remade on demand; a pickled model stays its weights only
        return state

    def masked_errors(
        self, tokens: torch.Tensor, masks: torch.Tensor, *, chunk_rows: int | None = None, per_variable: bool = False,
        precision: str = "fp32",
    ) -> Any:
        """Each snippet's error under each mask, on MASKED positions only: ``(B, M)`` float32.

        The same loss as training, averaged over the masked positions of each mask. All ``B·M``
        (snippet, mask) pairs go through the network as one batch of ``(B·M, Δ, F)``, cut into
        chunks of at most ``chunk_rows`` rows. Default on CPU: :func:`cpu_chunk_rows` (chunks whose
        activations stay in a core's cache), on a GPU
        :data:`GPU_CHUNK_ROWS`. Grad mode is the caller's.

        With ``per_variable`` it returns ``(errors, variable_errors)``: the same errors, bit for
        bit, and each state variable's term averaged over the masked positions and then over the
        masks, ``(B, V)`` float32 (:attr:`num_state_variables`), from the same forward pass.

        Args:
            tokens: ``(B, Δ, F)``.
            masks: ``(M, Δ)`` bool; may not mask context positions and must mask >= 1 position.
            precision: ``fp32``, or ``bf16``: the network of :meth:`inference_net` (activations
                in bf16, predictions and losses in float32).
        """
        check_masks(masks, self.context_len, self.snippet_len)
        net = self.inference_net(precision)
        masks = masks.to(device=tokens.device, dtype=torch.bool)
        B, D, Fw = tokens.shape
        M = masks.shape[0]
        cpu = tokens.device.type == "cpu"
        if chunk_rows is None:
            chunk_rows = cpu_chunk_rows(D, self.arch["d_ffn"], 2 if precision == "bf16" else 4) if cpu else GPU_CHUNK_ROWS
        per = max(1, chunk_rows // M)  # snippets per chunk
        counts = masks.sum(dim=1).to(torch.float32)  # (M,)
        fast = not torch.is_grad_enabled() and not torch.is_autocast_enabled(tokens.device.type)
        out = []
        var_out = []
        # (M·Δ,): each mask's mean over its masked steps, then the mean over the masks, as one weighted sum
        weights = (masks.to(torch.float32) / counts[:, None] / M).reshape(-1)
        for i in range(0, B, per):
            t = tokens[i : i + per]  # (b, Δ, F)
            b = t.shape[0]
            x = t.unsqueeze(1).expand(b, M, D, Fw).reshape(b * M, D, Fw)  # (b·M, Δ, F): the targets
            if fast:  # the encoder and block 1's per-token half once per snippet, not per mask
                t_in, ref = self._relative(t)
                pred = net.forward_masked(self._held(t_in), masks, visible_cols=self._visible_cols(),
                                          masked_only=True).float()  # (b·M, Δ, O), zeros where visible
                if self.linear_prior:
                    pred = self._add_prior(pred, self.prior_per_mask(t_in, masks))
                if ref is not None:  # (b, 1, F) -> (b·M, 1, F): each snippet's reference for each of its masks
                    pred = self._absolute(pred, ref.unsqueeze(1).expand(b, M, 1, Fw).reshape(b * M, 1, Fw))
            else:
                pred = self._predict(net, x, masks.unsqueeze(0).expand(b, M, D).reshape(b * M, D))
            pos, parts = self._position_terms(pred, x, per_variable)
            pos = pos.view(b, M, D)  # (b, M, Δ)
            out.append((pos * masks).sum(dim=-1) / counts)  # (b, M)
            if parts is not None:
                # (b·M, Δ, V) -> (b, V, M·Δ) -> (b, V): one reduction over the innermost axis, so a
                # snippet's value does not depend on the other snippets of its chunk (a pool's blocks
                # give a serial scan's values bit for bit); elementwise, so autocast leaves it in float32
                rows = parts.view(b, M, D, -1).permute(0, 3, 1, 2).reshape(b, -1, M * D)
                var_out.append((rows * weights).sum(dim=-1))
        if not out:
            errors = torch.zeros(0, M, device=tokens.device)
            if per_variable:
                return errors, torch.zeros(0, self.num_state_variables, device=tokens.device)
            return errors
        if per_variable:
            return torch.cat(out), torch.cat(var_out)
        return torch.cat(out)

    def reconstruct(self, tokens: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
        """Decoded state predictions ``(B, Δ, obs_flat)`` float64, in raw observation units:
        continuous features un-standardised with the encoder's statistics, discrete groups as the
        value of their most likely cell. ``mask``: ``(B, Δ)`` or ``(Δ,)`` bool."""
        if mask.dim() == 1:
            mask = mask.unsqueeze(0).expand(tokens.shape[0], -1)
        with torch.inference_mode():
            pred = self(tokens, mask.to(tokens.device)).cpu()  # (B, Δ, O)
        c = self._n_cont
        cont = pred[..., :c].numpy().astype(np.float64)
        cells = np.stack(
            [pred[..., ocol : ocol + size].argmax(dim=-1).numpy() for _, (ocol, size) in self._groups], axis=-1
        ) if self._groups else np.zeros((*pred.shape[:2], 0), dtype=np.int64)
        return self.encoder.decode_state(cont, cells)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def snippet_errors(
    model: MaskedDynamics,
    snippets: np.ndarray,
    masks: np.ndarray,
    *,
    batch_size: int = 512,
    device: str | torch.device | None = None,
    autocast: bool = False,
    progress: Callable[[int], None] | None = None,
    per_variable: bool = False,
    precision: str = "fp32",
    whitening: Sequence[tuple[np.ndarray, np.ndarray] | None] | None = None,
) -> Any:
    """Error of every snippet under every mask (masked positions only): ``(S, M)`` float64.

    With ``whitening`` (per mask the mean and precision of nominal residual vectors,
    :func:`fit_whitening`; None for a mask that keeps its plain error) a mask's error is instead
    the Mahalanobis norm per dimension of its residuals (:func:`mask_residuals`), from one forward
    pass per whitened mask.

    With ``per_variable`` it returns ``(errors, variable_errors)``, the second ``(S, V)`` float64:
    each state variable's error, averaged over masked positions and masks, from the same forward
    passes (:meth:`MaskedDynamics.masked_errors`); the errors are the same bit for bit.

    Args:
        model: the dynamics model (put in eval mode here).
        snippets: ``(S, Δ, F)`` tokens (from :func:`~oodd_logs.model.snippets.make_snippets`).
        masks: ``(M, Δ)`` bool, ``True`` = masked.
        batch_size: snippets moved to the device at a time; the forward passes inside are cut
            into chunks of efficient size (see :meth:`MaskedDynamics.masked_errors`).
        device: where to run; default the model's device.
        autocast: bf16 autocast around fp32 weights (see ``benchmarks/results/model_speed.md``).
        progress: called with the number of snippets done after each batch (for progress displays).
        precision: ``fp32`` or ``bf16``, the network :meth:`MaskedDynamics.masked_errors` runs;
            a fitted model's errors are those of the precision it was fitted at.
    """
    snippets = np.asarray(snippets, dtype=np.float32)
    masks_np = np.asarray(masks, dtype=bool)
    check_masks(masks_np, model.context_len, model.snippet_len)
    if snippets.ndim != 3 or snippets.shape[1:] != (model.snippet_len, model.layout.token_width):
        raise ConfigError(
            f"snippets must have shape (S, {model.snippet_len}, {model.layout.token_width}), got {snippets.shape}"
        )
    dev = torch.device(device) if device is not None else model.device
    if dev != model.device:
        model = model.to(dev)
    model.eval()
    M = masks_np.shape[0]
    if whitening is not None:
        return _whitened_errors(model, snippets, masks_np, whitening, dev, batch_size, precision, per_variable, progress)
    out = np.zeros((len(snippets), M), dtype=np.float64)
    var_out = np.zeros((len(snippets), model.num_state_variables), dtype=np.float64) if per_variable else None
    m = torch.from_numpy(masks_np).to(dev)
    with torch.inference_mode(), autocast_context(dev, autocast):
        for i in range(0, len(snippets), batch_size):
            t = torch.from_numpy(snippets[i : i + batch_size]).to(dev)
            if var_out is None:
                out[i : i + len(t)] = model.masked_errors(t, m, precision=precision).double().cpu().numpy()
            else:
                e, v = model.masked_errors(t, m, per_variable=True, precision=precision)
                out[i : i + len(t)] = e.double().cpu().numpy()
                var_out[i : i + len(t)] = v.double().cpu().numpy()
            if progress is not None:
                progress(i + len(t))
    return out if var_out is None else (out, var_out)


def mask_residuals(model: MaskedDynamics, tokens: torch.Tensor, mask: torch.Tensor, precision: str = "fp32") -> torch.Tensor:
    """``(B, H·c)`` float32 residuals (prediction minus observation) of the continuous states at
    the ``H`` hidden steps of ``mask (Δ,)``, step by step, each variable in units of its error
    level (``noise_var`` where the model weights by it, times the predicted level with
    :attr:`~MaskedDynamics.predicted_noise`)."""
    if model._groups:
        raise ConfigError("whitened errors need continuous (Box) states only")
    c = model._n_cont
    out = model._predict(model.inference_net(precision), tokens, mask.expand(len(tokens), -1))
    r = (out[..., :c] - tokens[..., :c].float())
    if model.predicted_noise:
        r = r * torch.exp(-0.5 * model.log_scale(out))
    r = r[:, mask]
    if model.noise_weighting:
        r = r / model.noise_var.sqrt()
    return r.reshape(len(tokens), -1)


def _whitened_errors(model: MaskedDynamics, snippets: np.ndarray, masks: np.ndarray,
                     whitening: Sequence[tuple[np.ndarray, np.ndarray] | None], dev: torch.device, batch_size: int,
                     precision: str, per_variable: bool, progress: Callable[[int], None] | None) -> Any:
    """:func:`snippet_errors` with whitening: per whitened mask the residuals' Mahalanobis norm
    per dimension; a mask without an entry keeps its plain error (all such masks in one call of
    the shared-pass path). The per-variable errors are the plain mean squares of every mask's
    residuals, averaged over masks."""
    if len(whitening) != len(masks):
        raise ConfigError(f"whitening has {len(whitening)} entries for {len(masks)} masks")
    plain = [j for j, w in enumerate(whitening) if w is None]
    white = [j for j, w in enumerate(whitening) if w is not None]
    c = model._n_cont
    out = np.zeros((len(snippets), len(masks)), dtype=np.float64)
    var_out = np.zeros((len(snippets), model.num_state_variables), dtype=np.float64) if per_variable else None
    if plain:
        res = snippet_errors(model, snippets, masks[plain], batch_size=batch_size, device=dev,
                             per_variable=per_variable, precision=precision,
                             progress=None if white else progress)
        e, v = res if per_variable else (res, None)
        out[:, plain] = e
        if var_out is not None:
            var_out += v * (len(plain) / len(masks))
    if not white:
        return out if var_out is None else (out, var_out)
    stats = [(j, torch.as_tensor(np.asarray(whitening[j][0]), dtype=torch.float32, device=dev),
              torch.as_tensor(np.asarray(whitening[j][1]), dtype=torch.float32, device=dev)) for j in white]
    m = torch.from_numpy(masks).to(dev)
    with torch.inference_mode():
        for i in range(0, len(snippets), batch_size):
            t = torch.from_numpy(snippets[i : i + batch_size]).to(dev)
            for j, mu, prec in stats:
                r = mask_residuals(model, t, m[j], precision)
                d = r - mu
                out[i : i + len(t), j] = ((d @ prec) * d).sum(dim=1).double().cpu().numpy() / max(r.shape[1], 1)
                if var_out is not None:
                    var_out[i : i + len(t), :c] += r.view(len(t), -1, c).pow(2).mean(dim=1).double().cpu().numpy() / len(masks)
            if progress is not None:
                progress(i + len(t))
    return out if var_out is None else (out, var_out)


def fit_whitening(model: MaskedDynamics, snippets: np.ndarray, masks: np.ndarray, *, shrink: float = 0.05,
                  batch_size: int = 512, device: str | torch.device | None = None,
                  precision: str = "fp32") -> list[tuple[np.ndarray, np.ndarray]]:
    """Per mask, the mean ``(H·c,)`` and precision ``(H·c, H·c)`` float32 of the residual vectors
    of nominal ``snippets``, the covariance shrunk by ``shrink`` times its mean variance on the
    diagonal: the directions nominal windows share (a rollout's offset from a noisy start) then
    count little, what no nominal window shows counts fully."""
    dev = torch.device(device) if device is not None else model.device
    model = model.to(dev).eval()
    m = torch.from_numpy(np.asarray(masks, dtype=bool)).to(dev)
    out = []
    with torch.inference_mode():
        for j in range(len(m)):
            r = torch.cat([mask_residuals(model, torch.from_numpy(np.asarray(snippets[i : i + batch_size], dtype=np.float32)).to(dev),
                                          m[j], precision).double()
                           for i in range(0, len(snippets), batch_size)])
            if len(r) < 2:
                raise ConfigError(f"whitening needs at least 2 validation snippets, got {len(r)}")
            mu = r.mean(dim=0)
            cov = torch.cov((r - mu).T).reshape(r.shape[1], r.shape[1])
            cov += shrink * cov.diagonal().mean().clamp_min(1e-12) * torch.eye(len(cov), dtype=cov.dtype, device=dev)
            out.append((mu.float().cpu().numpy(), torch.linalg.inv(cov).float().cpu().numpy()))
    return out
