"""Observation noise and perturbation schedules, as wrappers that work on any gymnasium env.

Two separate wrappers, so either can be used alone:

* :class:`GaussianObservationNoise` adds ``N(0, std**2)`` to chosen components of a Box
  observation (what the agent sees; the environment's true state is untouched).
* :class:`PerturbationWrapper` changes one physics parameter on ``env.unwrapped`` at an onset step
  drawn per episode, keeps it changed to the end of the episode, and restores the nominal value at
  every reset, so each episode starts under nominal dynamics. It reports the ground truth per
  transition as ``info["oodd_perturbed"]`` (and the attribute :attr:`PerturbationWrapper.perturbed`).

Ground-truth convention (the one :mod:`oodd_logs.io.logformat` stores): the transition made by the
``t``-th ``step()`` call of an episode (``t`` from 0) is perturbed iff ``t >= onset``; the parameter
is changed just before the env's ``step`` with index ``onset`` runs. An onset beyond the episode's
end leaves the whole episode unperturbed, and the labels say so.

Both draw randomness only from their own ``numpy.random.Generator``. ``reset(seed=s)`` reseeds it
from ``s`` (mixed with a per-wrapper tag, so noise and onset streams differ), which makes every
episode reproducible on its own; ``reset()`` without a seed continues the stream.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from oodd_logs.errors import ConfigError

__all__ = [
    "GaussianObservationNoise",
    "PerturbationWrapper",
    "Perturbation",
    "parse_perturbation",
    "parse_onset",
    "numeric_parameters",
    "PERTURBED_INFO_KEY",
    "EPISODE_INFO_KEY",
]

#: ``info`` key of the per-transition ground truth, read by :class:`~oodd_logs.recorders.McapRecorder`.
PERTURBED_INFO_KEY = "oodd_perturbed"
#: ``info`` key (of ``reset``) holding string-valued metadata for the episode record.
EPISODE_INFO_KEY = "oodd_episode"

_NOISE_TAG = 0x6E6F697365  # "noise"
_ONSET_TAG = 0x6F6E736574  # "onset"

# Attributes of gymnasium's base classes that are numbers but not physics.
_NOT_PARAMETERS = frozenset({"np_random_seed", "render_fps", "screen_width", "screen_height", "screen_dim"})


def _reseeded(seed: int, tag: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFFFFFFFFFF, tag])


# ---------------------------------------------------------------------------------------- noise
class GaussianObservationNoise(gym.ObservationWrapper):
    """Adds Gaussian noise of standard deviation ``std`` to a Box observation.

    Args:
        env: environment with a Box observation space.
        std: noise standard deviation, in the observation's units; 0 passes observations through.
        indices: flat indices of the components that get noise (None: all). MountainCar's thesis
            setting is ``indices=[0]`` (position only).
        seed: seed of the noise generator until the first ``reset(seed=...)``.

    The noisy value is cast back to the space's dtype and not clipped to the space's bounds: a
    clipped Gaussian would no longer have standard deviation ``std`` near the bounds.
    """

    def __init__(self, env: gym.Env, std: float, *, indices: list[int] | None = None, seed: int | None = None) -> None:
        super().__init__(env)
        if not isinstance(env.observation_space, spaces.Box):
            raise ConfigError(
                f"observation noise needs a Box observation space, got {type(env.observation_space).__name__}"
            )
        if not np.isfinite(std) or std < 0:
            raise ConfigError(f"noise standard deviation must be >= 0, got {std}")
        self.std = float(std)
        size = int(np.prod(env.observation_space.shape))
        idx = np.arange(size) if indices is None else np.asarray(indices, dtype=np.int64).ravel()
        if idx.size and (idx.min() < 0 or idx.max() >= size):
            raise ConfigError(f"noise indices {idx.tolist()} out of range for an observation of {size} values")
        self.indices = idx
        self._rng = np.random.default_rng(seed)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._rng = _reseeded(seed, _NOISE_TAG)
        return super().reset(seed=seed, options=options)

    def observation(self, observation: Any) -> np.ndarray:
        obs = np.array(observation, copy=True)
        if self.std == 0.0 or self.indices.size == 0:
            return obs
        flat = obs.reshape(-1).astype(np.float64)
        flat[self.indices] += self._rng.normal(0.0, self.std, size=self.indices.size)
        return flat.astype(obs.dtype).reshape(obs.shape)


# ---------------------------------------------------------------------------------- perturbation
def numeric_parameters(unwrapped: gym.Env) -> list[str]:
    """Names of the attributes of ``unwrapped`` a perturbation may change.

    An env may list them itself as ``oodd_parameters``; otherwise every public attribute whose value
    is a real number (not a bool), minus the derived CartPole quantities that are recomputed.
    """
    declared = getattr(unwrapped, "oodd_parameters", None)
    if declared is not None:
        return list(declared)
    derived = set(_derived_of(unwrapped))
    out = []
    for name in dir(unwrapped):
        if name.startswith("_") or name in _NOT_PARAMETERS or name in derived:
            continue
        try:
            value = getattr(unwrapped, name)
        except Exception:  # a property that cannot be read in this state is not a parameter
            continue
        if isinstance(value, numbers.Real) and not isinstance(value, bool):
            out.append(name)
    return sorted(out)


def _derived_of(unwrapped: Any) -> tuple[str, ...]:
    """Derived attributes that ``step()`` uses and nobody recomputes (CartPole)."""
    if all(hasattr(unwrapped, a) for a in ("masspole", "masscart", "length", "total_mass", "polemass_length")):
        return ("total_mass", "polemass_length")
    return ()


def _update_derived(unwrapped: Any) -> None:
    # CartPoleEnv computes these once in __init__; without this a new length or mass changes nothing.
    if _derived_of(unwrapped):
        unwrapped.total_mass = unwrapped.masspole + unwrapped.masscart
        unwrapped.polemass_length = unwrapped.masspole * unwrapped.length


@dataclass(frozen=True)
class Perturbation:
    """A parsed ``PARAM=VALUE`` perturbation: multiply ``param`` by ``value``, or set it to ``value``.

    Attributes:
        param: attribute name on ``env.unwrapped``.
        value: the multiplier (``absolute=False``) or the new value (``absolute=True``).
        absolute: set instead of multiply (parameters the env lists in ``oodd_absolute_parameters``,
            e.g. the grid world's ``rotation``, whose nominal 0 cannot be scaled).
    """

    param: str
    value: float
    absolute: bool = False

    def __str__(self) -> str:
        return f"{self.param}={self.value:g}"


def parse_perturbation(text: str) -> tuple[str, float]:
    """``"length=1.4"`` -> ``("length", 1.4)``; ConfigError on anything else."""
    param, sep, value = text.partition("=")
    param = param.strip()
    try:
        v = float(value)
    except ValueError:
        v = float("nan")
    if not sep or not param or not np.isfinite(v):
        raise ConfigError(f"--perturb must be PARAM=NUMBER (e.g. length=1.4), got {text!r}")
    return param, v


def parse_onset(text: str) -> tuple[int, int]:
    """``"150:250"`` -> ``(150, 250)`` (inclusive); ``"20"`` -> ``(20, 20)``."""
    a, sep, b = text.partition(":")
    try:
        lo = int(a)
        hi = int(b) if sep else lo
    except ValueError:
        raise ConfigError(f"--onset must be A:B with integer steps (e.g. 150:250), got {text!r}") from None
    if lo < 0 or hi < lo:
        raise ConfigError(f"--onset A:B needs 0 <= A <= B, got {text!r}")
    return lo, hi


class PerturbationWrapper(gym.Wrapper):
    """Changes ``param`` on ``env.unwrapped`` from a per-episode onset step to the end of the episode.

    Args:
        env: any gymnasium env whose unwrapped env has ``param`` as a numeric attribute.
        param: attribute name, e.g. ``"length"`` (CartPole), ``"force"`` (MountainCar), ``"g"``
            (Pendulum), ``"LINK_LENGTH_1"`` (Acrobot), ``"rotation"`` (grid world).
        value: multiplier of the nominal value, or the value itself for parameters the env lists in
            ``oodd_absolute_parameters`` (or when ``absolute=True``).
        onset: ``(A, B)``: the onset step is drawn uniformly from ``A..B`` inclusive per episode; an
            int fixes it.
        absolute: force set-instead-of-multiply (None: as the env declares).
        seed: seed of the onset generator until the first ``reset(seed=...)``.

    Raises:
        ConfigError: unknown parameter (the message lists the valid ones) or a bad onset range.

    Attributes:
        nominal: the parameter's value when the wrapper was made, restored at every reset.
        onset: this episode's onset step (None before the first reset).
        perturbed: whether the last transition ran under perturbed dynamics.
    """

    def __init__(
        self,
        env: gym.Env,
        param: str,
        value: float,
        *,
        onset: tuple[int, int] | int,
        absolute: bool | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__(env)
        base = env.unwrapped
        valid = numeric_parameters(base)
        if param not in valid:
            name = env.spec.id if env.spec is not None else type(base).__name__
            raise ConfigError(f"{name} has no parameter {param!r} to perturb; valid: {', '.join(valid) or 'none'}")
        lo, hi = (onset, onset) if isinstance(onset, numbers.Integral) else (int(onset[0]), int(onset[1]))
        if lo < 0 or hi < lo:
            raise ConfigError(f"onset range must satisfy 0 <= A <= B, got {lo}:{hi}")
        if absolute is None:
            absolute = param in getattr(base, "oodd_absolute_parameters", ())
        self.perturbation = Perturbation(param, float(value), bool(absolute))
        self.onset_range = (lo, hi)
        self.nominal = float(getattr(base, param))
        self.perturbed_value = float(value) if absolute else self.nominal * float(value)
        self._rng = np.random.default_rng(seed)
        self.onset: int | None = None
        self.perturbed = False
        self._t = 0

    @property
    def param(self) -> str:
        return self.perturbation.param

    def _set(self, value: float) -> None:
        base = self.env.unwrapped
        current = getattr(base, self.param)
        # Keep ints ints (e.g. a step count) so the env's own arithmetic is unchanged.
        setattr(base, self.param, type(current)(value) if isinstance(current, numbers.Integral) else value)
        _update_derived(base)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._rng = _reseeded(seed, _ONSET_TAG)
        self._set(self.nominal)  # every episode starts under nominal dynamics
        lo, hi = self.onset_range
        self.onset = int(self._rng.integers(lo, hi + 1))
        self.perturbed = False
        self._t = 0
        obs, info = self.env.reset(seed=seed, options=options)
        info = dict(info)
        md = dict(info.get(EPISODE_INFO_KEY, {}))
        md.update(
            perturbation_param=self.param,
            perturbation_value=f"{self.perturbed_value!r}",
            perturbation_nominal=f"{self.nominal!r}",
            perturbation_onset_scheduled=str(self.onset),
        )
        if not self.perturbation.absolute:
            md["perturbation_multiplier"] = f"{self.perturbation.value!r}"
        info[EPISODE_INFO_KEY] = md
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        if self.onset is None:
            raise RuntimeError("PerturbationWrapper.step() before reset()")
        if self._t == self.onset:
            self._set(self.perturbed_value)
        self.perturbed = self._t >= self.onset
        self._t += 1
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info[PERTURBED_INFO_KEY] = self.perturbed
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        self._set(self.nominal)
        super().close()
