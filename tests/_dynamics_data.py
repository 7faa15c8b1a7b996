"""Toy episodes with known dynamics for the dynamics-module tests (no MCAP needed)."""

from __future__ import annotations

import numpy as np

from oodd_logs.io.logformat import LogHeader
from oodd_logs.io.reader import Episode
from oodd_logs.io.spaces import SpaceSpec


def make_episode(eid: int, obs: np.ndarray, actions: np.ndarray | None = None) -> Episode:
    n = len(obs) - 1
    return Episode(
        episode_id=eid,
        observations=obs,
        actions=actions,
        rewards=np.zeros(n),
        terminations=np.zeros(n, bool),
        truncations=np.zeros(n, bool),
        perturbed=np.zeros(n, bool),
        log_times_ns=np.arange(n + 1, dtype=np.int64) * 1000,
    )


def oscillator_episodes(num: int, steps: int, seed: int, omega: float = 0.3, damping: float = 0.98) -> list[Episode]:
    """Damped 2-D rotation x_{t+1} = damping * R(omega) x_t from a random start: Box(2,) states."""
    rng = np.random.default_rng(seed)
    rot = damping * np.array([[np.cos(omega), np.sin(omega)], [-np.sin(omega), np.cos(omega)]])
    out = []
    for e in range(num):
        theta = rng.uniform(0, 2 * np.pi)  # bounded start amplitude, so test data lies inside training's range
        x = [rng.uniform(0.5, 2.0) * np.array([np.cos(theta), np.sin(theta)])]
        for _ in range(steps):
            x.append(rot @ x[-1])
        out.append(make_episode(e, np.asarray(x, dtype=np.float32)))
    return out


def pendulum_episodes(num: int, steps: int, seed: int, gravity: float = 9.8, dt: float = 0.05) -> list[Episode]:
    """A pushed pendulum: ω' = ω + dt (u - g sin θ), θ' = θ + dt ω' with a random push u = ±1
    (Discrete(2) actions): Box(2,) states whose change is nonlinear in the angle."""
    rng = np.random.default_rng(seed)
    out = []
    for e in range(num):
        theta, omega = rng.uniform(-1.5, 1.5), rng.uniform(-1.0, 1.0)
        obs, acts = [(theta, omega)], []
        for _ in range(steps):
            a = int(rng.integers(2))
            omega = omega + dt * ((2 * a - 1) - gravity * np.sin(theta))
            theta = theta + dt * omega
            obs.append((theta, omega))
            acts.append(a)
        out.append(make_episode(e, np.asarray(obs, dtype=np.float32), np.asarray(acts, dtype=np.int64)))
    return out


PENDULUM_HEADER = LogHeader("Pendulum-v0", SpaceSpec.box([-9, -9], [9, 9]), SpaceSpec.discrete(2), 1_000_000, {})
OSC_HEADER = LogHeader("Oscillator-v0", SpaceSpec.box([-10, -10], [10, 10]), None, 1_000_000, {})

GRID = 4
#: action -> (dx, dy): right, down, left, up
MOVES = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])


def grid_episodes(num: int, steps: int, seed: int) -> list[Episode]:
    """Deterministic walk on a GRID x GRID grid (Discrete(16) cells), random actions, moves off the
    grid blocked: the next cell is a known function of the cell and the action."""
    rng = np.random.default_rng(seed)
    out = []
    for e in range(num):
        pos = rng.integers(0, GRID, size=2)
        cells, acts = [pos[1] * GRID + pos[0]], []
        for _ in range(steps):
            a = int(rng.integers(4))
            pos = np.clip(pos + MOVES[a], 0, GRID - 1)
            acts.append(a)
            cells.append(pos[1] * GRID + pos[0])
        out.append(make_episode(e, np.asarray(cells, dtype=np.int64), np.asarray(acts, dtype=np.int64)))
    return out


GRID_HEADER = LogHeader("Grid-v0", SpaceSpec.discrete(GRID * GRID), SpaceSpec.discrete(4), 1_000_000, {})
