"""Training: learns known dynamics (continuous and discrete), seeded, keeps the best checkpoint; the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from _dynamics_data import (
    GRID_HEADER,
    OSC_HEADER,
    PENDULUM_HEADER,
    grid_episodes,
    oscillator_episodes,
    pendulum_episodes,
)
from click.testing import CliRunner
from conftest import write_toy_log

from oodd_logs.cli.main import main
from oodd_logs.errors import ConfigError
from oodd_logs.io.logformat import EpisodeWriter, LogHeader
from oodd_logs.io.spaces import SpaceSpec
from oodd_logs.model.artifact import Artifact
from oodd_logs.model.dynamics import snippet_errors, training_masks
from oodd_logs.model.snippets import build_snippets
from oodd_logs.train.loop import TrainConfig, resolve_relative, train_model
from oodd_logs.train.presets import PRESETS, fit_defaults_for, get_preset, training_visible_counts, unmasked_range

torch.set_num_threads(1)


def _tiny(**kw) -> TrainConfig:
    return get_preset("tiny").train_config(num_threads=1, **kw)


@pytest.fixture(scope="module")
def osc_artifact():
    return train_model(oscillator_episodes(16, 40, 0), oscillator_episodes(4, 40, 1), OSC_HEADER, _tiny(epochs=8))


def test_learns_a_damped_oscillator_far_below_the_mean_baseline(osc_artifact):
    art = osc_artifact
    test = build_snippets(oscillator_episodes(4, 40, 2), art.encoder, art.snippet_len).snippets
    masks = training_masks(10, 3, 5, (0.8,), np.random.default_rng(0))
    err = snippet_errors(art.model, test, masks)  # (S, 10)
    # Predicting the training mean is 0 in standardised units: its error is the masked tokens' mean square.
    baseline = np.array([[np.mean(s[m] ** 2) for m in masks] for s in test])
    assert err.mean() < 0.05 * baseline.mean()
    # the losses fell and the kept weights are those of the lowest validation loss
    h = art.history
    assert h[-1]["train_loss"] < 0.2 * h[0]["train_loss"]
    assert art.summary["best_val_loss"] == min(e["val_loss"] for e in h)


def test_discrete_walk_reconstructs_the_right_cells():
    cfg = _tiny(epochs=40, use_actions=True, mask_ratios=(0.2, 0.4), lr=1e-2)
    art = train_model(grid_episodes(16, 30, 0), grid_episodes(4, 30, 1), GRID_HEADER, cfg)
    eps = grid_episodes(4, 30, 2)
    ss = build_snippets(eps, art.encoder, art.snippet_len)
    truth = np.stack([eps[e].observations[s : s + art.snippet_len] for e, s in zip(ss.episode, ss.start, strict=True)])
    hits = []
    for p in range(3, 8):  # mask one reconstruction step: its cell follows from the visible previous cell + action
        m = torch.zeros(art.snippet_len, dtype=torch.bool)
        m[p] = True
        rec = art.model.reconstruct(torch.from_numpy(ss.snippets), m)[:, p, 0]
        hits.append(rec == truth[:, p])
    assert np.mean(hits) > 0.95
    assert art.history[-1]["val_loss"] < 0.2 * art.history[0]["val_loss"]  # cross-entropy fell


def test_training_is_seeded():
    tr, va = oscillator_episodes(6, 20, 0), oscillator_episodes(2, 20, 1)
    a = train_model(tr, va, OSC_HEADER, _tiny(epochs=2, seed=5))
    b = train_model(tr, va, OSC_HEADER, _tiny(epochs=2, seed=5))
    c = train_model(tr, va, OSC_HEADER, _tiny(epochs=2, seed=6))
    sa, sb, sc = a.model.state_dict(), b.model.state_dict(), c.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(not torch.equal(sa[k], sc[k]) for k in sa)
    assert [h["val_loss"] for h in a.history] == [h["val_loss"] for h in b.history]


def test_bf16_autocast_trains_to_a_similar_loss():
    tr, va = oscillator_episodes(16, 40, 0), oscillator_episodes(4, 40, 1)
    fp32 = train_model(tr, va, OSC_HEADER, _tiny(epochs=6))
    bf16 = train_model(tr, va, OSC_HEADER, _tiny(epochs=6, autocast=True))
    a, b = fp32.summary["best_val_loss"], bf16.summary["best_val_loss"]
    assert np.isfinite(b) and b < 0.2 * bf16.history[0]["val_loss"] and 0.5 < b / a < 2.0, (a, b)
    assert all(p.dtype == torch.float32 for p in bf16.model.parameters())  # master weights stay fp32


def test_max_epoch_snippets_caps_each_epoch():
    tr, va = oscillator_episodes(6, 20, 0), oscillator_episodes(2, 20, 1)
    seen = []
    art = train_model(tr, va, OSC_HEADER, _tiny(epochs=2, max_epoch_snippets=40), progress=seen.append)
    assert art.summary["train_snippets"] == 6 * 14 and art.summary["epoch_snippets"] == 40
    full = train_model(tr, va, OSC_HEADER, _tiny(epochs=2))
    assert full.summary["epoch_snippets"] == 84
    assert len(seen) == 2 and seen[0].epoch == 1 and seen[1].epochs == 2
    assert art.history[0]["train_loss"] != full.history[0]["train_loss"]


def test_hard_share_draws_the_largest_losses_first_and_the_rest_uniformly():
    from oodd_logs.train.loop import _epoch_draw

    rng = np.random.default_rng(0)
    last = np.full(100, np.inf)
    last[:60] = np.arange(60.0)  # 40 snippets not yet trained on, then losses 0..59
    draw = _epoch_draw(100, 50, 0.4, last, rng)
    assert len(draw) == len(set(draw.tolist())) == 50
    assert set(range(60, 100)) > set(draw[last[draw] == np.inf].tolist()) and (last[draw] == np.inf).sum() >= 20
    last = np.arange(100.0)
    counts = np.zeros(100)
    for _ in range(200):
        counts[_epoch_draw(100, 50, 0.4, last, rng)] += 1
    assert np.all(counts[80:] == 200)  # the 20 largest losses every epoch
    assert 0.3 < counts[:80].mean() / 200 < 0.45  # the other 30 spread over the rest
    np.testing.assert_array_equal(np.sort(_epoch_draw(10, 10, 0.0, None, np.random.default_rng(1))), np.arange(10))


def test_hard_share_trains_seeded_and_learns():
    tr, va = oscillator_episodes(16, 40, 0), oscillator_episodes(4, 40, 1)
    a = train_model(tr, va, OSC_HEADER, _tiny(epochs=6, hard_share=0.5, max_epoch_snippets=200))
    b = train_model(tr, va, OSC_HEADER, _tiny(epochs=6, hard_share=0.5, max_epoch_snippets=200))
    assert [h["val_loss"] for h in a.history] == [h["val_loss"] for h in b.history]
    uniform = train_model(tr, va, OSC_HEADER, _tiny(epochs=6, max_epoch_snippets=200))
    assert [h["train_loss"] for h in a.history] != [h["train_loss"] for h in uniform.history]
    assert a.summary["best_val_loss"] < 0.75 * a.history[0]["val_loss"]
    assert a.summary["best_val_loss"] < 2.0 * uniform.summary["best_val_loss"], (a.summary, uniform.summary)
    assert TrainConfig.from_dict(a.config.to_dict()).hard_share == 0.5
    with pytest.raises(ConfigError, match="hard_share"):
        _tiny(hard_share=1.0).validate()


def test_early_stopping_and_restored_best_weights():
    tr, va = oscillator_episodes(6, 20, 0), oscillator_episodes(2, 20, 1)
    # lr so high that validation cannot keep improving: training must stop after `patience` bad epochs
    art = train_model(tr, va, OSC_HEADER, _tiny(epochs=30, lr=0.5, early_stop_patience=2, grad_clip=None, cosine_lr=False))
    h = art.history
    best = int(np.argmin([e["val_loss"] for e in h]))
    assert len(h) == best + 1 + 2 < 30
    assert art.summary["best_epoch"] == best + 1 and h[-1]["val_loss"] > h[best]["val_loss"]
    # the returned weights are the best epoch's: recompute the validation loss with the run's fixed
    # validation masks (the 4th stream spawned from the seed, as train.py documents)
    cfg = art.config
    val = build_snippets(va, art.encoder, cfg.snippet_len)
    rng = np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(4)[3])
    masks = torch.from_numpy(training_masks(len(val), cfg.context_len, cfg.recon_len, cfg.mask_ratios, rng))
    with torch.no_grad():
        loss = float(art.model.loss(torch.from_numpy(val.snippets), masks))
    assert loss == pytest.approx(h[best]["val_loss"], rel=1e-5)


def test_bad_configs_and_short_episodes_are_clear_errors():
    tr, va = oscillator_episodes(3, 20, 0), oscillator_episodes(1, 20, 1)
    with pytest.raises(ConfigError, match="d_ffn must be even"):
        train_model(tr, va, OSC_HEADER, TrainConfig(d_ffn=33))
    with pytest.raises(ConfigError, match="shorter than the snippet length 32"):
        train_model(oscillator_episodes(3, 10, 0), va, OSC_HEADER, TrainConfig(epochs=1))
    with pytest.raises(ConfigError, match="no validation episodes"):
        train_model(tr, [], OSC_HEADER, _tiny())
    with pytest.raises(ConfigError, match="unknown preset"):
        get_preset("nope")


def test_presets_are_valid_and_carry_fit_defaults():
    for p in PRESETS.values():
        p.train_config()  # validates
        fit = fit_defaults_for(p.name)
        assert 1 <= fit.min_unmasked <= fit.max_unmasked < p.train.recon_len
    # the CPU classic preset's candidates hide as many steps as its training masks: 24 of 27 where
    # the dynamics are stable, else 1, 3 or 5
    cpu = get_preset("cpu-classic")
    resolved = fit_defaults_for("cpu-classic")
    assert cpu.fit.min_unmasked is None and (resolved.min_unmasked, resolved.max_unmasked) == (3, 3)
    short = cpu.train_config(mask_ratios=cpu.train.short_mask_ratios)
    assert short.short_mask_ratios is None  # ratios given are the ratios used
    resolved = fit_defaults_for("cpu-classic", None, short)
    assert (resolved.min_unmasked, resolved.max_unmasked, resolved.visible_counts) == (22, 26, None)
    assert unmasked_range(cpu.train_config(mask_ratios=(0.9,))) == (3, 3)
    assert unmasked_range(cpu.train_config(mask_ratios=(1.0,))) == (1, 1)  # never 0 visible
    longer = cpu.train_config(recon_len=40, mask_ratios=(0.04, 0.2, 0.9))
    assert training_visible_counts(longer) == (40 - 36, 40 - 8, 40 - 2)  # 0.9·40, 0.2·40 and 0.04·40, rounded
    lo_hi = fit_defaults_for("cpu-classic", None, longer)
    assert (lo_hi.min_unmasked, lo_hi.max_unmasked) == (4, 38)
    assert get_preset("thesis-classic").train.n_blocks == 24 and get_preset("thesis-classic").train.snippet_len == 32
    grid = get_preset("thesis-grid")
    assert (grid.train.n_blocks, grid.train.snippet_len, grid.train.mask_ratios) == (48, 13, (0.8,))
    assert (grid.fit.pwr, grid.fit.detection_err_rate, grid.fit.num_per_unmasked) == (0.27, 0.01, 6)
    assert fit_defaults_for("", SpaceSpec.discrete(100)) == grid.fit


# ----------------------------------------------------------------------------- CLI
def test_train_cli_writes_a_loadable_artifact(tmp_path):
    train, val, out = tmp_path / "train.mcap", tmp_path / "val.mcap", tmp_path / "model.pt"
    write_toy_log(train, episodes=6, steps=30, seed=0)
    write_toy_log(val, episodes=2, steps=30, seed=1)
    args = ["train", str(train), "--val", str(val), "-o", str(out), "--preset", "tiny", "--epochs", "3",
            "--actions", "--num-threads", "1", "--early-stop-patience", "0"]
    res = CliRunner().invoke(main, args + ["--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)  # stdout holds the JSON document only
    assert doc["summary"]["epochs_run"] == 3 and doc["config"]["use_actions"] is True
    assert doc["config"]["early_stop_patience"] is None
    assert "epoch 3/3" in res.stderr
    art = Artifact.load(out)
    assert art.sha256() == doc["sha256"] and art.preset == "tiny" and art.encoder.layout.action_width == 3
    res = CliRunner().invoke(main, args + ["-q"])
    assert res.exit_code == 0 and "best val loss" in res.stdout and res.stderr == ""
    res = CliRunner().invoke(main, args + ["--hard-share", "0.5", "--json", "--force"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["config"]["hard_share"] == 0.5
    res = CliRunner().invoke(main, args + ["--hard-share", "1", "--force"])
    assert res.exit_code == 2 and "--hard-share" in res.output


def test_train_cli_refuses_logs_with_different_spaces(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_toy_log(a, episodes=2, steps=20)
    header = LogHeader("Other-v0", SpaceSpec.box([-1, -1, -1], [1, 1, 1]), SpaceSpec.discrete(3), 1000, {})
    with EpisodeWriter(b, header) as w:
        w.begin_episode()
        for _ in range(20):
            w.add_step(np.zeros(3), 0, 0.0, False, False, False)
        w.end_episode(np.zeros(3))
    res = CliRunner().invoke(main, ["train", str(a), "--val", str(b), "-o", str(tmp_path / "m.pt"), "--preset", "tiny"])
    assert res.exit_code == 1
    assert "b.mcap" in res.stderr and "a.mcap" in res.stderr and "Box(3,)" in res.stderr and "Box(2,)" in res.stderr
    assert not (tmp_path / "m.pt").exists()
    res = CliRunner().invoke(main, ["train", str(a), "--val", str(a), "-o", str(tmp_path / "m.pt"), "--mask-ratios", "2"])
    assert res.exit_code == 2


def test_default_classic_preset_keeps_actions_visible_and_falls_back_without_them(tmp_path):
    """cpu-classic feeds the actions in, never masked; a log without actions trains on the states
    with a note, unless --actions asked for them."""
    cfg = get_preset("cpu-classic").train_config()
    assert cfg.use_actions and not cfg.mask_actions
    log = tmp_path / "states.mcap"
    with EpisodeWriter(log, OSC_HEADER) as w:
        for ep in oscillator_episodes(3, 40, 0):
            w.begin_episode()
            for t in range(len(ep.observations) - 1):
                w.add_step(ep.observations[t], None, 0.0, False, False, False)
            w.end_episode(ep.observations[-1])
    out = tmp_path / "m.pt"
    args = ["train", str(log), "--val", str(log), "-o", str(out), "--preset", "cpu-classic", "--epochs", "1",
            "--max-epoch-snippets", "16", "--n-blocks", "1", "--num-threads", "1", "-q"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    assert "records no actions; training on the states alone" in res.stderr
    loaded = Artifact.load(out)
    assert loaded.config.use_actions is False
    # the preset's noise levels are trained, stored and loaded with the weights
    assert loaded.config.noise_weighting and loaded.model.noise_weighting
    assert torch.all(loaded.model.noise_var > 0) and not torch.equal(loaded.model.noise_var, torch.ones(2))  # trained
    res = CliRunner().invoke(main, [*args, "--no-noise-weighting", "--force"])
    assert res.exit_code == 0 and "noise_var" not in Artifact.load(out).model.state_dict()
    res = CliRunner().invoke(main, [*args, "--actions", "--force"])
    assert res.exit_code == 1 and "records no actions" in res.stderr and "--actions" in res.stderr


def _header(env_id: str, width: int, metadata: dict[str, str] | None = None) -> LogHeader:
    return LogHeader(env_id, SpaceSpec.box([-9] * width, [9] * width), SpaceSpec.discrete(2), 20_000_000, metadata or {})


def test_relative_features_follow_the_log_and_the_environment():
    cfg = TrainConfig()
    assert resolve_relative(cfg, _header("CartPole-v1", 4)).relative_features == (0,)  # cart position
    assert resolve_relative(cfg, _header("MountainCar-v0", 2)).relative_features == ()  # the hill depends on it
    declared = _header("Robot-v0", 3, {"observation_names": json.dumps(["x", "y", "speed"]),
                                       "shift_invariant_observations": json.dumps(["y", "x"])})
    assert resolve_relative(cfg, declared).relative_features == (0, 1)
    assert resolve_relative(TrainConfig(relative_features=()), _header("CartPole-v1", 4)).relative_features == ()
    given = TrainConfig(relative_features=("pole angle", "0"))
    assert resolve_relative(given, _header("CartPole-v1", 4)).relative_features == (0, 2)
    with pytest.raises(ConfigError, match="'wheel' is not an observation component"):
        resolve_relative(TrainConfig(relative_features=("wheel",)), _header("CartPole-v1", 4))
    with pytest.raises(ConfigError, match="out of range"):
        resolve_relative(TrainConfig(relative_features=(7,)), _header("CartPole-v1", 4))
    with pytest.raises(ConfigError, match="discrete"):
        resolve_relative(TrainConfig(relative_features=(0,)), GRID_HEADER)
    assert resolve_relative(cfg, GRID_HEADER).relative_features == ()
    # a model stored before relative features existed reads every column as it is
    assert TrainConfig.from_dict({"epochs": 2}).relative_features == ()


def test_train_cli_relative_options(tmp_path):
    train, val, out = tmp_path / "train.mcap", tmp_path / "val.mcap", tmp_path / "model.pt"
    write_toy_log(train, episodes=4, steps=30, seed=0)
    write_toy_log(val, episodes=2, steps=30, seed=1)
    base = ["train", str(train), "--val", str(val), "-o", str(out), "--preset", "tiny", "--epochs", "1",
            "--num-threads", "1", "-q", "--force"]
    res = CliRunner().invoke(main, [*base, "--relative", "0"])
    assert res.exit_code == 0, res.output
    art = Artifact.load(out)
    assert art.config.relative_features == (0,) and art.model.relative == (0,)
    res = CliRunner().invoke(main, [*base, "--no-relative"])
    assert res.exit_code == 0 and Artifact.load(out).config.relative_features == ()
    res = CliRunner().invoke(main, [*base, "--relative", "nope"])
    assert res.exit_code == 1 and "'nope' is not an observation component" in res.stderr
    res = CliRunner().invoke(main, [*base, "--linear-prior", "--prior-features", "poly"])
    assert res.exit_code == 0, res.output
    assert Artifact.load(out).model.prior_features == "poly"


def test_the_linear_prior_is_fitted_stored_and_turned_off_where_it_cannot_apply(tmp_path):
    """A linear system's prior explains every change; the artifact keeps it; a discrete walk gets
    a transition table, unless its masks hide the moves."""
    art = train_model(oscillator_episodes(8, 40, 0), oscillator_episodes(2, 40, 1), OSC_HEADER,
                      _tiny(epochs=1, linear_prior=True))
    assert art.config.linear_prior and art.model.linear_prior and art.summary["prior_r2"] > 0.9999
    test = build_snippets(oscillator_episodes(2, 40, 2), art.encoder, art.snippet_len).snippets
    masks = training_masks(4, 3, 5, (0.4, 0.8), np.random.default_rng(0))
    path = art.save(tmp_path / "prior.pt")
    loaded = Artifact.load(path)
    torch.testing.assert_close(loaded.model.prior_w, art.model.prior_w, rtol=0, atol=0)
    np.testing.assert_array_equal(snippet_errors(loaded.model, test, masks), snippet_errors(art.model, test, masks))
    grid = train_model(grid_episodes(6, 20, 0), grid_episodes(2, 20, 1), GRID_HEADER,
                       _tiny(epochs=1, use_actions=True, mask_actions=False, linear_prior=True))
    assert grid.config.linear_prior and grid.summary["prior_accuracy"] == 1.0  # a deterministic walk's table
    hiding = train_model(grid_episodes(6, 20, 0), grid_episodes(2, 20, 1), GRID_HEADER,
                         _tiny(epochs=1, use_actions=True, mask_actions=True, linear_prior=True))
    assert not hiding.config.linear_prior and "prior_accuracy" not in hiding.summary  # masks hide the moves
    assert TrainConfig.from_dict({"epochs": 2}).linear_prior is False  # a model stored before it existed


def test_the_poly_prior_is_fitted_stored_and_loaded(tmp_path):
    """The poly prior explains a pushed pendulum's changes, which a linear map cannot; the
    artifact keeps its weights and feature statistics, and errors survive the round trip."""
    cfg = dict(epochs=1, use_actions=True, mask_actions=False, linear_prior=True)
    train, val = pendulum_episodes(10, 50, 0), pendulum_episodes(2, 50, 1)
    poly = train_model(train, val, PENDULUM_HEADER, _tiny(prior_features="poly", **cfg))
    linear = train_model(train, val, PENDULUM_HEADER, _tiny(**cfg))
    assert poly.config.prior_features == "poly" and poly.model.prior_features == "poly"
    assert 1 - poly.summary["prior_r2"] < 1e-3 * (1 - linear.summary["prior_r2"])
    loaded = Artifact.load(poly.save(tmp_path / "poly.pt"))
    assert loaded.model.prior_features == "poly"
    for name in ("prior_w", "prior_mu", "prior_sd", "prior_raw", "input_lo"):
        torch.testing.assert_close(getattr(loaded.model, name), getattr(poly.model, name), rtol=0, atol=0)
    test = build_snippets(pendulum_episodes(2, 50, 2), poly.encoder, poly.snippet_len).snippets
    masks = training_masks(4, 3, 5, (0.4, 0.8), np.random.default_rng(0))
    np.testing.assert_array_equal(snippet_errors(loaded.model, test, masks), snippet_errors(poly.model, test, masks))
    with pytest.raises(ConfigError, match="prior_features"):
        _tiny(prior_features="cubic").validate()
