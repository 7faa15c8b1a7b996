"""The training run's settings: :class:`TrainConfig`, stored in every artifact.

Its own module, without torch, so the artifact (which stores it), the presets (which name it)
and the training loop (which runs it) each import it without importing one another.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from oodd_logs.errors import ConfigError

__all__ = ["TrainConfig"]


@dataclass
class TrainConfig:
    """Everything that decides a training run. CLI options of ``oodd-logs train`` map onto fields."""

    #: C: steps always visible at the start of a snippet; the history the model reads dynamics from.
    context_len: int = 5
    #: R: steps after the context in which positions are masked and reconstructed.
    recon_len: int = 27
    #: L: gMLP blocks. The thesis used 24 (classic control) / 48 (grid world); on a CPU budget fewer
    #: blocks trained for more steps reached lower validation loss (docs/model.md).
    n_blocks: int = 24
    #: model width; the thesis does not give it. 2-4 feature states did as well at 32 as at 64 (docs/model.md).
    d_model: int = 64
    #: FFN width (even; half of it is gated). 4x d_model as in the gMLP paper.
    d_ffn: int = 256
    #: masking ratios drawn per snippet; the thesis found a single ratio best ((0.9,) / (0.8,)).
    mask_ratios: tuple[float, ...] = (0.9,)
    #: masking ratios that replace ``mask_ratios`` when the training episodes' linearised dynamics
    #: more than double a deviation across the reconstruction window
    #: (:func:`oodd_logs.train.stability.window_growth`): there a long hidden stretch is
    #: reconstructed far above the noise, so training (and the fit's candidates) hide a few steps
    #: between visible ones. Resolved by the training run, which stores the ratios it used and
    #: sets this to None; None: always ``mask_ratios``.
    short_mask_ratios: tuple[float, ...] | None = None
    #: AdamW learning rate; chosen by measurement (docs/model.md).
    lr: float = 1e-3
    #: snippets per step; larger batches run faster per snippet on CPU, too large slows learning.
    batch_size: int = 128
    #: passes over the training snippets (the thesis: 100 MountainCar, 30 CartPole).
    epochs: int = 30
    #: AdamW decoupled weight decay; 0 by default because the data, not the weights, are small.
    weight_decay: float = 0.0
    #: stop after this many epochs without a lower validation loss; None = run all epochs.
    early_stop_patience: int | None = None
    #: steps between training snippet starts; >1 subsamples the heavily overlapping windows of
    #: long episodes (CartPole: ~500 steps) to fit a CPU time budget.
    stride: int = 1
    #: steps between validation snippet starts; validation snippets are fixed for the whole run.
    val_stride: int = 1
    #: cap on training snippets per epoch: a fresh random subset each epoch when there are more.
    #: Windows of long episodes overlap heavily, so this bounds the time per epoch by the budget,
    #: not by the data size (CartPole gives 4x MountainCar's snippets); None = all every epoch.
    max_epoch_snippets: int | None = None
    #: share of each epoch's snippets taken as those with the largest loss when last trained on
    #: (snippets not yet trained on first), the rest drawn uniformly: rare states, such as a
    #: controller's second swing at a velocity limit, are then revisited more often than their
    #: share of the log. 0 = uniform draws only.
    hard_share: float = 0.0
    #: append actions to the tokens as inputs (the thesis did for grid world, not classic control).
    use_actions: bool = False
    #: hide a masked step's action together with its state (the thesis's masking). False keeps
    #: actions visible everywhere, so the model reconstructs each hidden state knowing the pushes
    #: that produced it; only state columns are ever hidden.
    mask_actions: bool = True
    #: weight each continuous state variable's squared error by the inverse of its own error
    #: level, tracked during training (a Gaussian likelihood with one variance per variable): a
    #: variable whose observation noise is large against its spread, like CartPole's pole angle,
    #: then no longer drowns the errors of the others, in the loss and in the detectors' errors.
    noise_weighting: bool = False
    #: Box observation components (flat indices, or names before training resolves them) whose
    #: absolute value the dynamics do not depend on, read relative to the last context step;
    #: None: the ones the training log declares or its environment is known to have (CartPole's
    #: cart position), see :func:`oodd_logs.io.names.invariant_components`.
    relative_features: tuple[int | str, ...] | None = None
    #: predict each state as a least-squares linear one-step model rolled forward from the last
    #: visible step plus the network's correction, with the network's inputs held to the range
    #: of the training tokens, so states beyond every training episode are extrapolated by the
    #: linear dynamics. Applies to logs with continuous states whose actions stay visible;
    #: elsewhere training turns it off. None: exactly when the run trains with
    #: ``short_mask_ratios`` (hidden stretches of a few steps, which a linear step model rolls
    #: over near the noise; over a long stretch it drifts and the network must undo it). The
    #: training run stores what it used.
    linear_prior: bool | None = False
    #: the continuous prior's regressors: "linear" (the previous token and 1) or "poly" (state,
    #: sin / cos of its raw value, squares and their pairwise products, each also times each
    #: action), which follows smooth nonlinear physics over long hidden stretches.
    prior_features: str = "linear"
    #: the network also predicts each hidden state's own error level, and errors count against
    #: it, so stretches that are hard to reconstruct in nominal operation (a car nearly stopping
    #: on a hilltop) need not read as changes. Continuous states only.
    predicted_noise: bool = False
    #: seeds the weights, the shuffling and the training / validation masks.
    seed: int = 0
    #: "auto" (cuda when available), "cpu" or "cuda".
    device: str = "auto"
    #: torch intra-op threads for this run (restored afterwards); None = torch's own setting
    #: (``OMP_NUM_THREADS``, else the cores this process may use). On a machine shared with other
    #: work fewer threads can be faster (benchmarks/results/model_speed.md).
    num_threads: int | None = None
    #: bf16 autocast: faster on CPUs with bf16 matrix units at the thesis sizes, slower at d_model
    #: 32, same loss within a few percent (benchmarks/results/model_speed.md).
    autocast: bool = False
    #: clip the gradient norm (deep residual stacks occasionally spike early); None = no clipping.
    grad_clip: float | None = 1.0
    #: cosine-decay the learning rate to 10% of ``lr`` over the run (steadier final epochs).
    cosine_lr: bool = True

    def __post_init__(self) -> None:
        self.mask_ratios = tuple(float(r) for r in self.mask_ratios)
        if self.short_mask_ratios is not None:
            self.short_mask_ratios = tuple(float(r) for r in self.short_mask_ratios)
        if self.relative_features is not None:
            self.relative_features = tuple(self.relative_features)

    @property
    def snippet_len(self) -> int:
        """Δ = C + R."""
        return self.context_len + self.recon_len

    def validate(self) -> TrainConfig:
        """Raise :class:`ConfigError` naming the first invalid field; returns self."""
        checks = [
            (self.context_len >= 0, "context_len must be >= 0"),
            (self.recon_len >= 1, "recon_len must be >= 1"),
            (self.n_blocks >= 1, "n_blocks must be >= 1"),
            (self.d_model >= 1, "d_model must be >= 1"),
            (self.d_ffn >= 2 and self.d_ffn % 2 == 0, "d_ffn must be even and >= 2"),
            (len(self.mask_ratios) > 0 and all(0 < r <= 1 for r in self.mask_ratios), "mask_ratios must be in (0, 1]"),
            (self.short_mask_ratios is None or (len(self.short_mask_ratios) > 0 and all(
                0 < r <= 1 for r in self.short_mask_ratios)), "short_mask_ratios must be in (0, 1]"),
            (self.lr > 0, "lr must be > 0"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.epochs >= 1, "epochs must be >= 1"),
            (self.weight_decay >= 0, "weight_decay must be >= 0"),
            (self.early_stop_patience is None or self.early_stop_patience >= 1, "early_stop_patience must be >= 1"),
            (self.stride >= 1 and self.val_stride >= 1, "stride and val_stride must be >= 1"),
            (self.max_epoch_snippets is None or self.max_epoch_snippets >= 1, "max_epoch_snippets must be >= 1"),
            (0 <= self.hard_share < 1, "hard_share must be in [0, 1)"),
            (self.device in ("auto", "cpu", "cuda"), "device must be auto, cpu or cuda"),
            (self.num_threads is None or self.num_threads >= 1, "num_threads must be >= 1"),
            (self.grad_clip is None or self.grad_clip > 0, "grad_clip must be > 0"),
            (self.prior_features in ("linear", "poly"), "prior_features must be linear or poly"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(f"invalid training config: {msg}")
        return self

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["mask_ratios"] = list(self.mask_ratios)
        if self.short_mask_ratios is not None:
            d["short_mask_ratios"] = list(self.short_mask_ratios)
        if self.relative_features is not None:
            d["relative_features"] = list(self.relative_features)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Known fields only (an artifact from a newer build may carry more)."""
        names = {f.name for f in fields(cls)}
        known = {k: v for k, v in d.items() if k in names}
        # a model trained before relative features existed read every column as it is
        known.setdefault("relative_features", [])
        known.setdefault("linear_prior", False)
        return cls(**{k: (tuple(v) if k in ("mask_ratios", "short_mask_ratios", "relative_features") and v is not None else v)
                      for k, v in known.items()})
