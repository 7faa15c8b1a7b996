"""Training the dynamics model: config, loop, best-checkpoint selection.

The loop knows nothing model-specific beyond ``model.loss(tokens, mask)``: it cuts episodes into
snippets, draws training masks, steps the optimiser, measures validation loss each epoch with a
fixed seeded set of validation masks (so epochs are comparable), keeps the weights with the lowest
validation loss and stops early on request.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np
import torch

from oodd_logs.errors import ConfigError
from oodd_logs.io.logformat import LogHeader
from oodd_logs.io.reader import Episode
from oodd_logs.model.artifact import Artifact
from oodd_logs.model.dynamics import MaskedDynamics, autocast_context, linear_prior_unsupported, training_masks
from oodd_logs.model.snippets import FeatureEncoder, build_snippets
from oodd_logs.train.config import TrainConfig

__all__ = ["TrainConfig", "EpochStats", "train_model", "train_from_files", "read_training_logs", "resolve_device"]


@dataclass(frozen=True)
class EpochStats:
    """What the progress callback gets after each epoch."""

    epoch: int  #: 1-based
    epochs: int
    train_loss: float  #: mean training loss over the epoch's batches
    val_loss: float  #: whole-snippet loss on the validation set (fixed masks)
    val_masked_error: float  #: same, averaged over masked positions only (what detectors see)
    best: bool  #: lowest validation loss so far
    snippets_per_s: float  #: training throughput this epoch
    seconds: float  #: wall time of the epoch (train + validation)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def resolve_device(device: str) -> torch.device:
    """``auto`` -> cuda when available, else cpu. Asking for cuda without one is a ConfigError."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device cuda requested but torch sees no CUDA device")
    return torch.device(device)


@dataclass
class _ValSet:
    tokens: torch.Tensor  # (V, Δ, F)
    masks: torch.Tensor  # (V, Δ) bool, fixed for the whole run
    batch: int = field(default=1024)


def _evaluate(model: MaskedDynamics, val: _ValSet, use_autocast: bool) -> tuple[float, float]:
    """(whole-snippet loss, masked-positions-only error) on the validation set, per-snippet means."""
    model.eval()
    total, masked, n = 0.0, 0.0, 0
    with torch.inference_mode(), autocast_context(val.tokens.device, use_autocast):
        for i in range(0, len(val.tokens), val.batch):
            t, m = val.tokens[i : i + val.batch], val.masks[i : i + val.batch]
            pred = model(t, m)
            pos = model.position_losses(pred, t, m)  # (b, Δ)
            total += float((pos + model.level_term(pred, m)).mean(dim=1).sum())  # position_nll, pos computed once
            masked += float(((pos * m).sum(dim=1) / m.sum(dim=1)).sum())
            n += len(t)
    return total / n + model.loss_offset(), masked / n


def train_model(
    train_episodes: Sequence[Episode],
    val_episodes: Sequence[Episode],
    header: LogHeader,
    config: TrainConfig,
    progress: Callable[[EpochStats], None] | None = None,
    *,
    preset: str = "",
) -> Artifact:
    """Fit the feature encoder and train a :class:`MaskedDynamics` model.

    Args:
        train_episodes, val_episodes: episodes of normal operation (all from logs with ``header``'s spaces).
        header: the logs' header; its spaces and env id go into the artifact.
        config: the run's settings.
        progress: called after every epoch.
        preset: name of the preset the config came from (recorded in the artifact; fit uses it
            to pick its defaults).

    Returns:
        The artifact, holding the weights with the lowest validation loss (``inference`` unset).
    """
    config = resolve_relative(config.validate(), header)
    if not train_episodes:
        raise ConfigError("no training episodes")
    config, growth = resolve_horizon(config, train_episodes, header)
    if not val_episodes:
        raise ConfigError("no validation episodes (validation picks the checkpoint to keep)")
    dev = resolve_device(config.device)
    old_threads = torch.get_num_threads()
    if config.num_threads is not None:
        torch.set_num_threads(config.num_threads)
    try:
        artifact = _train(train_episodes, val_episodes, header, config, progress, preset, dev)
    finally:
        torch.set_num_threads(old_threads)
    if growth is not None:
        artifact.summary["window_growth"] = growth  # what chose the masking ratios
    return artifact


def resolve_horizon(config: TrainConfig, episodes: Sequence[Episode], header: LogHeader) -> tuple[TrainConfig, float | None]:
    """``config`` with its ``short_mask_ratios`` applied or dropped and its ``linear_prior``
    resolved, and the window growth that decided them (:func:`oodd_logs.train.stability.window_growth`; None when not measured)."""
    from oodd_logs.train.stability import UNSTABLE_GROWTH, window_growth

    if config.short_mask_ratios is None:  # nothing to choose: None follows the (absent) short masks
        return dataclasses.replace(config, linear_prior=bool(config.linear_prior)), None
    growth = window_growth(episodes, header.observation_space, header.action_space, config.recon_len)
    short = growth is not None and growth > UNSTABLE_GROWTH
    ratios = config.short_mask_ratios if short else config.mask_ratios
    prior = short if config.linear_prior is None else config.linear_prior
    return dataclasses.replace(config, mask_ratios=ratios, short_mask_ratios=None, linear_prior=prior), growth


def resolve_relative(config: TrainConfig, header: LogHeader) -> TrainConfig:
    """``config`` with ``relative_features`` as sorted flat indices: names and indices given are
    checked against the log's observation components; None becomes what the log declares or its
    environment is known for (:func:`oodd_logs.io.names.invariant_components`)."""
    from oodd_logs.io.names import invariant_components

    obs_names, _ = header.component_names
    space = header.observation_space
    wanted = config.relative_features
    if wanted is None:
        wanted = tuple(invariant_components(header.metadata, header.env_id, space, obs_names))
    if wanted and space.is_discrete:
        raise ConfigError("relative features need a Box observation; this log's observation is discrete")
    out = set()
    for item in wanted:
        if isinstance(item, str) and item not in obs_names and item.isdigit():
            item = int(item)
        if isinstance(item, str):
            if item not in obs_names:
                raise ConfigError(f"relative feature {item!r} is not an observation component "
                                  f"(the log has {', '.join(obs_names)})")
            item = obs_names.index(item)
        if not 0 <= int(item) < len(obs_names):
            raise ConfigError(f"relative feature index {item} is out of range (the observation has {len(obs_names)} components)")
        out.add(int(item))
    return dataclasses.replace(config, relative_features=tuple(sorted(out)))


def _train(
    train_episodes: Sequence[Episode],
    val_episodes: Sequence[Episode],
    header: LogHeader,
    config: TrainConfig,
    progress: Callable[[EpochStats], None] | None,
    preset: str,
    dev: torch.device,
) -> Artifact:
    D = config.snippet_len
    encoder = FeatureEncoder(header.observation_space, header.action_space, use_actions=config.use_actions)
    encoder.fit(train_episodes)
    train_set = build_snippets(train_episodes, encoder, D, config.stride)
    val_set = build_snippets(val_episodes, encoder, D, config.val_stride)
    for name, s, eps in (("training", train_set, train_episodes), ("validation", val_set, val_episodes)):
        if len(s) == 0:
            longest = max(e.num_observations for e in eps)
            raise ConfigError(
                f"no {name} snippets: every {name} episode is shorter than the snippet length {D} "
                f"(longest has {longest} observations); lower context_len/recon_len"
            )

    # Independent streams for weights, shuffling, training masks and validation masks, so changing
    # e.g. the number of epochs does not change the validation masks.
    seeds = np.random.SeedSequence(config.seed).spawn(4)
    weight_gen = torch.Generator().manual_seed(int(seeds[0].generate_state(1)[0]))
    shuffle_rng = np.random.default_rng(seeds[1])
    mask_rng = np.random.default_rng(seeds[2])
    val_rng = np.random.default_rng(seeds[3])

    if config.linear_prior and linear_prior_unsupported(encoder, config.mask_actions, config.context_len):
        config = replace(config, linear_prior=False)
    model = MaskedDynamics.from_config(encoder, config, generator=weight_gen).to(dev)
    prior_fit = model.fit_prior(torch.from_numpy(train_set.snippets).to(dev)) if model.linear_prior else None
    prior_key = "prior_accuracy" if encoder.layout.groups else "prior_r2"
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)

    x_train = torch.from_numpy(train_set.snippets).to(dev)  # (S, Δ, F)
    val = _ValSet(
        torch.from_numpy(val_set.snippets).to(dev),
        torch.from_numpy(
            training_masks(len(val_set), config.context_len, config.recon_len, config.mask_ratios, val_rng)
        ).to(dev),
    )
    S_all, B = len(x_train), config.batch_size
    S = min(S_all, config.max_epoch_snippets or S_all)  # snippets per epoch
    steps_per_epoch = math.ceil(S / B)
    total_steps = steps_per_epoch * config.epochs

    def lr_at(step: int) -> float:
        if not config.cosine_lr:
            return config.lr
        frac = min(1.0, step / max(1, total_steps))
        return config.lr * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * frac)))

    # each training snippet's loss when last trained on (inf: not yet), for hard_share's draws
    last_loss = np.full(S_all, np.inf) if config.hard_share > 0 else None
    history: list[dict[str, Any]] = []
    best_loss, best_state, best_epoch, since_best = math.inf, None, 0, 0
    step = 0
    t_start = time.perf_counter()
    for epoch in range(1, config.epochs + 1):
        model.train()
        t0 = time.perf_counter()
        perm = torch.from_numpy(_epoch_draw(S_all, S, config.hard_share, last_loss, shuffle_rng)).to(dev)
        masks = torch.from_numpy(
            training_masks(S, config.context_len, config.recon_len, config.mask_ratios, mask_rng)
        ).to(dev)  # (S, Δ), one per snippet, fresh each epoch
        loss_sum = torch.zeros((), device=dev)  # summed on the device: no host sync per step on a GPU
        for i in range(0, S, B):
            idx = perm[i : i + B]
            for g in opt.param_groups:
                g["lr"] = lr_at(step)
            with autocast_context(dev, config.autocast):
                if last_loss is None:
                    loss = model.loss(x_train[idx], masks[i : i + B])
                else:
                    per = model.loss(x_train[idx], masks[i : i + B], per_snippet=True)
                    # without the noise-level term, which moves during the run and is the same for all
                    last_loss[idx.cpu().numpy()] = per.detach().float().cpu().numpy() - model.loss_offset()
                    loss = per.mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            opt.step()
            loss_sum += loss.detach() * len(idx)
            step += 1
        train_time = time.perf_counter() - t0
        val_loss, val_masked = _evaluate(model, val, config.autocast)
        improved = val_loss < best_loss
        if improved:
            best_loss, best_epoch, since_best = val_loss, epoch, 0
            best_state = copy.deepcopy({k: v.detach().cpu() for k, v in model.state_dict().items()})
        else:
            since_best += 1
        stats = EpochStats(
            epoch=epoch,
            epochs=config.epochs,
            train_loss=float(loss_sum) / S,
            val_loss=val_loss,
            val_masked_error=val_masked,
            best=improved,
            snippets_per_s=S / train_time if train_time > 0 else float("inf"),
            seconds=time.perf_counter() - t0,
        )
        history.append(stats.to_dict())
        if progress is not None:
            progress(stats)
        if not math.isfinite(stats.train_loss):
            raise ConfigError(f"training diverged at epoch {epoch} (loss {stats.train_loss}); lower lr")
        if config.early_stop_patience is not None and since_best >= config.early_stop_patience:
            break

    assert best_state is not None
    model.load_state_dict(best_state)
    model.eval()
    return Artifact(
        config=config,
        encoder=encoder,
        header=header,
        model=model,
        history=history,
        preset=preset,
        summary={
            "epochs_run": len(history),
            "best_epoch": best_epoch,
            "best_val_loss": best_loss,
            "train_snippets": int(S_all),
            "epoch_snippets": int(S),
            "val_snippets": int(len(val_set)),
            "too_short_train": len(train_set.too_short),
            "too_short_val": len(val_set.too_short),
            "seconds": time.perf_counter() - t_start,
            "device": str(dev),
            "parameters": model.num_parameters(),
            **({prior_key: prior_fit} if prior_fit is not None else {}),
        },
    )


def _epoch_draw(n_all: int, n: int, hard_share: float, last_loss: np.ndarray | None, rng: np.random.Generator) -> np.ndarray:
    """One epoch's training snippet order: ``n`` of ``n_all`` drawn uniformly, or with
    ``hard_share`` of them the snippets of largest ``last_loss`` (ties in random order) and the
    rest uniformly from the others."""
    if last_loss is None:
        return rng.permutation(n_all)[:n]
    order = rng.permutation(n_all)
    ranked = order[np.argsort(-last_loss[order], kind="stable")]
    n_hard = min(n, int(round(hard_share * n)))
    rest = rng.permutation(ranked[n_hard:])[: n - n_hard]
    return rng.permutation(np.concatenate([ranked[:n_hard], rest]))


def read_training_logs(
    files: Sequence[str],
    role: str,
    reference: tuple[str, LogHeader] | None = None,
    warn: Callable[[str], None] | None = None,
    spec: Any = None,
) -> tuple[list[Episode], tuple[str, LogHeader]]:
    """Read logs and check that all have the same spaces as ``reference`` (the first file read).

    ``spec`` (a :class:`~oodd_logs.io.logspec.LogSpec`) reads logs other tools recorded; None reads
    oodd-logs' own format.

    Returns:
        the episodes of all files, and ``(file, header)`` of the reference.
    """
    from oodd_logs.io.foreign import read_any
    from oodd_logs.model.artifact import spaces_compatible

    episodes: list[Episode] = []
    for f in files:
        log = read_any(f, spec)
        for w in log.report.warnings:
            if warn is not None:
                warn(w if w.startswith(str(f)) else f"{f}: {w}")
        if reference is None:
            reference = (str(f), log.header)
        ref_file, ref = reference
        for what, a, b in (
            ("observation", log.header.observation_space, ref.observation_space),
            ("action", log.header.action_space, ref.action_space),
        ):
            if not spaces_compatible(a, b):
                da = a.describe() if a is not None else "none"
                db = b.describe() if b is not None else "none"
                raise ConfigError(f"{f}: {what} space {da} differs from {ref_file}'s ({db}); train on logs of one environment")
        if not log.episodes:
            raise ConfigError(f"{f}: no episodes to {role} on")
        episodes.extend(log.episodes)
    assert reference is not None
    return episodes, reference


def _files_label(files: Sequence[str]) -> str:
    return str(files[0]) if len(files) == 1 else f"{files[0]} and {len(files) - 1} more"


def train_from_files(
    train_files: Sequence[str],
    val_files: Sequence[str],
    *,
    preset: str = "auto",
    overrides: dict[str, Any] | None = None,
    progress: Callable[[EpochStats], None] | None = None,
    warn: Callable[[str], None] | None = None,
    spec: Any = None,
) -> Artifact:
    """Read training and validation logs, pick the preset, apply overrides, train.

    Args:
        train_files, val_files: episode logs; all must share the first file's spaces.
        preset: a name from :mod:`oodd_logs.train.presets`, or ``auto`` (``cpu-grid`` for discrete
            observations, ``cpu-classic`` otherwise).
        overrides: TrainConfig fields to set over the preset (None values ignored).
        progress: per-epoch callback.
        warn: receives reader warnings (damaged files, salvage), each naming its file.
        spec: how to read logs other tools recorded (:class:`~oodd_logs.io.logspec.LogSpec` or its
            dict form); its rate is fixed on the first training log and it is stored in the
            artifact, so fit and scan read logs the same way. None: oodd-logs' own logs.
    """
    from oodd_logs.io.foreign import resolve_rate
    from oodd_logs.io.logspec import resolve_spec
    from oodd_logs.train.presets import default_preset_for, get_preset

    if not train_files:
        raise ConfigError("no training logs given")
    if not val_files:
        raise ConfigError("no validation logs given (--val)")
    spec = resolve_rate(resolve_spec(spec), train_files[0])  # one step grid for every log of the run
    train_eps, ref = read_training_logs(train_files, "train", None, warn, spec)
    val_eps, _ = read_training_logs(val_files, "validate", ref, warn, spec)
    header = ref[1]
    name = default_preset_for(header.observation_space) if preset == "auto" else preset
    overrides = dict(overrides or {})
    bad = set(overrides) - {f.name for f in fields(TrainConfig)}
    if bad:
        raise ConfigError(f"unknown training option(s): {', '.join(sorted(bad))}")
    config = get_preset(name).train_config(**overrides)
    if config.use_actions and header.action_space is None:
        if overrides.get("use_actions"):
            raise ConfigError(f"{ref[0]}: the log records no actions, so they cannot be inputs; train without --actions")
        # the preset's choice, not the user's: a log without actions trains on the states alone
        config = replace(config, use_actions=False)
        if warn is not None:
            warn(f"{ref[0]}: the log records no actions; training on the states alone")
    try:
        artifact = train_model(train_eps, val_eps, header, config, progress, preset=name)
    except ConfigError as exc:  # name the logs: "no training snippets", "diverged" are about them
        raise ConfigError(f"training on {_files_label(train_files)} (validation {_files_label(val_files)}): {exc}") from None
    artifact.log_spec = spec.to_dict() if spec is not None else None
    return artifact
