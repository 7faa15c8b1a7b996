"""Step tokens and snippets: how episodes become the model's input.

A **token** is one step of one episode as a feature vector: the observation's features, then (when
actions are used) the action's features. Continuous (Box) features are standardised with the mean
and standard deviation of the training data; Discrete and MultiDiscrete values are one-hot encoded
(one group per component). The final observation of an episode has no action: its action features
are all zeros (for a one-hot action that is "no action", for a standardised one it is the training
mean), which the model sees at exactly one position of the last snippet of an episode.

A **snippet** is ``Δ = C + R`` consecutive tokens of one episode (``C`` context steps, then ``R``
reconstruction steps). Snippets never cross episode boundaries: :func:`make_snippets` works on the
tokens of one episode at a time, and an episode with fewer than ``Δ`` observations gives none.

Only state columns are reconstruction targets; action columns are inputs only. :class:`FeatureLayout`
says which columns are which and how the model's output is laid out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oodd_logs.errors import ConfigError, LogFormatError
from oodd_logs.io.reader import Episode
from oodd_logs.io.spaces import BOX, DISCRETE, SpaceSpec

__all__ = [
    "FeatureLayout",
    "FeatureEncoder",
    "SnippetSet",
    "snippet_starts",
    "make_snippets",
    "build_snippets",
]

#: A feature whose training standard deviation is below this is constant: it is centred but not
#: scaled, so a value that was constant in training but moves at scan time still shows up.
_MIN_STD = 1e-6


@dataclass(frozen=True)
class FeatureLayout:
    """Which token columns are what, and how the decoder's output is laid out.

    Token columns: ``[0, state_width)`` are state, ``[state_width, token_width)`` are action.
    Decoder output columns: the continuous state features first (one per entry of
    ``continuous``), then the logits of each discrete state group, in order.

    Attributes:
        state_width: number of state columns in a token.
        action_width: number of action columns (0 when actions are not used).
        continuous: token column of each continuous state feature (the MSE targets).
        groups: ``(first_column, size)`` of each one-hot state group (the cross-entropy targets).
    """

    state_width: int
    action_width: int
    continuous: tuple[int, ...]
    groups: tuple[tuple[int, int], ...]

    @property
    def token_width(self) -> int:
        """``F``: columns of a token (state + action)."""
        return self.state_width + self.action_width

    @property
    def num_continuous(self) -> int:
        return len(self.continuous)

    @property
    def output_width(self) -> int:
        """Columns of the decoder output: continuous features + logits of every group."""
        return len(self.continuous) + sum(size for _, size in self.groups)

    @property
    def state_slice(self) -> slice:
        return slice(0, self.state_width)

    @property
    def action_slice(self) -> slice:
        return slice(self.state_width, self.token_width)

    def output_groups(self) -> list[tuple[int, int]]:
        """``(first_output_column, size)`` of each group's logits in the decoder output."""
        out, pos = [], len(self.continuous)
        for _, size in self.groups:
            out.append((pos, size))
            pos += size
        return out


def _space_width(space: SpaceSpec) -> int:
    return space.encoded_size


def _one_hot(values: np.ndarray, space: SpaceSpec, what: str) -> np.ndarray:
    """``(n, *shape)`` integer values -> ``(n, sum(group_sizes))`` float32 one-hot."""
    n = len(values)
    flat = np.asarray(values).reshape(n, -1).astype(np.int64)
    if space.kind == DISCRETE:
        flat = flat - space.start
    sizes = np.asarray(space.group_sizes, dtype=np.int64)
    bad = (flat < 0) | (flat >= sizes[None, :])
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raw = int(flat[row, col] + (space.start if space.kind == DISCRETE else 0))
        raise LogFormatError(f"{what} value {raw} at step {int(row)} is outside {space.describe()}")
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    out = np.zeros((n, int(sizes.sum())), dtype=np.float32)
    out[np.arange(n)[:, None], offsets[None, :] + flat] = 1.0
    return out


class FeatureEncoder:
    """Turns episodes into standardised, one-hot step tokens; fit on training episodes.

    Args:
        observation_space: the logs' observation space.
        action_space: the logs' action space, or None when the logs record no actions.
        use_actions: append action features to each token (inputs only, never targets).

    Learned state (after :meth:`fit`): ``obs_mean_``, ``obs_std_`` (flat Box observation
    features; empty for discrete observations) and ``act_mean_``, ``act_std_`` (same for a Box
    action space).
    """

    def __init__(self, observation_space: SpaceSpec, action_space: SpaceSpec | None, *, use_actions: bool = False):
        if use_actions and action_space is None:
            raise ConfigError("use_actions is set but the logs record no actions; train without actions")
        self.observation_space = observation_space
        self.action_space = action_space
        self.use_actions = bool(use_actions)
        self.obs_mean_: np.ndarray | None = None
        self.obs_std_: np.ndarray | None = None
        self.act_mean_: np.ndarray | None = None
        self.act_std_: np.ndarray | None = None

    # ----------------------------------------------------------------- layout
    @property
    def layout(self) -> FeatureLayout:
        obs = self.observation_space
        sw = _space_width(obs)
        aw = _space_width(self.action_space) if self.use_actions and self.action_space is not None else 0
        if obs.kind == BOX:
            return FeatureLayout(sw, aw, tuple(range(sw)), ())
        groups, pos = [], 0
        for size in obs.group_sizes:
            groups.append((pos, int(size)))
            pos += int(size)
        return FeatureLayout(sw, aw, (), tuple(groups))

    @property
    def token_width(self) -> int:
        return self.layout.token_width

    @property
    def is_fitted(self) -> bool:
        return self.obs_mean_ is not None

    def feature_names(self) -> list[str]:
        """One name per token column, e.g. ``obs/0``, ``obs/3=1`` (one-hot), ``act=2``."""
        return _names("obs", self.observation_space) + (
            _names("act", self.action_space) if self.layout.action_width else []
        )

    # ----------------------------------------------------------------- fit
    def fit(self, episodes: Sequence[Episode]) -> FeatureEncoder:
        """Learn the standardisation of continuous features from training episodes.

        Every observation (including each episode's final one) counts once; every action once.
        """
        obs_space, act_space = self.observation_space, self.action_space
        if obs_space.kind == BOX:
            self.obs_mean_, self.obs_std_ = _moments([e.observations for e in episodes], obs_space.flat_size)
        else:
            self.obs_mean_, self.obs_std_ = np.zeros(0, np.float64), np.zeros(0, np.float64)
        if self.use_actions and act_space is not None and act_space.kind == BOX:
            acts = [e.actions for e in episodes if e.actions is not None]
            self.act_mean_, self.act_std_ = _moments(acts, act_space.flat_size)
        else:
            self.act_mean_, self.act_std_ = np.zeros(0, np.float64), np.zeros(0, np.float64)
        return self

    def _check_fitted(self) -> None:
        if not self.is_fitted:
            raise RuntimeError("FeatureEncoder.encode() before fit()")

    # ----------------------------------------------------------------- encode / decode
    def encode(self, episode: Episode) -> np.ndarray:
        """Tokens of one episode: ``(n + 1, F)`` float32, state features then action features.

        Row ``t`` holds observation ``t`` and the action taken from it; the last row (final
        observation) has zero action features.
        """
        return self.encode_arrays(episode.observations, episode.actions, what=f"episode {episode.episode_id}")

    def encode_arrays(self, observations: np.ndarray, actions: np.ndarray | None = None, *, what: str = "") -> np.ndarray:
        """Same as :meth:`encode` from arrays: observations ``(n + 1, *obs_shape)``, actions ``(n, *act_shape)``."""
        self._check_fitted()
        obs = np.asarray(observations)
        n_obs = len(obs)
        lay = self.layout
        out = np.zeros((n_obs, lay.token_width), dtype=np.float32)
        label = f"{what}: observation" if what else "observation"
        if self.observation_space.kind == BOX:
            flat = obs.reshape(n_obs, -1).astype(np.float64)
            if flat.shape[1] != lay.state_width:
                raise LogFormatError(f"{label} has {flat.shape[1]} features, the model expects {lay.state_width}")
            out[:, lay.state_slice] = (flat - self.obs_mean_) / self.obs_std_
        else:
            out[:, lay.state_slice] = _one_hot(obs, self.observation_space, label)
        if lay.action_width:
            if actions is None:
                raise LogFormatError(f"{what or 'episode'} has no actions, but the model was trained with actions")
            act = np.asarray(actions)
            if len(act) != n_obs - 1:
                raise LogFormatError(f"{what or 'episode'}: {len(act)} actions for {n_obs} observations (expected one fewer)")
            space = self.action_space
            assert space is not None
            alabel = f"{what}: action" if what else "action"
            if space.kind == BOX:
                flat = act.reshape(len(act), -1).astype(np.float64)
                out[:-1, lay.action_slice] = (flat - self.act_mean_) / self.act_std_
            else:
                out[:-1, lay.action_slice] = _one_hot(act, space, alabel)
        return out

    def decode_state(self, continuous: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Raw observation values from model outputs.

        Args:
            continuous: ``(..., num_continuous)`` standardised continuous state features.
            cells: ``(..., num_groups)`` integer index of each one-hot group's argmax.

        Returns:
            ``(..., obs_flat)`` float64: Box features in raw units, or the discrete value(s)
            (``start`` added for a Discrete space) as floats.
        """
        self._check_fitted()
        if self.observation_space.kind == BOX:
            return np.asarray(continuous, dtype=np.float64) * self.obs_std_ + self.obs_mean_
        cells = np.asarray(cells, dtype=np.float64)
        return cells + (self.observation_space.start if self.observation_space.kind == DISCRETE else 0)

    def raw_state(self, observations: np.ndarray) -> np.ndarray:
        """``(n, obs_flat)`` float64 raw observation values, in the form :meth:`decode_state` returns."""
        obs = np.asarray(observations)
        return obs.reshape(len(obs), -1).astype(np.float64)

    # ----------------------------------------------------------------- serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain types only (lists, floats, str), so an artifact can hold it under ``weights_only``."""
        self._check_fitted()
        return {
            "observation_space": self.observation_space.to_dict(),
            "action_space": self.action_space.to_dict() if self.action_space is not None else None,
            "use_actions": self.use_actions,
            "obs_mean": [float(x) for x in self.obs_mean_],
            "obs_std": [float(x) for x in self.obs_std_],
            "act_mean": [float(x) for x in self.act_mean_],
            "act_std": [float(x) for x in self.act_std_],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureEncoder:
        act = d.get("action_space")
        enc = cls(
            SpaceSpec.from_dict(d["observation_space"]),
            SpaceSpec.from_dict(act) if act is not None else None,
            use_actions=bool(d["use_actions"]),
        )
        enc.obs_mean_ = np.asarray(d["obs_mean"], dtype=np.float64)
        enc.obs_std_ = np.asarray(d["obs_std"], dtype=np.float64)
        enc.act_mean_ = np.asarray(d["act_mean"], dtype=np.float64)
        enc.act_std_ = np.asarray(d["act_std"], dtype=np.float64)
        return enc


def _names(prefix: str, space: SpaceSpec | None) -> list[str]:
    if space is None:
        return []
    if space.kind == BOX:
        return [f"{prefix}/{i}" for i in range(space.flat_size)]
    if space.kind == DISCRETE:
        return [f"{prefix}={space.start + v}" for v in range(space.n)]
    return [f"{prefix}/{i}={v}" for i, size in enumerate(space.nvec) for v in range(size)]


def _moments(arrays: list[np.ndarray], width: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std per feature over the rows of all arrays (float64; std floored for constants)."""
    rows = [np.asarray(a, dtype=np.float64).reshape(len(a), -1) for a in arrays if len(a)]
    if not rows:
        raise ConfigError("no training data to fit the feature standardisation on")
    x = np.concatenate(rows, axis=0)
    if x.shape[1] != width:
        raise LogFormatError(f"training data has {x.shape[1]} features per step, the space has {width}")
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    std = np.where(std < _MIN_STD, 1.0, std)
    return mean, std


# --------------------------------------------------------------------- snippets
def snippet_starts(num_obs: int, length: int, stride: int = 1) -> np.ndarray:
    """First token index of every snippet of one episode: ``(S,)`` int64.

    ``S = 0`` when the episode has fewer than ``length`` observations.
    """
    if length < 1 or stride < 1:
        raise ConfigError(f"snippet length and stride must be >= 1 (got {length}, {stride})")
    if num_obs < length:
        return np.zeros(0, dtype=np.int64)
    return np.arange(0, num_obs - length + 1, stride, dtype=np.int64)


def make_snippets(tokens: np.ndarray, length: int, stride: int = 1) -> np.ndarray:
    """All snippets of one episode's tokens.

    Args:
        tokens: ``(T, F)`` tokens of ONE episode (snippets never cross episodes).
        length: ``Δ``, steps per snippet.
        stride: steps between snippet starts (matches :func:`snippet_starts`).

    Returns:
        ``(S, Δ, F)`` contiguous copy, same dtype as ``tokens``; ``S = 0`` if ``T < Δ``.
    """
    tokens = np.asarray(tokens)
    starts = snippet_starts(len(tokens), length, stride)
    if starts.size == 0:
        return np.zeros((0, length, tokens.shape[1]), dtype=tokens.dtype)
    win = np.lib.stride_tricks.sliding_window_view(tokens, length, axis=0)  # (T-Δ+1, F, Δ)
    return np.ascontiguousarray(win[starts].transpose(0, 2, 1))  # (S, Δ, F)


@dataclass
class SnippetSet:
    """Snippets of many episodes, with where each came from.

    Attributes:
        snippets: ``(S, Δ, F)`` float32.
        episode: ``(S,)`` int64 index of the source episode in the list given to :func:`build_snippets`.
        start: ``(S,)`` int64 first token index within that episode (0 = its ``observations[0]``).
        too_short: ``(index, num_observations)`` of episodes with fewer than ``Δ`` observations.
    """

    snippets: np.ndarray
    episode: np.ndarray
    start: np.ndarray
    too_short: list[tuple[int, int]] = field(default_factory=list)

    def __len__(self) -> int:
        return int(len(self.snippets))


def build_snippets(episodes: Sequence[Episode], encoder: FeatureEncoder, length: int, stride: int = 1) -> SnippetSet:
    """Encode many episodes and cut each into snippets (a training or validation set)."""
    parts, eps, starts, short = [], [], [], []
    for i, ep in enumerate(episodes):
        if ep.num_observations < length:
            short.append((i, ep.num_observations))
            continue
        tok = encoder.encode(ep)
        s = snippet_starts(len(tok), length, stride)
        parts.append(make_snippets(tok, length, stride))
        eps.append(np.full(len(s), i, dtype=np.int64))
        starts.append(s)
    width = encoder.token_width
    if not parts:
        return SnippetSet(np.zeros((0, length, width), np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64), short)
    return SnippetSet(np.concatenate(parts), np.concatenate(eps), np.concatenate(starts), short)
