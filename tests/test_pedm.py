"""The PEDM peer baseline on tiny synthetic episodes: a damped oscillator and a grid walk."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from benchmarks.experiments.pedm import PEDM, PEDMConfig, evaluate_pedm
from oodd_logs.errors import ConfigError
from oodd_logs.evaluation.metrics import evaluate_arrays
from oodd_logs.io.reader import Episode
from oodd_logs.io.spaces import SpaceSpec

BOX2 = SpaceSpec.box([-np.inf, -np.inf], [np.inf, np.inf])
ACT3 = SpaceSpec.discrete(3)
DELTA, CTX = 8, 2
TINY = PEDMConfig(
    ensemble_size=3, hidden=32, layers=2, particles=8, epochs=40, patience=40, batch_size=128,
    lr=3e-3, snippet_len=DELTA, context_len=CTX, seed=0,
)  # fmt: skip


@pytest.fixture(autouse=True)
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)  # the machine is shared; also keeps results reproducible
    yield
    torch.set_num_threads(old)


def _episode(eid: int, rng: np.random.Generator, steps: int, onset: int | None, *, first_step: int = 0) -> Episode:
    """Damped oscillator driven by a Discrete(3) action; stiffness 0.1 -> 0.4 from ``onset`` on."""
    x = rng.normal(size=2)
    obs, act, pert = [x], [], []
    for t in range(steps):
        a = int(rng.integers(3))
        p = onset is not None and t >= onset
        k = 0.4 if p else 0.1
        x = np.array([x[0] + 0.1 * x[1], 0.98 * x[1] - k * x[0] + 0.05 * (a - 1)]) + rng.normal(scale=0.005, size=2)
        obs.append(x)
        act.append(a)
        pert.append(p)
    n = steps
    return Episode(
        episode_id=eid,
        observations=np.asarray(obs, dtype=np.float32),
        actions=np.asarray(act, dtype=np.int64),
        rewards=np.zeros(n),
        terminations=np.zeros(n, bool),
        truncations=np.zeros(n, bool),
        perturbed=np.asarray(pert, dtype=bool),
        log_times_ns=np.arange(n + 1, dtype=np.int64) * 20_000_000,
        first_step=first_step,
    )


def _data(seed: int = 0):
    rng = np.random.default_rng(seed)
    train = [_episode(i, rng, 60, None) for i in range(16)]
    val = [_episode(i, rng, 60, None) for i in range(5)]
    test = [_episode(i, rng, 60, 30) for i in range(6)] + [_episode(6 + i, rng, 60, None) for i in range(3)]
    return train, val, test


@pytest.fixture(scope="module")
def fitted():
    torch.set_num_threads(1)
    train, val, test = _data()
    model = PEDM(TINY).fit(train, val, observation_space=BOX2, action_space=ACT3)
    return model, train, val, test


def test_box_scores_rise_after_onset_and_auroc_is_high(fitted):
    model, _, _, test = fitted
    report, native = evaluate_pedm(model, test)
    assert native > 0.9
    assert report.step_auroc > 0.9
    assert report.snippet_auroc > 0.9
    pre = np.concatenate([model.step_scores(e)[:30] for e in test[:6]])
    post = np.concatenate([model.step_scores(e)[30:] for e in test[:6]])
    assert np.median(post) > 10 * np.median(pre)
    assert report.ood.f1 > 0.8 and report.detected_share == 1.0


def test_threshold_is_the_validation_quantile(fitted):
    model, _, val, test = fitted
    val_scores = np.concatenate([model.snippet_scores(e) for e in val])
    assert model.threshold_ == pytest.approx(np.quantile(val_scores, 0.99))
    assert (val_scores > model.threshold_).sum() <= np.ceil(0.01 * len(val_scores))
    arrays = model.snippet_arrays(test)
    assert set(arrays) >= {"snippet_start", "flagged", "score", "observation_perturbed"}
    rep = evaluate_arrays(**arrays, snippet_len=DELTA, context_len=CTX)
    assert rep.num_snippets == 9 * (61 - DELTA + 1)


def test_training_is_deterministic_for_a_seed(fitted):
    model, train, val, test = fitted
    again = PEDM(TINY).fit(train, val, observation_space=BOX2, action_space=ACT3)
    np.testing.assert_array_equal(again.step_scores(test[0]), model.step_scores(test[0]))
    assert again.threshold_ == model.threshold_
    # Scoring does not depend on what was scored before.
    np.testing.assert_array_equal(model.step_scores(test[0]), model.step_scores(test[0]))
    other = PEDM(PEDMConfig(**{**TINY.__dict__, "seed": 1})).fit(train, val, observation_space=BOX2, action_space=ACT3)
    assert not np.array_equal(other.step_scores(test[0]), model.step_scores(test[0]))


def test_snippet_score_is_the_mean_over_the_reconstruction_window(fitted):
    model, *_ = fitted
    ep = _episode(0, np.random.default_rng(5), 20, None, first_step=100)
    steps = np.arange(20, dtype=np.float64) ** 2  # transition t scores t^2
    stub = PEDM(TINY)
    stub.step_scores = lambda e: steps  # type: ignore[method-assign]
    # Snippet at 103 covers observations 3..10, window 5..10 -> transitions 4..9.
    got = stub.snippet_scores(ep, np.array([100, 103]))
    np.testing.assert_allclose(got, [steps[1:7].mean(), steps[4:10].mean()])
    assert len(stub.default_starts(ep)) == 21 - DELTA + 1 and stub.default_starts(ep)[0] == 100
    with pytest.raises(ValueError, match="do not fit"):
        stub.snippet_scores(ep, np.array([99]))
    spiky = np.ones(20)
    spiky[6] = 1000.0  # one unpredictable step inside the window of the snippet at 103
    med = PEDM(PEDMConfig(**{**TINY.__dict__, "snippet_aggregate": "median"}))
    med.step_scores = lambda e: spiky  # type: ignore[method-assign]
    np.testing.assert_array_equal(med.snippet_scores(ep, np.array([103])), [1.0])


def _grid_episode(eid: int, rng: np.random.Generator, steps: int, onset: int | None) -> Episode:
    """A random walk on a 5x5 grid; from ``onset`` on the action->direction map turns 90 degrees."""
    moves = np.array([(-1, 0), (0, -1), (1, 0), (0, 1)])  # up, left, down, right
    r, c = 2, 2
    obs, act, pert = [r * 5 + c], [], []
    for t in range(steps):
        a = int(rng.integers(4))
        p = onset is not None and t >= onset
        d = moves[(a + 1) % 4 if p else a]
        r, c = int(np.clip(r + d[0], 0, 4)), int(np.clip(c + d[1], 0, 4))
        obs.append(r * 5 + c)
        act.append(a)
        pert.append(p)
    return Episode(
        eid, np.asarray(obs, np.int64), np.asarray(act, np.int64), np.zeros(steps), np.zeros(steps, bool),
        np.zeros(steps, bool), np.asarray(pert, bool), np.arange(steps + 1, dtype=np.int64),
    )  # fmt: skip


def test_discrete_observations_use_a_categorical_head():
    rng = np.random.default_rng(1)
    train = [_grid_episode(i, rng, 40, None) for i in range(25)]
    val = [_grid_episode(i, rng, 40, None) for i in range(5)]
    test = [_grid_episode(i, rng, 40, 10) for i in range(6)]
    model = PEDM(TINY).fit(train, val, observation_space=SpaceSpec.discrete(25), action_space=SpaceSpec.discrete(4))
    assert model.net_.state_dim == 0 and model.net_.groups == (25,)
    report, native = evaluate_pedm(model, test)
    assert native > 0.9  # below 1: moves blocked by a wall look the same under both maps
    assert report.step_auroc > 0.9


def test_bad_config_is_a_config_error():
    with pytest.raises(ConfigError):
        PEDMConfig(threshold="median")
    with pytest.raises(ConfigError):
        PEDMConfig(snippet_len=4, context_len=4)
    with pytest.raises(ConfigError, match="no actions"):
        model = PEDM(TINY)
        train, val, _ = _data()
        train[0].actions = None
        model.fit(train, val, observation_space=BOX2, action_space=ACT3)


def test_benchmark_script_end_to_end(tmp_path, capsys):
    import json

    from conftest import write_toy_log

    from benchmarks.experiments.pedm import main

    write_toy_log(tmp_path / "train.mcap", episodes=6, steps=30, seed=0)
    write_toy_log(tmp_path / "val.mcap", episodes=2, steps=30, seed=1)
    write_toy_log(tmp_path / "test.mcap", episodes=3, steps=30, seed=2, onset=12)
    argv = ["--train", str(tmp_path / "train.mcap"), "--val", str(tmp_path / "val.mcap")]
    argv += ["--test", str(tmp_path / "test.mcap"), "--snippet-len", "8", "--context-len", "2"]
    argv += ["--members", "2", "--hidden", "16", "--epochs", "3", "--particles", "4", "--threads", "1", "--json"]
    argv += ["--aggregate", "mean", "median"]
    assert main(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["epochs_run"] == 3 and [r["aggregate"] for r in doc["rules"]] == ["mean", "median"]
    for rule in doc["rules"]:
        assert rule["metrics"]["num_snippets"] == 3 * (31 - 8 + 1)
        assert rule["metrics"]["num_perturbed_episodes"] == 3
    assert main([*argv[:5], str(tmp_path / "missing.mcap"), *argv[6:]]) == 1
    assert "missing.mcap" in capsys.readouterr().err
