"""The one-step least-squares baseline: coefficient recovery, CartPole detection, determinism, the grid world."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.experiments.onestep import OneStep, OneStepConfig, evaluate_onestep
from oodd_logs.errors import ConfigError
from oodd_logs.io.reader import Episode, read_log
from oodd_logs.io.spaces import SpaceSpec

BOX2 = SpaceSpec.box([-np.inf, -np.inf], [np.inf, np.inf])
BOX1 = SpaceSpec.box([-np.inf], [np.inf])
A_TRUE = np.array([[0.99, 0.1], [-0.2, 0.95]])
B_TRUE = np.array([0.3, -0.5])
C_TRUE = np.array([0.02, -0.01])


def _linear_episode(eid: int, rng: np.random.Generator, steps: int, noise: float) -> Episode:
    """``x[t+1] = A x[t] + B u[t] + c + w`` with a Box(1) action and Gaussian process noise."""
    x = rng.normal(size=2)
    obs, act = [x], []
    for _ in range(steps):
        u = rng.normal(size=1)
        x = A_TRUE @ x + B_TRUE * u[0] + C_TRUE + rng.normal(scale=noise, size=2)
        obs.append(x)
        act.append(u)
    return Episode(
        eid, np.asarray(obs), np.asarray(act), np.zeros(steps), np.zeros(steps, bool), np.zeros(steps, bool),
        np.zeros(steps, bool), np.arange(steps + 1, dtype=np.int64),
    )  # fmt: skip


def _raw_coefficients(model: OneStep) -> tuple[np.ndarray, np.ndarray]:
    """The fitted map back in raw units: ``Δ = W [1, x, u]`` -> ``(W without the constant, intercept)``."""
    keep = model.feat_std_ > 0
    w = np.zeros_like(model.coef_)
    w[keep] = model.coef_[keep] / model.feat_std_[keep, None]
    w = w * model.delta_std_[None, :]
    intercept = model.delta_mean_ - model.feat_mean_ @ w
    return w, intercept


def test_linear_system_coefficients_are_recovered():
    rng = np.random.default_rng(0)
    train = [_linear_episode(i, rng, 100, 0.01) for i in range(20)]
    val = [_linear_episode(i, rng, 100, 0.01) for i in range(4)]
    model = OneStep(OneStepConfig(features="linear", snippet_len=8, context_len=2)).fit(
        train, val, observation_space=BOX2, action_space=BOX1
    )
    w, intercept = _raw_coefficients(model)
    # features: 1, x0, x1, u; Δ = (A - I) x + B u + c
    np.testing.assert_allclose(w[1:3].T, A_TRUE - np.eye(2), atol=2e-3)
    np.testing.assert_allclose(w[3], B_TRUE, atol=2e-3)
    np.testing.assert_allclose(intercept, C_TRUE, atol=2e-3)
    # the residual scale is the process noise, in standardised Δ units
    np.testing.assert_allclose(model.resid_std_ * model.delta_std_, [0.01, 0.01], rtol=0.1)


def test_poly_map_reaches_the_linear_fit_and_more():
    rng = np.random.default_rng(1)
    train = [_linear_episode(i, rng, 100, 0.01) for i in range(80)]  # 89 columns need more data than 3
    val = [_linear_episode(i, rng, 100, 0.01) for i in range(4)]
    spaces = {"observation_space": BOX2, "action_space": BOX1}
    lin = OneStep(OneStepConfig(features="linear", snippet_len=8, context_len=2)).fit(train, val, **spaces)
    poly = OneStep(OneStepConfig(features="poly", snippet_len=8, context_len=2)).fit(train, val, **spaces)
    # base [s, sin s, cos s, s²] (8) -> 1 + 8 + 36 = 45 columns, times (1, u): 90, less the constant
    assert poly.num_features_ == 89 and lin.num_features_ == 3
    # the extra columns only fit noise: held-out residuals within 5% of the true model's
    np.testing.assert_allclose(poly.resid_std_, lin.resid_std_, rtol=0.05)


@pytest.fixture(scope="module")
def cartpole(tmp_path_factory):
    """A tiny recorded CartPole set: nominal train / val, and masspole x5 from an onset in 150..250."""
    from oodd_logs.recorders.scenarios import record_scenario

    d = tmp_path_factory.mktemp("cartpole")
    kw = {"noise": 0.001, "max_steps": 300}
    record_scenario("cartpole", d / "train.mcap", episodes=6, seed=0, **kw)
    record_scenario("cartpole", d / "val.mcap", episodes=3, seed=1, **kw)
    record_scenario("cartpole", d / "ood.mcap", episodes=3, seed=2, perturb="masspole=5", onset=(150, 250), **kw)
    record_scenario("cartpole", d / "id.mcap", episodes=2, seed=3, **kw)
    train, val = read_log(d / "train.mcap"), read_log(d / "val.mcap")
    test = list(read_log(d / "ood.mcap").episodes) + list(read_log(d / "id.mcap").episodes)
    spaces = {"observation_space": train.header.observation_space, "action_space": train.header.action_space}
    return train.episodes, val.episodes, test, spaces


@pytest.mark.parametrize("features", ["poly", "cartpole10"])
def test_cartpole_perturbed_steps_score_higher(cartpole, features):
    train, val, test, spaces = cartpole
    model = OneStep(OneStepConfig(features=features, snippet_len=16, context_len=3)).fit(train, val, **spaces)
    report, native = evaluate_onestep(model, test)
    assert native > 0.9
    assert report.step_auroc > 0.9
    assert report.num_detected == report.num_perturbed_episodes == 3
    pre = np.concatenate([model.step_scores(e)[~e.perturbed] for e in test])
    post = np.concatenate([model.step_scores(e)[e.perturbed] for e in test])
    assert np.median(post) > 10 * np.median(pre)


def test_fit_and_scores_are_deterministic(cartpole):
    train, val, test, spaces = cartpole
    cfg = OneStepConfig(snippet_len=16, context_len=3)
    a = OneStep(cfg).fit(train, val, **spaces)
    b = OneStep(cfg).fit(list(train), list(val), **spaces)
    np.testing.assert_array_equal(a.coef_, b.coef_)
    np.testing.assert_array_equal(a.step_scores(test[0]), b.step_scores(test[0]))
    assert a.threshold_ == b.threshold_
    val_scores = np.concatenate([a.snippet_scores(e) for e in val])
    assert a.threshold_ == pytest.approx(np.quantile(val_scores, 0.99))


def test_snippet_score_is_the_mean_over_the_reconstruction_window(cartpole):
    _, _, test, _ = cartpole
    ep = test[0]
    stub = OneStep(OneStepConfig(snippet_len=8, context_len=2))
    steps = np.arange(ep.num_steps, dtype=np.float64) ** 2
    stub.step_scores = lambda e: steps  # type: ignore[method-assign]
    # snippet at 3 covers observations 3..10, window 5..10 -> transitions 4..9
    np.testing.assert_allclose(stub.snippet_scores(ep, np.array([0, 3])), [steps[1:7].mean(), steps[4:10].mean()])
    assert len(stub.default_starts(ep)) == ep.num_observations - 8 + 1
    with pytest.raises(ValueError, match="do not fit"):
        stub.snippet_scores(ep, np.array([ep.num_observations - 7]))


def _grid_episode(eid: int, rng: np.random.Generator, steps: int, onset: int | None) -> Episode:
    """A random walk on a 5x5 grid; from ``onset`` on the action->direction map turns 90 degrees."""
    moves = np.array([(-1, 0), (0, -1), (1, 0), (0, 1)])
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


def test_discrete_observations_run_on_one_hot_cells():
    rng = np.random.default_rng(2)
    train = [_grid_episode(i, rng, 40, None) for i in range(40)]
    val = [_grid_episode(i, rng, 40, None) for i in range(8)]
    test = [_grid_episode(i, rng, 40, 10) for i in range(6)] + [_grid_episode(6 + i, rng, 40, None) for i in range(4)]
    model = OneStep(OneStepConfig(snippet_len=8, context_len=2)).fit(
        train, val, observation_space=SpaceSpec.discrete(25), action_space=SpaceSpec.discrete(4)
    )
    # one-hot cells (25) and the constant, times (1 + 3 action indicators), less the constant
    assert model.num_features_ == 4 * 26 - 1
    report, native = evaluate_onestep(model, test)
    assert native > 0.8  # moves blocked by a wall look the same under both maps
    assert report.snippet_auroc > 0.9


def test_bad_input_is_a_config_error(cartpole):
    train, val, _, spaces = cartpole
    with pytest.raises(ConfigError, match="features"):
        OneStepConfig(features="cubic")
    with pytest.raises(ConfigError):
        OneStepConfig(snippet_len=4, context_len=4)
    with pytest.raises(ConfigError, match="cartpole10"):
        OneStep(OneStepConfig(features="cartpole10")).fit(
            [_linear_episode(0, np.random.default_rng(0), 40, 0.01)], [], observation_space=BOX2, action_space=BOX1
        )
    with pytest.raises(RuntimeError, match="before fit"):
        OneStep().step_scores(train[0])


def test_command_reports_a_missing_log(tmp_path, capsys):
    from benchmarks.experiments.onestep import main

    missing = str(tmp_path / "missing.mcap")
    assert main(["--train", missing, "--val", missing, "--test", missing]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "missing.mcap" in err


def test_family_evaluates_a_model_per_noise_and_seed_models(tmp_path, capsys):
    """The family table runs oodd-logs with the model named for each σ and adds the seeds table."""
    from benchmarks.experiments.onestep import main
    from oodd_logs.detect.fitting import FitConfig, fit_inference
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.train.loop import train_model
    from oodd_logs.train.presets import get_preset

    work, out = tmp_path / "work", tmp_path / "family.md"
    base = ["family", "--work", str(work), "--methods", "onestep", "--features", "linear", "--noise", "0.001",
            "--perturb", "masspole=5", "--episodes", "3", "2", "2", "2", "--max-steps", "260"]
    assert main([*base, "--out", str(out)]) == 0  # records the logs the models then train on
    train, val = read_log(work / "noise0.001" / "train.mcap"), read_log(work / "noise0.001" / "val.mcap")
    paths = []
    for seed in (0, 1):
        cfg = get_preset("tiny").train_config(num_threads=1, epochs=1, seed=seed)
        art = train_model(train.episodes, val.episodes, train.header, cfg)
        fit_inference(art, val.episodes, FitConfig.from_preset("tiny", num_threads=1, device="cpu"))
        paths.append(art.save(tmp_path / f"seed{seed}.pt"))
    args = [*base, "--methods", "onestep", "oodd", "--oodd-noise", "0.001", "--model", f"0.001={paths[0]}",
            "--seed-models", f"0.001={paths[1]}", "--out", str(out)]
    assert main(args) == 0
    text = out.read_text()
    assert "`seed0.pt` on σ = 0.001" in text and "## 2 training seeds (σ = 0.001)" in text
    row = next(line for line in text.splitlines() if line.startswith("| masspole=5 |"))
    assert row.count("±") == 2
    assert Artifact.load(paths[1]).sha256() != Artifact.load(paths[0]).sha256()
