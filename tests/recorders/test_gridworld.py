"""The grid world: layout, blocked moves, slip and observation-noise rates, rotation map."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from oodd_logs.errors import ConfigError
from oodd_logs.recorders.gridworld import DOWN, LEFT, RIGHT, UP, GridWorldEnv

_MOVE = {LEFT: (0, -1), DOWN: (1, 0), RIGHT: (0, 1), UP: (-1, 0)}


def test_registered_with_layout():
    env = gym.make("oodd/GridWorld-v0")
    assert env.observation_space == gym.spaces.Discrete(100) and env.action_space == gym.spaces.Discrete(4)
    assert env.spec.max_episode_steps == 100
    _, info = env.reset(seed=0)
    assert info["state"] == 0


def test_deterministic_moves_blocked_edges_and_goal():
    env = GridWorldEnv(stochasticity=0.0, obs_noise=0.0)
    obs, _ = env.reset(seed=0)
    assert obs == 0
    for a in (UP, LEFT):  # off the grid from the top-left corner: blocked
        obs, r, te, _, info = env.step(a)
        assert (obs, info["state"], r, te) == (0, 0, 0.0, False)
    for _ in range(9):
        env.step(RIGHT)
    for _ in range(8):
        obs, r, te, _, _ = env.step(DOWN)
    assert obs == 89 and not te
    obs, r, te, _, _ = env.step(DOWN)
    assert (obs, r, te) == (99, 1.0, True)


def _random_walk(env, steps, seed):
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    rows = []
    for _ in range(steps):
        before = env.state
        a = int(rng.integers(4))
        obs, _, te, _, info = env.step(a)
        rows.append((before, a, info["state"], obs))
        if te:
            env.reset()
    return np.asarray(rows)


@pytest.mark.parametrize("p", [0.1, 0.3])
def test_slip_rate_matches_p(p):
    env = GridWorldEnv(stochasticity=p, obs_noise=0.0)
    rows = _random_walk(env, 12000, seed=1)
    r0, c0 = np.divmod(rows[:, 0], 10)
    interior = (r0 > 0) & (r0 < 9) & (c0 > 0) & (c0 < 9)  # neither the move nor its opposite is blocked
    dr = np.array([_MOVE[a][0] for a in rows[:, 1]])
    dc = np.array([_MOVE[a][1] for a in rows[:, 1]])
    r1, c1 = np.divmod(rows[:, 2], 10)
    intended = (r1 == r0 + dr) & (c1 == c0 + dc)
    opposite = (r1 == r0 - dr) & (c1 == c0 - dc)
    assert np.all((intended | opposite)[interior])  # no other outcome
    n = interior.sum()
    rate = opposite[interior].mean()
    assert n > 3000
    assert abs(rate - p) < 4 * np.sqrt(p * (1 - p) / n)


def test_observation_noise_rate_and_support():
    env = GridWorldEnv(stochasticity=0.2, obs_noise=0.1)
    rows = _random_walk(env, 12000, seed=2)
    true, obs = rows[:, 2], rows[:, 3]
    noisy = obs != true
    n = len(rows)
    assert abs(noisy.mean() - 0.1) < 4 * np.sqrt(0.09 / n)
    # a wrong observation is always a neighbour of the true cell, never anything farther
    for t, o in zip(true[noisy], obs[noisy], strict=True):
        assert o in env.neighbours(int(t))
    # at the corner the rate is the same: the neighbour is drawn among the cells that exist
    corner = true == 0
    assert corner.sum() > 50
    assert abs(noisy[corner].mean() - 0.1) < 4 * np.sqrt(0.09 / corner.sum()) + 0.02


def test_rotation_turns_every_action_left():
    env = GridWorldEnv(stochasticity=0.0, obs_noise=0.0, rotation=90)
    expected = {UP: LEFT, LEFT: DOWN, DOWN: RIGHT, RIGHT: UP}
    for a, direction in expected.items():
        env.reset(seed=0)
        env.state = 55  # an interior cell
        _, _, _, _, info = env.step(a)
        dr, dc = _MOVE[direction]
        assert info["state"] == 55 + 10 * dr + dc


def test_same_seed_same_stream_even_when_rotated():
    a = GridWorldEnv(stochasticity=0.3, obs_noise=0.1)
    b = GridWorldEnv(stochasticity=0.3, obs_noise=0.1, rotation=90)
    a.reset(seed=4)
    b.reset(seed=4)
    assert a.np_random.bit_generator.state == b.np_random.bit_generator.state
    for _ in range(20):
        a.step(RIGHT)
        b.step(RIGHT)
    assert a.np_random.bit_generator.state == b.np_random.bit_generator.state


def test_bad_settings():
    with pytest.raises(ConfigError):
        GridWorldEnv(stochasticity=1.5)
    with pytest.raises(ConfigError):
        GridWorldEnv(rotation=45)
