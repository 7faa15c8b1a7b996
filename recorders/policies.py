"""Policies that drive the scenarios: deterministic given a seed, competent, a little random.

A policy maps an observation to an action and has ``reset(seed)``, called at the start of every
episode, which reseeds its generator so each episode is reproducible on its own. The randomness
(epsilon-random actions, random tie breaks) is there so the recorded data covers more than one
trajectory per start state; it is small enough that the task is still solved (docs/scenarios.md
has the measured returns).

* :class:`CartPoleLQRPolicy`: LQR on CartPole's linearised, Euler-discretised dynamics, acting on
  the (noisy) observation; the continuous force ``u = -K x`` is reduced to its sign, the only
  choice CartPole's two actions give.
* :class:`MountainCarEnergyPolicy`: push in the direction of the velocity, which pumps energy
  into the oscillation until the car clears the hill.
* :class:`GridWorldShortestPathPolicy`: a random shortest-path move (right or down, tie broken by
  the generator) from the observed cell.
* :class:`RandomPolicy`: uniform actions from the action space.

:func:`load_policy` turns a ``--policy`` string into one of these, a user callable
(``module:callable``, observation -> action) or a Stable-Baselines3 model (``sb3:PATH``).
"""

from __future__ import annotations

import importlib
import json
import os
import zipfile
from typing import Any, Protocol, runtime_checkable

import numpy as np

from oodd_logs.errors import ConfigError

__all__ = [
    "Policy",
    "CartPoleLQRPolicy",
    "MountainCarEnergyPolicy",
    "GridWorldShortestPathPolicy",
    "RandomPolicy",
    "CallablePolicy",
    "SB3Policy",
    "SB3_ALGORITHMS",
    "BUILTIN_POLICIES",
    "load_policy",
]

_POLICY_TAG = 0x706F6C696379  # "policy": keeps the policy's stream apart from the env's


def _rng(seed: int | None) -> np.random.Generator:
    return np.random.default_rng(None if seed is None else [int(seed) & 0xFFFFFFFFFFFFFFFF, _POLICY_TAG])


@runtime_checkable
class Policy(Protocol):
    """Observation -> action, reseeded per episode."""

    name: str

    def reset(self, seed: int | None = None) -> None: ...

    def __call__(self, observation: Any) -> Any: ...


def dlqr(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, iters: int = 5000) -> np.ndarray:
    """Gain ``K`` of the discrete-time LQR ``u = -K x`` by Riccati iteration; ``(n_u, n_x)``."""
    p = q.copy()
    for _ in range(iters):
        bp = b.T @ p
        k = np.linalg.solve(r + bp @ b, bp @ a)
        p_next = q + a.T @ p @ (a - b @ k)
        if np.allclose(p_next, p, rtol=1e-12, atol=1e-12):
            p = p_next
            break
        p = p_next
    bp = b.T @ p
    return np.linalg.solve(r + bp @ b, bp @ a)


class _EpsilonGreedy:
    """A controller that takes a uniformly random action with probability ``epsilon``.

    Every step draws two numbers, so the random stream (and thus the episode) depends only on the
    seed and the step: ``explore`` decides, ``pick`` chooses the random action or breaks ties in
    :meth:`act`.
    """

    n_actions = 2

    def __init__(self, epsilon: float) -> None:
        self.epsilon = float(epsilon)
        self._rng = _rng(None)

    def reset(self, seed: int | None = None) -> None:
        self._rng = _rng(seed)

    def __call__(self, observation: Any) -> int:
        explore, pick = self._rng.random(2)
        if explore < self.epsilon:
            return self.random_action(pick)
        return self.act(observation, pick)

    def random_action(self, pick: float) -> int:
        return int(pick * self.n_actions)

    def act(self, observation: Any, pick: float) -> int:
        raise NotImplementedError


class CartPoleLQRPolicy(_EpsilonGreedy):
    """Bang-bang LQR for CartPole-v1 on ``[x, x_dot, theta, theta_dot]``.

    The gain is computed for the nominal physics (g 9.8 m/s^2, cart 1 kg, pole 0.1 kg, half
    length 0.5 m, force 10 N, tau 0.02 s); it is not told about perturbations, which is the point:
    the recorded behaviour under changed physics is the same controller's.

    Args:
        epsilon: probability of a uniformly random action per step (data diversity).
        q: state cost diagonal; the cart-position term keeps the cart near the centre for 500 steps.
        r: force cost.
    """

    def __init__(
        self,
        epsilon: float = 0.05,
        *,
        q: tuple[float, float, float, float] = (1.0, 1.0, 10.0, 1.0),
        r: float = 0.1,
        gravity: float = 9.8,
        masscart: float = 1.0,
        masspole: float = 0.1,
        length: float = 0.5,
        tau: float = 0.02,
    ) -> None:
        super().__init__(epsilon)
        self.name = f"cartpole-lqr(epsilon={self.epsilon:g})"
        mt = masscart + masspole
        # Linearised about the upright pole: theta_acc = (g theta - F/mt) / (l (4/3 - mp/mt)),
        # x_acc = F/mt - mp l theta_acc / mt (the same equations as CartPoleEnv.step).
        denom = length * (4.0 / 3.0 - masspole / mt)
        ac = np.zeros((4, 4))
        bc = np.zeros((4, 1))
        ac[0, 1] = 1.0
        ac[2, 3] = 1.0
        ac[3, 2] = gravity / denom
        bc[3, 0] = -1.0 / (mt * denom)
        ac[1, 2] = -masspole * length * ac[3, 2] / mt
        bc[1, 0] = 1.0 / mt - masspole * length * bc[3, 0] / mt
        a = np.eye(4) + tau * ac  # CartPole integrates with explicit Euler
        b = tau * bc
        self.gain = dlqr(a, b, np.diag(q), np.array([[r]]))[0]  # (4,)

    def random_action(self, pick: float) -> int:
        return int(pick < 0.5)  # the draw recorded samples were made with

    def act(self, observation: Any, pick: float) -> int:
        u = -float(self.gain @ np.asarray(observation, dtype=np.float64))
        return 1 if u > 0 else 0  # action 1 pushes right (+force_mag)


class MountainCarEnergyPolicy(_EpsilonGreedy):
    """Push in the direction of the velocity (MountainCar-v0: 0 left, 1 none, 2 right).

    Args:
        epsilon: probability of a uniformly random action per step.
    """

    n_actions = 3

    def __init__(self, epsilon: float = 0.05) -> None:
        super().__init__(epsilon)
        self.name = f"mountaincar-energy(epsilon={self.epsilon:g})"

    def act(self, observation: Any, pick: float) -> int:
        velocity = float(np.asarray(observation).reshape(-1)[1])
        return 2 if velocity >= 0 else 0


class GridWorldShortestPathPolicy(_EpsilonGreedy):
    """A random shortest-path move from the observed cell towards the bottom-right goal.

    Args:
        size: grid side length.
        epsilon: probability of a uniformly random action per step.
    """

    n_actions = 4

    def __init__(self, size: int = 10, epsilon: float = 0.1) -> None:
        from .gridworld import DOWN, RIGHT

        super().__init__(epsilon)
        self.size = int(size)
        self.name = f"gridworld-shortest-path(epsilon={self.epsilon:g})"
        self._right, self._down = RIGHT, DOWN

    def act(self, observation: Any, pick: float) -> int:
        r, c = divmod(int(observation), self.size)
        moves = ([self._right] if c < self.size - 1 else []) + ([self._down] if r < self.size - 1 else [])
        if not moves:  # observed the goal (noise): any useful move
            moves = [self._right, self._down]
        return int(moves[int(pick * len(moves))])


class RandomPolicy:
    """Uniform random actions from ``action_space``, seeded per episode."""

    def __init__(self, action_space: Any) -> None:
        self.action_space = action_space
        self.name = "random"

    def reset(self, seed: int | None = None) -> None:
        self.action_space.seed(None if seed is None else int(_rng(seed).integers(2**31)))

    def __call__(self, observation: Any) -> Any:
        return self.action_space.sample()


class CallablePolicy:
    """A user's ``observation -> action`` callable; its ``reset(seed)`` is called if it has one."""

    def __init__(self, fn: Any, name: str) -> None:
        self.fn = fn
        self.name = name

    def reset(self, seed: int | None = None) -> None:
        reset = getattr(self.fn, "reset", None)
        if callable(reset):
            reset(seed)

    def __call__(self, observation: Any) -> Any:
        return self.fn(observation)


#: The Stable-Baselines3 algorithms a model file can name (``sb3:ALGO:PATH``).
SB3_ALGORITHMS = ("A2C", "DDPG", "DQN", "PPO", "SAC", "TD3")


class SB3Policy:
    """A saved Stable-Baselines3 model, acting deterministically (``predict(deterministic=True)``).

    Args:
        path: the ``.zip`` that ``model.save()`` wrote.
        algo: algorithm class name (one of :data:`SB3_ALGORITHMS`); None reads it from the file.
        env: when given, the model's observation and action spaces must match the env's.

    Raises:
        ConfigError: stable-baselines3 missing, no such file, not an SB3 model file, an unknown
            algorithm, a file the algorithm cannot load, or spaces that do not match the env.
    """

    def __init__(self, path: str, algo: str | None = None, env: Any = None) -> None:
        where = f"--policy sb3:{path}"
        try:
            sb3 = importlib.import_module("stable_baselines3")
        except ImportError:
            raise ConfigError(f"{where}: stable-baselines3 is not installed (pip install stable-baselines3)") from None
        if algo is not None and algo.upper() not in SB3_ALGORITHMS:
            raise ConfigError(f"{where}: unknown algorithm {algo!r}; expected one of {', '.join(SB3_ALGORITHMS)}")
        if not os.path.isfile(path):
            raise ConfigError(f"{where}: no such file")
        algo = algo.upper() if algo is not None else _sb3_algo(path)
        try:
            self.model = getattr(sb3, algo).load(path, device="cpu")
        except Exception as exc:  # SB3 raises many types for a bad file; the user needs one line
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise ConfigError(f"{where}: cannot load as {algo}: {first}") from None
        if env is not None:
            for what, mine, theirs in (
                ("observation", self.model.observation_space, env.observation_space),
                ("action", self.model.action_space, env.action_space),
            ):
                if not _same_layout(mine, theirs):
                    raise ConfigError(f"{where}: the model's {what} space {mine} does not fit the env's {theirs}")
        self.name = f"sb3:{algo}:{os.path.basename(path)}"

    def reset(self, seed: int | None = None) -> None:
        """Deterministic predictions need no seed."""

    def __call__(self, observation: Any) -> Any:
        action, _ = self.model.predict(observation, deterministic=True)
        return action.item() if np.ndim(action) == 0 else action  # Discrete: a plain int


def _same_layout(a: Any, b: Any) -> bool:
    """Same space type and element layout (bounds may differ)."""
    if type(a) is not type(b) or getattr(a, "shape", None) != getattr(b, "shape", None):
        return False
    return bool(np.all(getattr(a, "n", 0) == getattr(b, "n", 0)) and np.all(getattr(a, "nvec", 0) == getattr(b, "nvec", 0)))


def _sb3_algo(path: str) -> str:
    """The algorithm that saved ``path``, from the JSON ``data`` entry SB3 zips hold.

    Its ``policy_class.__module__`` names the algorithm's package (``stable_baselines3.dqn.policies``)
    except for the on-policy algorithms, which share ``stable_baselines3.common.policies``: PPO
    saves a ``clip_range``, A2C does not. DDPG saves TD3's policy with TD3's hyperparameters fixed
    to ``policy_delay=1, target_noise_clip=0``.
    """
    where = f"--policy sb3:{path}"
    try:
        with zipfile.ZipFile(path) as z:
            raw = z.read("data")
    except (zipfile.BadZipFile, OSError):
        raise ConfigError(f"{where}: not a Stable-Baselines3 model (not a zip file; expected what model.save() writes)") from None
    except KeyError:
        raise ConfigError(f"{where}: not a Stable-Baselines3 model (the zip has no 'data' entry)") from None
    try:
        data = json.loads(raw)
        module = str(data["policy_class"]["__module__"])
    except (ValueError, KeyError, TypeError):
        raise ConfigError(
            f"{where}: cannot tell the algorithm from the file; use sb3:ALGO:PATH with ALGO one of {', '.join(SB3_ALGORITHMS)}"
        ) from None
    parts = module.split(".")
    package = parts[1] if len(parts) > 2 and parts[0] == "stable_baselines3" else ""
    if package in ("dqn", "sac"):
        return package.upper()
    if package == "td3":
        return "DDPG" if data.get("policy_delay") == 1 and data.get("target_noise_clip") == 0.0 else "TD3"
    if package == "common":
        return "PPO" if "clip_range" in data else "A2C"
    raise ConfigError(
        f"{where}: unknown algorithm (policy from {module!r}); stable-baselines3 has {', '.join(SB3_ALGORITHMS)}: "
        "use sb3:ALGO:PATH"
    )


#: ``--policy`` names of the built-in policies.
BUILTIN_POLICIES = ("lqr", "energy", "shortest-path", "random")


def load_policy(spec: str | None, env: Any, *, default: str, epsilon: float | None = None) -> Policy:
    """A policy from a ``--policy`` string.

    Args:
        spec: None (``default``), a built-in name (:data:`BUILTIN_POLICIES`), ``module:callable``
            (observation -> action), ``sb3:PATH`` or ``sb3:ALGO:PATH``.
        env: the env the policy acts in (its action space, grid size).
        default: built-in name used when ``spec`` is None.
        epsilon: exploration rate of a built-in policy (None: its default).

    Raises:
        ConfigError: unknown name, module or attribute; for ``sb3:``, see :class:`SB3Policy`.
    """
    spec = spec or default
    kw = {} if epsilon is None else {"epsilon": float(epsilon)}
    if spec == "lqr":
        return CartPoleLQRPolicy(**kw)
    if spec == "energy":
        return MountainCarEnergyPolicy(**kw)
    if spec == "shortest-path":
        size = int(getattr(env.unwrapped, "size", 10))
        return GridWorldShortestPathPolicy(size=size, **kw)
    if spec == "random":
        return RandomPolicy(env.action_space)
    if spec.startswith("sb3:"):
        rest = spec[4:]
        algo, sep, path = rest.partition(":")
        if sep and algo.isidentifier() and not os.path.exists(rest):  # sb3:ALGO:PATH
            return SB3Policy(path, algo, env=env)
        return SB3Policy(rest, env=env)
    module, sep, attr = spec.partition(":")
    if not sep or not module or not attr:
        raise ConfigError(
            f"--policy {spec!r}: expected one of {', '.join(BUILTIN_POLICIES)}, module:callable or sb3:PATH"
        )
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise ConfigError(f"--policy {spec!r}: cannot import module {module!r} ({exc})") from None
    fn: Any = mod
    for part in attr.split("."):
        fn = getattr(fn, part, None)
        if fn is None:
            raise ConfigError(f"--policy {spec!r}: module {module!r} has no attribute {attr!r}")
    if not callable(fn):
        raise ConfigError(f"--policy {spec!r}: {attr!r} is not callable")
    return CallablePolicy(fn, spec)
