"""Named settings for training and fitting: the thesis's, CPU-sized ones, and a tiny one for tests.

Each :class:`Preset` pairs a :class:`~oodd_logs.train.loop.TrainConfig` with the :class:`FitDefaults`
the fit stage (inference masks, detectors) starts from. ``oodd-logs train --preset NAME`` takes the
training half, every CLI option overrides one field; the preset's name is stored in the artifact
so ``fit`` can pick the matching defaults (:func:`fit_defaults_for`).

Why the CPU presets have the sizes they have is measured and written down in ``docs/model.md``
and ``benchmarks/results/model_speed.md``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from oodd_logs.errors import ConfigError
from oodd_logs.io.spaces import SpaceSpec
from oodd_logs.train.config import TrainConfig

__all__ = [
    "FitDefaults", "Preset", "PRESETS", "get_preset", "preset_names", "default_preset_for", "fit_defaults_for",
    "unmasked_range", "training_visible_counts",
]


@dataclass(frozen=True)
class FitDefaults:
    """Defaults of the fit stage (thesis 3.2.2-3.2.3; names as in the thesis's tables A.1-A.4)."""

    num_inf_masks: int  #: M, inference masks kept (one detector each)
    #: fewest visible positions in the reconstruction window of a candidate mask; None: as few as
    #: the training masks left (:func:`unmasked_range`)
    min_unmasked: int | None
    max_unmasked: int | None  #: most visible positions (inclusive); None: as many as the training masks left
    num_per_unmasked: int  #: random candidate masks drawn per visible count
    pwr: float  #: β in ε_adj = N^β · ε (0 = no adjustment)
    detection_err_rate: float  #: share of validation errors taken as low-density (OOD)
    min_error_dist: float  #: intervals narrower than this are dropped (error units)
    #: candidates for exactly these visible counts, each keeping its share of the masks; None: the
    #: min-max range
    visible_counts: tuple[int, ...] | None = None


@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    train: TrainConfig
    fit: FitDefaults

    def train_config(self, **overrides: object) -> TrainConfig:
        """A fresh, validated copy of the training config with ``overrides`` applied; ratios given
        as ``mask_ratios`` are the ratios used (the preset's ``short_mask_ratios`` are dropped)."""
        if "mask_ratios" in overrides and "short_mask_ratios" not in overrides:
            overrides = {**overrides, "short_mask_ratios": None}
        try:
            cfg = dataclasses.replace(self.train, **overrides)
        except TypeError as exc:
            raise ConfigError(f"preset {self.name}: {exc}") from None
        return cfg.validate()


# Classic control (thesis 4.1-4.2): N in [2, 5], rate 0.05 as in the text's figure. Tables A.2-A.3
# are missing, so num_per_unmasked (10), pwr and min_error_dist reuse grid-world-like values.
_CLASSIC_FIT = FitDefaults(
    num_inf_masks=10, min_unmasked=2, max_unmasked=5, num_per_unmasked=10, pwr=0.27,
    detection_err_rate=0.05, min_error_dist=0.05,
)
# Grid world: thesis table A.4, exactly.
_GRID_FIT = FitDefaults(
    num_inf_masks=10, min_unmasked=3, max_unmasked=6, num_per_unmasked=6, pwr=0.27,
    detection_err_rate=0.01, min_error_dist=0.05,
)

# CPU classic control: candidate masks hide from the fewest to the most steps the training masks
# did (which the training run chose by the dynamics' stability), the lowest-error ones kept
# (benchmarks/results/short_masks.md).
_CPU_CLASSIC_FIT = dataclasses.replace(_CLASSIC_FIT, min_unmasked=None, max_unmasked=None)

PRESETS: dict[str, Preset] = {
    p.name: p
    for p in [
        Preset(
            "thesis-classic",
            "thesis sizes for classic control (C=5, R=27, 24 blocks, ratio 0.9); slow on CPU",
            TrainConfig(
                context_len=5, recon_len=27, n_blocks=24, d_model=64, d_ffn=256, mask_ratios=(0.9,),
                lr=1e-3, batch_size=128, epochs=30, stride=1, use_actions=False,
                autocast=True,  # faster at this size on CPUs with bf16 matrix units, same loss (model_speed.md)
            ),
            _CLASSIC_FIT,
        ),
        Preset(
            "thesis-grid",
            "thesis sizes for grid world (C=5, R=8, 48 blocks, ratio 0.8, actions as inputs); slow on CPU",
            TrainConfig(
                context_len=5, recon_len=8, n_blocks=48, d_model=64, d_ffn=256, mask_ratios=(0.8,),
                lr=1e-3, batch_size=128, epochs=30, stride=1, use_actions=True,
            ),
            _GRID_FIT,
        ),
        # A narrow, shallow model: on a CPU budget it reached lower validation loss than deeper
        # ones (docs/model.md), and 6 blocks scan an hour-long log faster than 8
        # while detecting about as well as 8 (benchmarks/results/preset_blocks.md). 12k fresh
        # snippets per epoch make long-episode and short-episode environments cost the same per epoch.
        Preset(
            "cpu-classic",
            "classic control sized to train 200 + 50 episodes in minutes on a CPU",
            TrainConfig(
                # 24 of 27 steps hidden, as the thesis, where the dynamics are stable: a long hidden
                # stretch integrates a small change (MountainCar). Where they more than double a
                # deviation across the window (CartPole's pole), 1, 3 or 5 hidden between visible
                # ones: a long stretch is reconstructed far above the noise there, a short one near
                # it (short_masks.md). 50 epochs: the error kept falling until then.
                context_len=5, recon_len=27, n_blocks=6, d_model=32, d_ffn=128, mask_ratios=(0.9,),
                short_mask_ratios=(0.04, 0.1, 0.2),
                lr=4e-3, batch_size=128, epochs=50, stride=1, val_stride=4, max_epoch_snippets=12_000,
                # the pushes as inputs, never hidden by a mask: a bang-bang controller's pushes cannot
                # be told from the states, and hiding them left an error floor far above the noise
                # that mild mass and force changes sat under (benchmarks/results/action_inputs.md)
                use_actions=True, mask_actions=False,
                # CartPole's pole angle is noisy against its spread; unweighted, its noise was most
                # of the error and hid the cart and pole rates (short_masks.md)
                noise_weighting=True,
                # with the short masks, each state is a linear one-step model rolled from the last
                # visible step plus the network's correction, the network held to the training
                # range: a push burst beyond every training episode then reconstructs near the
                # noise instead of at 100-500x it (alarms.md); over MountainCar's long hidden
                # stretches the rollout drifts and cost it detection (linear_prior.md)
                linear_prior=None,
            ),
            _CPU_CLASSIC_FIT,
        ),
        # lr 1e-3 separated changed dynamics better than 2e-3 at the same validation loss. The grid
        # model overfits 200 short episodes, hence early stopping and 3 blocks, which overfit
        # least over three training seeds (benchmarks/results/gridworld_variants.md).
        Preset(
            "cpu-grid",
            "grid world sized to train 200 + 50 episodes in minutes on a CPU",
            TrainConfig(
                context_len=5, recon_len=8, n_blocks=3, d_model=64, d_ffn=256, mask_ratios=(0.8,),
                lr=1e-3, batch_size=128, epochs=30, early_stop_patience=8, stride=1, use_actions=True,
                # the moves stay visible and each hidden cell starts from the training episodes'
                # transition table rolled from the last visible cell: a turned move is then as
                # improbable as a slip, where the network alone reconstructed 6 hidden cells
                # near chance at p = 0.3 (linear_prior.md)
                mask_actions=False, linear_prior=True,
            ),
            _GRID_FIT,
        ),
        Preset(
            "tiny",
            "for tests: trains toy data in seconds",
            TrainConfig(
                context_len=3, recon_len=5, n_blocks=2, d_model=32, d_ffn=64, mask_ratios=(0.8,),
                lr=3e-3, batch_size=64, epochs=5, stride=1, use_actions=False,
            ),
            FitDefaults(
                num_inf_masks=3, min_unmasked=1, max_unmasked=2, num_per_unmasked=3, pwr=0.0,
                detection_err_rate=0.05, min_error_dist=0.0,
            ),
        ),
    ]
}


def preset_names() -> list[str]:
    return list(PRESETS)


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None


def default_preset_for(observation_space: SpaceSpec) -> str:
    """The CPU preset for a log: ``cpu-grid`` for discrete observations, else ``cpu-classic``."""
    return "cpu-grid" if observation_space.is_discrete else "cpu-classic"


def training_visible_counts(train: TrainConfig) -> tuple[int, ...]:
    """Visible reconstruction steps the training masks left, ``R - num_masked(r)`` for each
    training ratio ``r``, kept within 1 and ``R - 1``, ascending and distinct."""
    from oodd_logs.model.dynamics import num_masked  # torch: only when a range is resolved

    R = train.recon_len
    top = max(1, R - 1)
    return tuple(sorted({min(max(R - num_masked(r, R), 1), top) for r in train.mask_ratios}))


def unmasked_range(train: TrainConfig) -> tuple[int, int]:
    """(fewest, most) of :func:`training_visible_counts`."""
    counts = training_visible_counts(train)
    return counts[0], counts[-1]


def fit_defaults_for(
    preset: str, observation_space: SpaceSpec | None = None, train: TrainConfig | None = None
) -> FitDefaults:
    """Fit defaults of a preset (e.g. ``artifact.preset``); an unknown or empty name falls back to
    the default preset for ``observation_space`` (classic control if that is None too). A visible
    range the preset leaves open (None) follows ``train``'s masks, else the preset's own."""
    if preset in PRESETS:
        name = preset
    elif observation_space is not None:
        name = default_preset_for(observation_space)
    else:
        return _CLASSIC_FIT
    fit = PRESETS[name].fit
    if fit.min_unmasked is None or fit.max_unmasked is None:
        counts = training_visible_counts(train if train is not None else PRESETS[name].train)
        fit = dataclasses.replace(fit, min_unmasked=counts[0], max_unmasked=counts[-1])
    return fit
