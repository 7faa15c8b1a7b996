"""Episodes from plain arrays: for data that lives in memory (a notebook, a simulator) rather than in a log.

Only observations are needed, actions optionally; rewards, terminations and labels are not used to
detect anything, and log times are laid out on a fixed step ``dt``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from oodd_logs.errors import ConfigError
from oodd_logs.io.logformat import LogHeader
from oodd_logs.io.reader import Episode
from oodd_logs.io.spaces import SpaceSpec

__all__ = ["episode_from_arrays", "episodes_from_arrays", "header_from_arrays"]


def _dt_ns(dt: float) -> int:
    ns = round(float(dt) * 1e9)
    if not 0 < ns < 1 << 62:
        raise ConfigError(f"dt must be a positive time step in seconds, got {dt!r}")
    return int(ns)


def episode_from_arrays(
    observations: Any,
    actions: Any = None,
    *,
    dt: float = 1.0,
    episode_id: int = 0,
    start_ns: int = 0,
) -> Episode:
    """One :class:`~oodd_logs.io.reader.Episode` from observations ``(T, *obs_shape)`` and
    optional actions ``(T - 1, *act_shape)`` (a ``(T, ...)`` array's last action, taken after the
    final observation, is dropped); observation ``t`` is logged at ``start_ns + t * dt``."""
    obs = np.asarray(observations)
    what = f"episode {episode_id}"
    if obs.ndim < 1 or len(obs) < 2:
        raise ConfigError(f"{what}: observations must be an array of at least 2 steps (T, obs_dim), got shape {obs.shape}")
    if obs.dtype.kind not in "biuf":
        raise ConfigError(f"{what}: observations must be numbers, got dtype {obs.dtype}")
    if obs.ndim == 1 and obs.dtype.kind == "f":
        obs = obs[:, None]  # one float feature per step; (T,) integers stay one discrete value per step
    n = len(obs) - 1
    acts = None
    if actions is not None:
        acts = np.asarray(actions)
        if acts.ndim < 1 or len(acts) not in (n, n + 1):
            raise ConfigError(f"{what}: {len(obs)} observations need {n} actions (or {n + 1}), got shape {acts.shape}")
        if acts.dtype.kind not in "biuf":
            raise ConfigError(f"{what}: actions must be numbers, got dtype {acts.dtype}")
        acts = acts[:n]
        if acts.ndim == 1 and acts.dtype.kind == "f":
            acts = acts[:, None]
    step = _dt_ns(dt)
    return Episode(
        episode_id=int(episode_id),
        observations=obs,
        actions=acts,
        rewards=np.zeros(n, dtype=np.float64),
        terminations=np.zeros(n, dtype=bool),
        truncations=np.zeros(n, dtype=bool),
        perturbed=np.zeros(n, dtype=bool),
        log_times_ns=int(start_ns) + step * np.arange(n + 1, dtype=np.int64),
    )


def episodes_from_arrays(observations: Any, actions: Any = None, *, dt: float = 1.0) -> list[Episode]:
    """Episodes from one ``(T, obs_dim)`` array, a ``(N, T, obs_dim)`` batch or a list of
    ``(T_i, obs_dim)`` arrays, with actions of the same form (or None)."""
    if isinstance(observations, np.ndarray) and observations.ndim <= 2:
        obs_list: Sequence[Any] = [observations]
        act_list: Sequence[Any] | None = None if actions is None else [actions]
    else:
        obs_list = list(observations)
        act_list = None if actions is None else list(actions)
    if not obs_list:
        raise ConfigError("no episodes: the list of observation arrays is empty")
    if act_list is not None and len(act_list) != len(obs_list):
        raise ConfigError(f"{len(obs_list)} observation arrays but {len(act_list)} action arrays")
    return [
        episode_from_arrays(o, None if act_list is None else act_list[i], dt=dt, episode_id=i)
        for i, o in enumerate(obs_list)
    ]


def _space_of(arrays: Sequence[np.ndarray], what: str) -> SpaceSpec:
    """An unbounded box for arrays of values; Discrete(max + 1) for one integer per step."""
    shapes = {a.shape[1:] for a in arrays}
    if len(shapes) != 1:
        raise ConfigError(f"every episode's {what} must have the same shape per step, got {sorted(shapes)}")
    shape = shapes.pop()
    if shape == ():
        values = np.concatenate([a.reshape(-1) for a in arrays])
        if not all(a.dtype.kind in "biu" for a in arrays) or values.min() < 0:
            raise ConfigError(f"{what} with one value per step must be non-negative integers (a discrete "
                              "space); give float values as (T, 1) arrays")
        return SpaceSpec.discrete(int(values.max()) + 1)
    return SpaceSpec.box(np.full(shape, -np.inf), np.full(shape, np.inf), dtype="float32")


def header_from_arrays(
    episodes: Sequence[Episode],
    *,
    observation_space: Any = None,
    action_space: Any = None,
    dt: float = 1.0,
    env_id: str = "arrays",
) -> LogHeader:
    """The header a model trained on in-memory episodes records: spaces given (a
    :class:`~oodd_logs.io.spaces.SpaceSpec` or a gymnasium space) or taken from the arrays
    (float values: an unbounded box; one non-negative integer per step: Discrete(max + 1))."""
    if not episodes:
        raise ConfigError("no episodes to describe")

    def spec(space: Any) -> SpaceSpec:
        return space if isinstance(space, SpaceSpec) else SpaceSpec.from_gym(space)

    obs = spec(observation_space) if observation_space is not None else _space_of(
        [e.observations for e in episodes], "observations")
    has_actions = [e.actions is not None for e in episodes]
    if any(has_actions) and not all(has_actions):
        raise ConfigError("some episodes have actions and some do not; give actions for all or none")
    act = None
    if action_space is not None:
        act = spec(action_space)
    elif all(has_actions):
        act = _space_of([e.actions for e in episodes], "actions")  # type: ignore[misc]
    return LogHeader(env_id, obs, act, _dt_ns(dt), {"source": "arrays"})
