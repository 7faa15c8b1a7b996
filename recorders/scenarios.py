"""The thesis's three experiments as scenarios, and :func:`record_scenario`, behind ``oodd-logs record``.

A scenario is an environment, its observation noise, its perturbable parameters, a default onset
range and a default policy:

* ``cartpole``: CartPole-v1; ``--noise`` is a Gaussian std on all 4 components; perturbations
  ``gravity``, ``length``, ``masspole``, ``force_mag`` (multipliers); onset 150:250; LQR policy.
* ``mountaincar``: MountainCar-v0; Gaussian std on the position only; perturbations ``force``,
  ``gravity`` (multipliers); onset 20:70; energy-pumping policy.
* ``gridworld``: oodd/GridWorld-v0; ``--noise`` is the probability of observing a neighbouring cell
  (default 0.1), ``--stochasticity`` the slip probability (default 0.1); perturbation
  ``rotation=90`` (degrees, set, not multiplied); onset 5:9; shortest-path policy.

Any other registered gymnasium id (e.g. ``Pendulum-v1``, ``Acrobot-v1``) is also accepted as a
scenario: Gaussian noise on all components of a Box observation, the random policy by default, and
any numeric attribute of its unwrapped env as a perturbation.

Seeding: episode ``i`` of a run with seed ``s`` resets everything (env, noise, onset, policy) from
``SeedSequence([s, i])``, so an episode does not depend on how many were recorded before it, and
the same command gives a byte-identical file.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from oodd_logs.errors import ConfigError
from oodd_logs.io.fileio import LOG, check_output, temp_beside
from oodd_logs.io.logformat import EpisodeWriter

from .gridworld import GRIDWORLD_ID, register_gridworld
from .policies import CallablePolicy, Policy, load_policy
from .recorder import McapRecorder, make_header
from .wrappers import GaussianObservationNoise, PerturbationWrapper, parse_perturbation

__all__ = ["Scenario", "SCENARIOS", "RecordSummary", "make_scenario_env", "record_scenario", "episode_seed"]


@dataclass(frozen=True)
class Scenario:
    """One experiment of the suite.

    Attributes:
        name: the ``oodd-logs record`` argument.
        env_id: gymnasium id.
        noise: ``"gaussian"`` (std added to ``noise_indices``) or ``"neighbour"`` (grid world cell
            noise probability, handled inside the env).
        default_noise: ``--noise`` when not given.
        noise_indices: flat observation indices that get Gaussian noise (None: all).
        default_onset: onset step range when ``--perturb`` is given without ``--onset``.
        default_policy: built-in policy name.
        perturbations: the parameters the thesis perturbs (others that exist also work).
        stochastic: whether ``--stochasticity`` applies (the grid world's slip probability).
    """

    name: str
    env_id: str
    noise: str
    default_noise: float
    noise_indices: tuple[int, ...] | None
    default_onset: tuple[int, int]
    default_policy: str
    perturbations: tuple[str, ...]
    stochastic: bool = False
    default_stochasticity: float = 0.0


SCENARIOS: dict[str, Scenario] = {
    "cartpole": Scenario(
        name="cartpole",
        env_id="CartPole-v1",
        noise="gaussian",
        default_noise=0.0,
        noise_indices=None,  # all of x, x_dot, theta, theta_dot
        default_onset=(150, 250),
        default_policy="lqr",
        perturbations=("gravity", "length", "masspole", "force_mag"),
    ),
    "mountaincar": Scenario(
        name="mountaincar",
        env_id="MountainCar-v0",
        noise="gaussian",
        default_noise=0.0,
        noise_indices=(0,),  # position only, as in the thesis
        default_onset=(20, 70),
        default_policy="energy",
        perturbations=("force", "gravity"),
    ),
    "gridworld": Scenario(
        name="gridworld",
        env_id=GRIDWORLD_ID,
        noise="neighbour",
        default_noise=0.1,
        noise_indices=None,
        default_onset=(5, 9),
        default_policy="shortest-path",
        perturbations=("rotation", "stochasticity"),
        stochastic=True,
        default_stochasticity=0.1,
    ),
}


def _scenario(name: str) -> Scenario:
    if name in SCENARIOS:
        return SCENARIOS[name]
    register_gridworld()
    if name in gym.registry:
        return Scenario(name, name, "gaussian", 0.0, None, (0, 0), "random", ())
    raise ConfigError(f"unknown scenario {name!r}; expected {', '.join(SCENARIOS)} or a registered gymnasium id")


def episode_seed(seed: int, index: int) -> int:
    """Seed of episode ``index`` of a run seeded ``seed``: independent of the episode count."""
    return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFFFFFFFFFF, int(index)]).generate_state(1)[0])


def make_scenario_env(
    scenario: str,
    *,
    noise: float | None = None,
    stochasticity: float | None = None,
    perturb: str | None = None,
    onset: tuple[int, int] | None = None,
    max_steps: int | None = None,
) -> tuple[gym.Env, dict[str, str]]:
    """Build a scenario's env: ``gym.make`` -> :class:`PerturbationWrapper` -> noise wrapper.

    Args:
        scenario: a :data:`SCENARIOS` name or a registered gymnasium id.
        noise: Gaussian std, or the grid world's neighbour-observation probability (None: default).
        stochasticity: grid world slip probability (None: default); must be unset or 0 elsewhere.
        perturb: ``"PARAM=VALUE"``: multiplier, or for absolute parameters (``rotation``) the value.
        onset: inclusive onset step range (None: the scenario's default); needs ``perturb``.
        max_steps: episode step limit (None: the env's registered limit).

    Returns:
        The env and its file metadata (string values).

    Raises:
        ConfigError: any invalid option, with the valid choices.
    """
    sc = _scenario(scenario)
    noise = sc.default_noise if noise is None else float(noise)
    if not np.isfinite(noise) or noise < 0:
        raise ConfigError(f"--noise must be >= 0, got {noise}")
    if stochasticity is not None and stochasticity != 0 and not sc.stochastic:
        raise ConfigError(f"--stochasticity applies to the gridworld scenario only, not {sc.name}")
    p = sc.default_stochasticity if stochasticity is None else float(stochasticity)
    if not 0.0 <= p <= 1.0:
        raise ConfigError(f"--stochasticity must be a probability in [0, 1], got {p}")
    if onset is not None and perturb is None:
        raise ConfigError("--onset needs --perturb PARAM=VALUE")
    if max_steps is not None and max_steps < 1:
        raise ConfigError(f"--max-steps must be >= 1, got {max_steps}")
    kwargs: dict[str, Any] = {}
    if max_steps is not None:
        kwargs["max_episode_steps"] = int(max_steps)
    if sc.noise == "neighbour":
        if noise > 1:
            raise ConfigError(f"--noise for {sc.name} is the probability of observing a neighbouring cell; got {noise}")
        kwargs.update(stochasticity=p, obs_noise=noise)
    try:
        env = gym.make(sc.env_id, **kwargs)
    except gym.error.Error as exc:
        raise ConfigError(f"cannot make {sc.env_id}: {exc}") from None
    md: dict[str, str] = {"scenario": sc.name, "env_id": sc.env_id}
    if sc.noise == "gaussian":
        md["noise_std"] = repr(noise)
        md["noise_components"] = "all" if sc.noise_indices is None else ",".join(map(str, sc.noise_indices))
    else:
        md["observation_noise"] = repr(noise)
    md["stochasticity"] = repr(p) if sc.stochastic else "0"
    md["max_steps"] = str(env.spec.max_episode_steps if env.spec is not None else "")
    if perturb is not None:
        param, value = parse_perturbation(perturb)
        rng = onset if onset is not None else sc.default_onset
        try:
            env = PerturbationWrapper(env, param, value, onset=rng)
        except ConfigError:
            env.close()
            raise
        md.update(
            perturbation=f"{param}={value:g}",
            perturbation_param=param,
            perturbation_onset=f"{rng[0]}:{rng[1]}",
        )
        md["perturbation_value" if env.perturbation.absolute else "perturbation_multiplier"] = repr(value)
    else:
        md["perturbation"] = "none"
    if sc.noise == "gaussian":
        if not isinstance(env.observation_space, gym.spaces.Box):
            if noise > 0:
                raise ConfigError(f"--noise needs a Box observation space; {sc.env_id} has {env.observation_space}")
        else:
            env = GaussianObservationNoise(
                env, noise, indices=None if sc.noise_indices is None else list(sc.noise_indices)
            )
    return env, md


@dataclass(frozen=True)
class RecordSummary:
    """What :func:`record_scenario` wrote.

    Attributes:
        path: the log file.
        scenario, env_id, seed, policy: as recorded.
        episodes, steps: episodes and transitions written.
        perturbed_episodes: episodes with at least one perturbed transition.
        perturbed_steps: perturbed transitions.
        mean_return, mean_length: per episode (length in steps).
        file_size: bytes.
    """

    path: str
    scenario: str
    env_id: str
    seed: int
    policy: str
    episodes: int
    steps: int
    perturbed_episodes: int
    perturbed_steps: int
    mean_return: float
    mean_length: float
    file_size: int

    def describe(self) -> str:
        """One paragraph for the terminal."""
        return (
            f"Recorded {self.episodes} {self.scenario} episode(s) ({self.env_id}, policy {self.policy}, seed {self.seed}) "
            f"to {self.path}: {self.steps} steps, mean length {self.mean_length:.1f}, mean return {self.mean_return:.2f}; "
            f"{self.perturbed_episodes} episode(s) perturbed ({self.perturbed_steps} perturbed steps); "
            f"{self.file_size / 1024:.1f} KiB."
        )


def _policy_files(policy: Any) -> list[str]:
    """Files a ``--policy`` string reads (``sb3:PATH``, ``sb3:ALGO:PATH``): inputs of the run."""
    if not isinstance(policy, str) or not policy.startswith("sb3:"):
        return []
    rest = policy[4:]
    return [p for p in (rest, rest.partition(":")[2]) if p and os.path.exists(p)]


def record_scenario(
    scenario: str,
    out: str | os.PathLike[str],
    *,
    episodes: int,
    seed: int = 0,
    noise: float | None = None,
    stochasticity: float | None = None,
    perturb: str | None = None,
    onset: tuple[int, int] | None = None,
    policy: str | Policy | Callable[[Any], Any] | None = None,
    max_steps: int | None = None,
    force: bool = False,
    epsilon: float | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> RecordSummary:
    """Record ``episodes`` episodes of a scenario to ``out`` (see :func:`make_scenario_env` for options).

    The file is written under a temporary name and renamed into place at the end, so an
    interrupted run leaves nothing under ``out``.

    Args:
        policy: ``--policy`` string (see :func:`~oodd_logs.recorders.policies.load_policy`), a policy
            object, or None for the scenario's default.
        force: overwrite an existing ``out``.
        epsilon: exploration rate of a built-in policy (None: its default).
        progress: called as ``progress(done, total)`` after each episode.

    Raises:
        ConfigError: ``out`` exists (without ``force``), its folder does not, or a bad option.
    """
    out = os.fspath(out)
    if episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {episodes}")
    # an existing OUT is kept unless force; an input of the run (an sb3 policy file) always is
    check_output(out, LOG, inputs=_policy_files(policy), force=force, keep_existing=True)
    sc = _scenario(scenario)
    env, md = make_scenario_env(
        scenario, noise=noise, stochasticity=stochasticity, perturb=perturb, onset=onset, max_steps=max_steps
    )
    try:
        if policy is None or isinstance(policy, str):
            pol = load_policy(policy, env, default=sc.default_policy, epsilon=epsilon)
        elif isinstance(policy, Policy):
            pol = policy
        elif callable(policy):
            pol = CallablePolicy(policy, getattr(policy, "__qualname__", type(policy).__name__))
        else:
            raise ConfigError(f"policy must be a --policy string or a callable, got {type(policy).__name__}")
    except ConfigError:
        env.close()
        raise
    md.update(seed=str(int(seed)), policy=pol.name, episodes=str(int(episodes)), created_by="oodd-logs record")
    # written under a locked temporary name (a later run can tell a killed run's leftover from
    # a live one's), renamed onto OUT when complete
    fd, tmp = temp_beside(out, hidden=True)
    try:
        writer = EpisodeWriter(tmp, make_header(env, md), atomic=False)
    except BaseException:
        os.close(fd)
        os.remove(tmp)
        env.close()
        raise
    rec = McapRecorder(env, writer)
    steps = perturbed_steps = perturbed_eps = 0
    returns: list[float] = []
    lengths: list[int] = []
    try:
        for i in range(episodes):
            s = episode_seed(seed, i)
            obs, _ = rec.reset(seed=s)
            pol.reset(s)
            total, n, hit, done = 0.0, 0, False, False
            while not done:
                obs, reward, terminated, truncated, info = rec.step(pol(obs))
                total += float(reward)
                n += 1
                if info.get("oodd_perturbed", False):
                    perturbed_steps += 1
                    hit = True
                done = terminated or truncated
            steps += n
            perturbed_eps += hit
            returns.append(total)
            lengths.append(n)
            if progress is not None:
                progress(i + 1, episodes)
    except BaseException:  # KeyboardInterrupt included: leave no half-written file behind
        rec.abort()
        env.close()
        os.close(fd)
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    try:
        rec.close()
        os.replace(tmp, out)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    finally:
        os.close(fd)
    return RecordSummary(
        path=out,
        scenario=sc.name,
        env_id=sc.env_id,
        seed=int(seed),
        policy=pol.name,
        episodes=episodes,
        steps=steps,
        perturbed_episodes=int(perturbed_eps),
        perturbed_steps=perturbed_steps,
        mean_return=float(np.mean(returns)),
        mean_length=float(np.mean(lengths)),
        file_size=os.path.getsize(out),
    )
