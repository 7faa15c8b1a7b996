"""Noise and perturbation wrappers: configured noise, perturbation exactly from the onset step, nominal at reset."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from oodd_logs.errors import ConfigError
from oodd_logs.recorders import (
    GaussianObservationNoise,
    PerturbationWrapper,
    numeric_parameters,
    parse_onset,
    parse_perturbation,
)
from oodd_logs.recorders.gridworld import DOWN, RIGHT


def _noise_residuals(env_id, std, indices, steps=1500):
    env = GaussianObservationNoise(gym.make(env_id), std, indices=indices, seed=0)
    out = []
    obs, _ = env.reset(seed=0)
    out.append(obs - np.asarray(env.unwrapped.state, dtype=np.float32))
    rng = np.random.default_rng(0)
    for _ in range(steps):
        obs, _, te, tr, _ = env.step(int(rng.integers(env.action_space.n)))
        out.append(obs.astype(np.float64) - np.asarray(env.unwrapped.state, dtype=np.float32))
        if te or tr:
            obs, _ = env.reset()
            out.append(obs.astype(np.float64) - np.asarray(env.unwrapped.state, dtype=np.float32))
    return np.asarray(out, dtype=np.float64)


def test_cartpole_noise_has_configured_std_on_all_components():
    std = 0.05
    res = _noise_residuals("CartPole-v1", std, None)
    n = len(res)
    # sample std has relative standard error 1/sqrt(2n) (~1.8% here); allow 5 of them
    np.testing.assert_allclose(res.std(axis=0), std, rtol=5 / np.sqrt(2 * n))
    assert np.all(np.abs(res.mean(axis=0)) < 5 * std / np.sqrt(n))


def test_mountaincar_noise_on_position_only():
    std = 0.02
    res = _noise_residuals("MountainCar-v0", std, [0])
    n = len(res)
    assert abs(res[:, 0].std() - std) < 5 * std / np.sqrt(2 * n)
    assert np.all(res[:, 1] == 0.0)


def test_noise_is_seeded_per_episode():
    a = GaussianObservationNoise(gym.make("CartPole-v1"), 0.1)
    b = GaussianObservationNoise(gym.make("CartPole-v1"), 0.1)
    a.reset(seed=5)  # a is one episode ahead of b in its stream...
    oa, _ = a.reset(seed=9)
    ob, _ = b.reset(seed=9)  # ...but the same reset seed gives the same noise
    np.testing.assert_array_equal(oa, ob)
    oc, _ = GaussianObservationNoise(gym.make("CartPole-v1"), 0.1).reset(seed=10)
    assert not np.array_equal(oa, oc)


def _rollout_states(env, seed, actions):
    """True states after reset and after each action (no noise), plus the ground-truth flags."""
    env.reset(seed=seed)
    states = [np.array(env.unwrapped.state, dtype=np.float64)]
    flags = []
    for a in actions:
        _, _, te, tr, info = env.step(a)
        states.append(np.array(env.unwrapped.state, dtype=np.float64))
        flags.append(info.get("oodd_perturbed", False))
        assert not te, "the test's action sequence must not end the episode"
    return np.asarray(states), flags


@pytest.mark.parametrize(
    "env_id,param,mult,actions",
    [
        ("CartPole-v1", "gravity", 1.5, [0, 1] * 10),
        ("CartPole-v1", "length", 1.4, [0, 1] * 10),
        ("CartPole-v1", "masspole", 2.0, [0, 1] * 10),
        ("CartPole-v1", "force_mag", 0.5, [0, 1] * 10),
        ("MountainCar-v0", "force", 0.5, [2] * 20),
        ("MountainCar-v0", "gravity", 1.5, [2] * 20),
        ("Pendulum-v1", "g", 1.5, [np.array([0.5], dtype=np.float32)] * 20),
        ("Acrobot-v1", "LINK_MASS_1", 2.0, [2] * 20),
    ],
)
def test_perturbation_changes_dynamics_exactly_at_onset(env_id, param, mult, actions):
    onset = 7
    pert = PerturbationWrapper(gym.make(env_id), param, mult, onset=onset)
    got, flags = _rollout_states(pert, 3, actions)
    ref, _ = _rollout_states(gym.make(env_id), 3, actions)
    # observation t+1 comes from transition t: identical up to and including the onset step's input
    np.testing.assert_array_equal(got[: onset + 1], ref[: onset + 1])
    assert not np.allclose(got[onset + 1], ref[onset + 1], rtol=0, atol=1e-9)
    assert flags == [t >= onset for t in range(len(actions))]


def test_nominal_restored_at_reset_on_a_shared_env():
    env = PerturbationWrapper(gym.make("CartPole-v1"), "length", 0.2, onset=2)
    base = env.unwrapped
    env.reset(seed=0)
    for _ in range(5):
        env.step(0)
    assert base.length == pytest.approx(0.1)
    assert base.polemass_length == pytest.approx(0.1 * 0.1)  # derived quantity recomputed
    env.reset(seed=1)
    assert (base.length, base.total_mass, base.polemass_length) == (0.5, 1.1, 0.05)
    # the next episode runs nominal until its own onset: same as a fresh nominal env
    got, _ = _rollout_states(env, 4, [1, 0])
    ref, _ = _rollout_states(gym.make("CartPole-v1"), 4, [1, 0])
    np.testing.assert_array_equal(got, ref)


def test_onset_beyond_episode_end_is_unperturbed():
    env = PerturbationWrapper(gym.make("CartPole-v1", max_episode_steps=20), "length", 2.0, onset=(50, 60))
    env.reset(seed=0)
    flags, done = [], False
    while not done:
        _, _, te, tr, info = env.step(0)
        flags.append(info["oodd_perturbed"])
        done = te or tr
    assert not any(flags)
    assert env.unwrapped.length == 0.5


def test_onsets_uniform_over_range_and_seeded():
    env = PerturbationWrapper(gym.make("MountainCar-v0"), "force", 0.5, onset=(20, 24))
    onsets = []
    for s in range(400):
        _, info = env.reset(seed=s)
        onsets.append(env.onset)
        assert info["oodd_episode"]["perturbation_onset_scheduled"] == str(env.onset)
    counts = np.bincount(onsets, minlength=25)[20:]
    assert counts.sum() == 400 and counts.min() > 50  # expected 80 each
    again = PerturbationWrapper(gym.make("MountainCar-v0"), "force", 0.5, onset=(20, 24))
    again.reset(seed=123)
    env.reset(seed=123)
    assert again.onset == env.onset


def test_unknown_parameter_lists_valid_ones():
    with pytest.raises(ConfigError) as err:
        PerturbationWrapper(gym.make("CartPole-v1"), "lenght", 1.4, onset=5)
    msg = str(err.value)
    assert "lenght" in msg and "CartPole-v1" in msg
    for p in ("gravity", "length", "masspole", "force_mag"):
        assert p in msg
    assert "total_mass" not in msg  # derived, recomputed, not a parameter
    assert "gravity" in numeric_parameters(gym.make("MountainCar-v0").unwrapped)


def test_gridworld_rotation_is_set_not_multiplied():
    env = PerturbationWrapper(gym.make("oodd/GridWorld-v0", stochasticity=0.0, obs_noise=0.0), "rotation", 90, onset=1)
    assert env.perturbation.absolute
    env.reset(seed=0)
    _, _, _, _, i0 = env.step(RIGHT)  # nominal: right
    _, _, _, _, i1 = env.step(DOWN)  # rotated: down -> right
    assert (i0["state"], i1["state"]) == (1, 2)
    assert env.unwrapped.rotation == 90
    env.reset(seed=0)
    assert env.unwrapped.rotation == 0


def test_parsers():
    assert parse_perturbation("length=1.4") == ("length", 1.4)
    assert parse_onset("150:250") == (150, 250) and parse_onset("7") == (7, 7)
    for bad in ("length", "=2", "length=abc", "length=nan"):
        with pytest.raises(ConfigError):
            parse_perturbation(bad)
    for bad in ("a:b", "5:2", "-1:3"):
        with pytest.raises(ConfigError):
            parse_onset(bad)
