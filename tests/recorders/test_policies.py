"""Built-in policies solve their scenarios, deterministically per seed; --policy strings load or fail clearly."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from oodd_logs.errors import ConfigError
from oodd_logs.recorders import (
    CartPoleLQRPolicy,
    GridWorldShortestPathPolicy,
    MountainCarEnergyPolicy,
    RandomPolicy,
    episode_seed,
    load_policy,
    make_scenario_env,
)


def _episode(env, policy, seed):
    obs, _ = env.reset(seed=seed)
    policy.reset(seed)
    actions, total, done, term = [], 0.0, False, False
    while not done:
        a = policy(obs)
        actions.append(a)
        obs, r, term, trunc, _ = env.step(a)
        total += r
        done = term or trunc
    return actions, total, term


def test_cartpole_lqr_balances_full_episodes_under_noise_and_perturbation():
    env, _ = make_scenario_env("cartpole", noise=0.02)
    pol = CartPoleLQRPolicy()
    for i in range(3):
        acts, ret, _ = _episode(env, pol, episode_seed(0, i))
        assert ret == 500.0
        assert 0.3 < np.mean(acts) < 0.7  # balancing, not pushing one way
    pert, _ = make_scenario_env("cartpole", noise=0.01, perturb="length=1.4", onset=(150, 250))
    assert _episode(pert, pol, episode_seed(1, 0))[1] == 500.0


def test_mountaincar_energy_reaches_goal():
    env, _ = make_scenario_env("mountaincar", noise=0.01)
    pol = MountainCarEnergyPolicy()
    for i in range(4):
        acts, ret, term = _episode(env, pol, episode_seed(0, i))
        assert term and len(acts) < 200


def test_gridworld_shortest_path_reaches_goal():
    env, _ = make_scenario_env("gridworld", stochasticity=0.1)
    pol = GridWorldShortestPathPolicy()
    lengths = []
    for i in range(10):
        acts, ret, term = _episode(env, pol, episode_seed(0, i))
        assert term and ret == 1.0
        lengths.append(len(acts))
    assert 18 <= min(lengths) and np.mean(lengths) < 40  # 18 moves is the shortest path


@pytest.mark.parametrize("name", ["cartpole", "mountaincar", "gridworld"])
def test_policies_deterministic_per_seed(name):
    env, _ = make_scenario_env(name)
    pol = load_policy(
        None, env, default={"cartpole": "lqr", "mountaincar": "energy", "gridworld": "shortest-path"}[name]
    )
    a1 = _episode(env, pol, 42)[0]
    a2 = _episode(env, pol, 42)[0]
    a3 = _episode(env, pol, 43)[0]
    assert a1 == a2
    assert a1 != a3


def test_epsilon_zero_is_pure_controller():
    pol = MountainCarEnergyPolicy(epsilon=0.0)
    pol.reset(0)
    assert [pol(np.array([-0.5, v])) for v in (0.01, -0.01, 0.0)] == [2, 0, 2]


def test_random_policy_seeded():
    env, _ = make_scenario_env("gridworld")
    p = RandomPolicy(env.action_space)
    p.reset(1)
    a = [p(0) for _ in range(20)]
    p.reset(1)
    assert a == [p(0) for _ in range(20)]


def test_load_policy_errors():
    env, _ = make_scenario_env("cartpole")
    with pytest.raises(ConfigError, match="expected one of"):
        load_policy("nonsense", env, default="lqr")
    with pytest.raises(ConfigError, match="no attribute"):
        load_policy("math:nope", env, default="lqr")
    with pytest.raises(ConfigError, match="not callable"):
        load_policy("math:pi", env, default="lqr")
    assert load_policy("math:floor", env, default="lqr").name == "math:floor"


def test_sb3_missing_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # as if not installed: import fails
    env, _ = make_scenario_env("cartpole")
    with pytest.raises(ConfigError, match="stable-baselines3 is not installed"):
        load_policy(f"sb3:{tmp_path / 'model.zip'}", env, default="lqr")
