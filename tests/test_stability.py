"""The linearised growth that chooses short or long training masks."""

from __future__ import annotations

import numpy as np
import pytest
from _dynamics_data import make_episode

from oodd_logs.io.logformat import LogHeader
from oodd_logs.io.spaces import SpaceSpec
from oodd_logs.train.config import TrainConfig
from oodd_logs.train.loop import resolve_horizon
from oodd_logs.train.stability import UNSTABLE_GROWTH, spectral_radius, window_growth

BOX2 = SpaceSpec.box([-50, -50], [50, 50])
PUSH = SpaceSpec.discrete(2)


def _episodes(a: float, noise: float, num: int = 40, steps: int = 60, seed: int = 0):
    """x_{t+1} = R x_t + b u_t with spectral radius ``a`` and a controller that keeps the state
    bounded (pushes against it), observed with Gaussian noise."""
    rng = np.random.default_rng(seed)
    rot = np.array([[np.cos(0.2), -np.sin(0.2)], [np.sin(0.2), np.cos(0.2)]])
    A, b = a * rot, np.array([0.0, 0.3])
    out = []
    for e in range(num):
        x, obs, acts = rng.normal(0, 0.5, 2), [], []
        for _ in range(steps):
            obs.append(x + rng.normal(0, noise, 2))
            u = int(x[1] < 0) if rng.random() > 0.2 else int(rng.integers(2))
            acts.append(u)
            x = A @ x + b * (2 * u - 1)
        obs.append(x + rng.normal(0, noise, 2))
        out.append(make_episode(e, np.asarray(obs, np.float32), np.asarray(acts)))
    return out


@pytest.mark.parametrize("a", [0.95, 1.0, 1.06])
def test_spectral_radius_is_found_through_observation_noise(a):
    assert spectral_radius(_episodes(a, 0.02), BOX2, PUSH) == pytest.approx(a, abs=0.02)


def test_window_growth_separates_unstable_from_stable():
    assert window_growth(_episodes(1.06, 0.02), BOX2, PUSH, 27) > UNSTABLE_GROWTH  # 1.06^27 ~ 4.8
    assert window_growth(_episodes(1.0, 0.02), BOX2, PUSH, 27) < UNSTABLE_GROWTH
    assert window_growth(_episodes(1.0, 0.02)[:1], SpaceSpec.discrete(5), PUSH, 27) is None  # not a Box state
    assert window_growth([], BOX2, PUSH, 27) is None


def test_resolve_horizon_takes_the_short_ratios_only_where_unstable():
    header = LogHeader("Toy-v0", BOX2, PUSH, 20_000_000, {})
    cfg = TrainConfig(mask_ratios=(0.9,), short_mask_ratios=(0.1,))
    fast, growth = resolve_horizon(cfg, _episodes(1.06, 0.02), header)
    assert fast.mask_ratios == (0.1,) and fast.short_mask_ratios is None and growth > UNSTABLE_GROWTH
    slow, growth = resolve_horizon(cfg, _episodes(0.95, 0.02), header)
    assert slow.mask_ratios == (0.9,) and slow.short_mask_ratios is None and growth < 1
    plain, growth = resolve_horizon(TrainConfig(mask_ratios=(0.9,)), _episodes(1.06, 0.02), header)
    assert plain.mask_ratios == (0.9,) and growth is None


def test_the_linear_prior_follows_the_short_masks_unless_given():
    header = LogHeader("Toy-v0", BOX2, PUSH, 20_000_000, {})
    auto = TrainConfig(mask_ratios=(0.9,), short_mask_ratios=(0.1,), linear_prior=None)
    assert resolve_horizon(auto, _episodes(1.06, 0.02), header)[0].linear_prior is True
    assert resolve_horizon(auto, _episodes(0.95, 0.02), header)[0].linear_prior is False
    # without short ratios to apply, None resolves to off; a given value is kept as it is
    assert resolve_horizon(TrainConfig(linear_prior=None), _episodes(1.06, 0.02), header)[0].linear_prior is False
    for given in (True, False):
        cfg = TrainConfig(mask_ratios=(0.9,), short_mask_ratios=(0.1,), linear_prior=given)
        assert resolve_horizon(cfg, _episodes(0.95, 0.02), header)[0].linear_prior is given
