"""Masking, losses and batched masked errors of MaskedDynamics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from _dynamics_data import grid_episodes, oscillator_episodes, pendulum_episodes

from oodd_logs.errors import ConfigError
from oodd_logs.io.spaces import SpaceSpec
from oodd_logs.model.dynamics import MaskedDynamics, check_masks, num_masked, snippet_errors, training_masks
from oodd_logs.model.snippets import FeatureEncoder, build_snippets

torch.set_num_threads(1)
C, R = 3, 6
D = C + R


def _box_model(seed: int = 0) -> tuple[MaskedDynamics, torch.Tensor]:
    eps = oscillator_episodes(4, 30, seed=seed)
    enc = FeatureEncoder(SpaceSpec.box([-9, -9], [9, 9]), None).fit(eps)
    model = MaskedDynamics(
        enc, context_len=C, recon_len=R, n_blocks=2, d_model=16, d_ffn=32,
        generator=torch.Generator().manual_seed(seed),
    )
    return model.eval(), torch.from_numpy(build_snippets(eps, enc, D).snippets[:20])


def _grid_model(mask_actions: bool = True) -> tuple[MaskedDynamics, torch.Tensor]:
    eps = grid_episodes(4, 20, seed=0)
    enc = FeatureEncoder(SpaceSpec.discrete(16), SpaceSpec.discrete(4), use_actions=True).fit(eps)
    model = MaskedDynamics(enc, context_len=C, recon_len=R, n_blocks=2, d_model=16, d_ffn=32,
                           mask_actions=mask_actions, generator=torch.Generator().manual_seed(0))
    return model.eval(), torch.from_numpy(build_snippets(eps, enc, D).snippets[:12])


def test_masked_inputs_are_hidden_from_the_network():
    model, x = _box_model()
    mask = torch.zeros(len(x), D, dtype=torch.bool)
    mask[:, [4, 6, 7]] = True
    changed = x.clone()
    changed[:, [4, 6, 7]] = torch.randn(len(x), 3, x.shape[-1]) * 100
    with torch.no_grad():
        torch.testing.assert_close(model(changed, mask), model(x, mask), rtol=0, atol=0)
        changed_visible = x.clone()
        changed_visible[:, 5] += 1.0
        assert not torch.allclose(model(changed_visible, mask), model(x, mask))


def test_mask_channel_distinguishes_masked_from_zero_tokens():
    model, x = _box_model()
    zero = x.clone()
    zero[:, 5] = 0.0
    visible = torch.zeros(len(x), D, dtype=torch.bool)
    masked = visible.clone()
    masked[:, 5] = True
    with torch.no_grad():
        assert not torch.allclose(model(zero, visible), model(zero, masked))


def test_training_masks_never_touch_context_and_mask_the_ratio():
    rng = np.random.default_rng(0)
    m = training_masks(2000, 5, 27, (0.9,), rng)
    assert m.shape == (2000, 32) and m.dtype == bool
    assert not m[:, :5].any()
    assert (m.sum(1) == 24).all()  # round(0.9 * 27) = 24
    m2 = training_masks(3000, 5, 8, (0.5, 0.8), np.random.default_rng(1))
    counts = m2.sum(1)
    assert set(np.unique(counts)) == {4, 6} and not m2[:, :5].any()
    assert abs((counts == 4).mean() - 0.5) < 0.05
    # positions are uniform over the reconstruction window
    freq = m[:, 5:].mean(0)
    assert np.all(np.abs(freq - 24 / 27) < 0.03)
    np.testing.assert_array_equal(training_masks(10, 2, 4, (0.5,), np.random.default_rng(3)),
                                  training_masks(10, 2, 4, (0.5,), np.random.default_rng(3)))
    assert num_masked(0.01, 8) == 1 and num_masked(1.0, 8) == 8 and num_masked(0.8, 8) == 6
    with pytest.raises(ConfigError):
        training_masks(1, 2, 4, (1.5,), rng)


def test_loss_covers_the_whole_snippet():
    model, x = _box_model()
    mask = torch.from_numpy(training_masks(len(x), C, R, (0.5,), np.random.default_rng(0)))
    with torch.no_grad():
        pred = model(x, mask)
        pos = model.position_losses(pred, x)
        manual = ((pred - x) ** 2).mean()
        torch.testing.assert_close(model.loss(x, mask), manual)
        torch.testing.assert_close(pos.mean(), manual)


def test_discrete_loss_is_cross_entropy_over_state_groups_only():
    model, x = _grid_model()
    with torch.no_grad():
        pred = model(x, torch.zeros(len(x), D, dtype=torch.bool))
        assert pred.shape == (len(x), D, 16)
        expected = torch.nn.functional.cross_entropy(pred.reshape(-1, 16), x[..., :16].argmax(-1).reshape(-1),
                                                     reduction="none").view(len(x), D)
        torch.testing.assert_close(model.position_losses(pred, x), expected)
        perfect = (x[..., :16] * 50 - 25)  # huge logit on the right cell
        assert model.position_losses(perfect, x).max() < 1e-6


def _loop_errors(model, x, masks):
    out = torch.zeros(len(x), len(masks))
    with torch.no_grad():
        for j, m in enumerate(masks):
            mm = m.expand(len(x), -1)
            pos = model.position_losses(model(x, mm), x)
            out[:, j] = pos[:, m].mean(dim=1)
    return out


def test_visible_actions_stay_inputs_under_a_mask():
    """With actions kept visible, a masked step hides its state but not its action."""
    model, x = _grid_model(mask_actions=False)
    mask = torch.zeros(len(x), D, dtype=torch.bool)
    mask[:, [4, 6]] = True
    state = slice(0, model.layout.state_width)
    new_state = x.clone()
    new_state[:, [4, 6], state] = torch.randn(len(x), 2, model.layout.state_width) * 100
    new_action = x.clone()
    new_action[:, [4, 6], model.layout.action_slice] = torch.roll(x[:, [4, 6], model.layout.action_slice], 1, dims=-1)
    with torch.no_grad():
        torch.testing.assert_close(model(new_state, mask), model(x, mask), rtol=0, atol=0)
        assert not torch.allclose(model(new_action, mask), model(x, mask))
        hiding, _ = _grid_model(mask_actions=True)
        torch.testing.assert_close(hiding(new_action, mask), hiding(x, mask), rtol=0, atol=0)


@pytest.mark.parametrize("which", ["box", "grid", "grid-visible-actions"])
def test_masked_errors_match_a_per_mask_loop_and_chunking(which):
    model, x = _box_model() if which == "box" else _grid_model(mask_actions=which == "grid")
    masks = torch.from_numpy(training_masks(5, C, R, (0.3, 0.6, 0.9), np.random.default_rng(2)))
    with torch.no_grad():
        batched = model.masked_errors(x, masks)
        small_chunks = model.masked_errors(x, masks, chunk_rows=7)
    assert batched.shape == (len(x), 5)
    torch.testing.assert_close(batched, _loop_errors(model, x, masks), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(small_chunks, batched, rtol=1e-5, atol=1e-6)
    np_err = snippet_errors(model, x.numpy(), masks.numpy(), batch_size=3)
    assert np_err.dtype == np.float64 and np_err.shape == (len(x), 5)
    np.testing.assert_allclose(np_err, batched.numpy(), rtol=1e-5, atol=1e-6)


def test_masked_errors_reject_bad_masks():
    model, x = _box_model()
    bad = torch.zeros(2, D, dtype=torch.bool)
    bad[0, 1] = True  # a context position
    bad[1, 5] = True
    with pytest.raises(ConfigError, match="context"):
        model.masked_errors(x, bad)
    with pytest.raises(ConfigError, match="mask nothing"):
        check_masks(np.zeros((1, D), bool), C, D)
    with pytest.raises(ConfigError, match="shape"):
        snippet_errors(model, x.numpy(), np.ones((1, D + 1), bool))
    with pytest.raises(ConfigError, match="snippets must have shape"):
        snippet_errors(model, x.numpy()[:, :-1], np.eye(D, dtype=bool)[C:C + 1])


def test_reconstruct_returns_raw_units():
    model, x = _box_model()
    enc = model.encoder
    mask = torch.zeros(D, dtype=torch.bool)
    out = model.reconstruct(x, mask)
    assert out.shape == (len(x), D, 2) and out.dtype == np.float64
    with torch.no_grad():
        pred = model(x, mask.expand(len(x), -1)).numpy()
    np.testing.assert_allclose(out, pred * enc.obs_std_ + enc.obs_mean_, rtol=1e-6)
    gm, gx = _grid_model()
    cells = gm.reconstruct(gx, mask)
    assert cells.shape == (len(gx), D, 1) and set(np.unique(cells)) <= set(range(16))


def _loop_errors_with(model, net, x, masks):
    """The per-mask loop of the plain formula, through ``net`` (the model's network or its bf16 copy)."""
    out = torch.zeros(len(x), len(masks))
    with torch.no_grad():
        for j, m in enumerate(masks):
            pos = model.position_losses(model._predict(net, x, m.expand(len(x), -1)), x)
            out[:, j] = pos[:, m].mean(dim=1)
    return out


@pytest.mark.parametrize("which", ["box", "grid-visible-actions"])
def test_bf16_errors_are_the_bf16_network_s_per_mask_loop(which):
    """precision="bf16" runs the bf16 copy of the network: the batched, chunked errors agree with the
    plain per-mask formula through that copy, and differ from the float32 errors only by rounding."""
    model, x = _box_model() if which == "box" else _grid_model(mask_actions=False)
    masks = torch.from_numpy(training_masks(5, C, R, (0.3, 0.6, 0.9), np.random.default_rng(2)))
    with torch.no_grad():
        low = model.masked_errors(x, masks, precision="bf16")
        chunks = model.masked_errors(x, masks, precision="bf16", chunk_rows=7)
        full = model.masked_errors(x, masks)
    net = model.inference_net("bf16")
    assert net.blocks[0].proj_in.weight.dtype == torch.bfloat16
    torch.testing.assert_close(low, _loop_errors_with(model, net, x, masks), rtol=0.05, atol=1e-3)
    torch.testing.assert_close(chunks, low, rtol=0.05, atol=1e-3)
    torch.testing.assert_close(low, full, rtol=0.2, atol=1e-2)
    assert not torch.equal(low, full)
    np.testing.assert_array_equal(snippet_errors(model, x.numpy(), masks.numpy(), precision="bf16"),
                                  low.double().numpy())
    with pytest.raises(ConfigError, match="precision"):
        model.masked_errors(x, masks, precision="fp16")


def test_the_bf16_network_follows_the_weights():
    """The bf16 copy is made once, remade when a weight changes, and left out of pickles and the state dict."""
    import pickle

    model, x = _box_model()
    net = model.inference_net("bf16")
    assert model.inference_net("bf16") is net
    with torch.no_grad():
        model.net.blocks[0].proj_in.weight.mul_(2.0)
    again = model.inference_net("bf16")
    assert again is not net
    torch.testing.assert_close(again.blocks[0].proj_in.weight.float(), model.net.blocks[0].proj_in.weight,
                               rtol=1e-2, atol=1e-3)
    assert "_bf16_net" not in pickle.loads(pickle.dumps(model)).__dict__
    assert not any("bf16" in k for k in model.state_dict())


def _weighted_model(seed: int = 0) -> tuple[MaskedDynamics, torch.Tensor]:
    eps = oscillator_episodes(4, 30, seed=seed)
    enc = FeatureEncoder(SpaceSpec.box([-9, -9], [9, 9]), None).fit(eps)
    model = MaskedDynamics(enc, context_len=C, recon_len=R, n_blocks=2, d_model=16, d_ffn=32, noise_weighting=True,
                           generator=torch.Generator().manual_seed(seed))
    return model, torch.from_numpy(build_snippets(eps, enc, D).snippets[:20])


def test_noise_weighting_divides_each_variable_by_its_level():
    model, x = _weighted_model()
    plain, _ = _box_model()
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if k != "noise_var"})
    model.eval()
    model.noise_var.copy_(torch.tensor([0.5, 4.0]))
    mask = torch.zeros(len(x), D, dtype=torch.bool)
    mask[:, [4, 7]] = True
    with torch.no_grad():
        pred = plain(x, mask)
        sq = (pred - x).pow(2)
        torch.testing.assert_close(model.position_losses(pred, x), (sq / torch.tensor([0.5, 4.0])).mean(-1))
        _, per_var = model.masked_errors(x, mask[:1], per_variable=True)
        _, plain_var = plain.masked_errors(x, mask[:1], per_variable=True)
        torch.testing.assert_close(per_var, plain_var / torch.tensor([0.5, 4.0]))
        # the evaluation loss is the Gaussian likelihood: weighted errors plus the mean log level
        assert model.loss_offset() == pytest.approx(float(np.log([0.5, 4.0]).mean()))
    # eval mode leaves the levels alone; training mode moves them towards the batch's error
    before = model.noise_var.clone()
    model.loss(x, mask)
    torch.testing.assert_close(model.noise_var, before)
    model.train()
    with torch.no_grad():
        level = (model(x, mask) - x).pow(2).mean(dim=(0, 1))
    model.loss(x, mask)
    torch.testing.assert_close(model.noise_var, before + 0.01 * (level - before))


def test_noise_weighting_tracks_a_noisy_variable():
    """Trained on a state whose second variable carries 100x the noise of the first, the level of
    the second ends far above the first's, and each level near that variable's squared error."""
    rng = np.random.default_rng(0)
    eps = oscillator_episodes(8, 40, seed=1)
    for ep in eps:
        ep.observations[:, 1] += rng.normal(0, 1.0, len(ep.observations))
        ep.observations[:, 0] += rng.normal(0, 0.01, len(ep.observations))
    enc = FeatureEncoder(SpaceSpec.box([-9, -9], [9, 9]), None).fit(eps)
    model = MaskedDynamics(enc, context_len=C, recon_len=R, n_blocks=2, d_model=16, d_ffn=32, noise_weighting=True,
                           generator=torch.Generator().manual_seed(0))
    x = torch.from_numpy(build_snippets(eps, enc, D).snippets)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = np.random.default_rng(2)
    model.train()
    for _ in range(400):
        idx = torch.from_numpy(gen.integers(0, len(x), 64))
        mask = torch.from_numpy(training_masks(64, C, R, (0.3,), gen))
        loss = model.loss(x[idx], mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert model.noise_var[1] > 3 * model.noise_var[0]
    # with the weights held, the levels settle on the squared error of each variable
    mask = torch.from_numpy(training_masks(len(x), C, R, (0.3,), np.random.default_rng(3)))
    with torch.no_grad():
        for _ in range(1000):
            model.loss(x, mask)
        sq = (model(x, mask) - x).pow(2).mean(dim=(0, 1))  # whole snippets, as the loss averages
    torch.testing.assert_close(model.noise_var, sq, rtol=0.01, atol=0)


def _relative_model() -> tuple[MaskedDynamics, torch.Tensor]:
    eps = oscillator_episodes(4, 30, seed=0)
    enc = FeatureEncoder(SpaceSpec.box([-9, -9], [9, 9]), None).fit(eps)
    model = MaskedDynamics(enc, context_len=C, recon_len=R, n_blocks=2, d_model=16, d_ffn=32, relative=(0,),
                           generator=torch.Generator().manual_seed(0))
    return model.eval(), torch.from_numpy(build_snippets(eps, enc, D).snippets[:20])


def test_relative_columns_shift_with_the_snippet():
    """A relative column moved by the same amount at every step of a snippet moves its predictions
    by that amount and leaves the other column's predictions and every error unchanged."""
    model, x = _relative_model()
    moved = x.clone()
    moved[..., 0] += 5.0  # far beyond anything in training
    mask = torch.zeros(len(x), D, dtype=torch.bool)
    mask[:, [4, 6, 7]] = True
    masks = torch.from_numpy(training_masks(4, C, R, (0.5,), np.random.default_rng(0)))
    with torch.no_grad():
        a, b = model(x, mask), model(moved, mask)
        torch.testing.assert_close(b[..., 0], a[..., 0] + 5.0)
        torch.testing.assert_close(b[..., 1], a[..., 1])
        fast = model.masked_errors(moved, masks)  # no grad: the shared-encoder fast path
    torch.testing.assert_close(fast, model.masked_errors(x, masks).detach(), rtol=1e-4, atol=1e-5)
    with torch.enable_grad():  # grad mode: the plain per-mask path
        plain = model.masked_errors(moved, masks)
    torch.testing.assert_close(plain.detach(), fast, rtol=1e-4, atol=1e-5)
    # without relative columns the same move changes the errors
    flat, _ = _box_model()
    with torch.no_grad():
        assert not torch.allclose(flat.masked_errors(moved, masks), flat.masked_errors(x, masks), rtol=1e-3)


def test_relative_columns_are_checked():
    eps = oscillator_episodes(2, 20, seed=0)
    enc = FeatureEncoder(SpaceSpec.box([-9, -9], [9, 9]), None).fit(eps)
    with pytest.raises(ConfigError, match="continuous state columns"):
        MaskedDynamics(enc, context_len=C, recon_len=R, n_blocks=1, d_model=8, d_ffn=16, relative=(2,))
    with pytest.raises(ConfigError, match="context step"):
        MaskedDynamics(enc, context_len=0, recon_len=R, n_blocks=1, d_model=8, d_ffn=16, relative=(0,))


def _prior_model(seed: int = 0, scale: float = 1.0) -> tuple[MaskedDynamics, torch.Tensor]:
    """A linear-prior model fitted on the oscillator, and snippets of it with every state scaled
    by ``scale`` (a linear system's scaled trajectory is one of the same system)."""
    eps = oscillator_episodes(6, 40, seed=seed)
    enc = FeatureEncoder(SpaceSpec.box([-9, -9], [9, 9]), None).fit(eps)
    model = MaskedDynamics(enc, context_len=C, recon_len=R, n_blocks=2, d_model=16, d_ffn=32, linear_prior=True,
                           generator=torch.Generator().manual_seed(seed))
    model.fit_prior(torch.from_numpy(build_snippets(eps, enc, D).snippets))
    scaled = [dataclasses.replace(e, observations=e.observations * np.float32(scale)) for e in eps]
    return model.eval(), torch.from_numpy(build_snippets(scaled, enc, D).snippets)


def test_the_linear_prior_recovers_linear_dynamics_and_extrapolates_them():
    """On a linear system the fitted prior rolls every hidden stretch forward exactly, also for
    states three times beyond the training range, where the network only sees its range's edge."""
    model, x = _prior_model()
    assert model.fit_prior(x) > 0.9999
    _, far = _prior_model(scale=3.0)
    masks = torch.from_numpy(training_masks(6, C, R, (0.2, 0.5, 1.0), np.random.default_rng(1)))
    with torch.no_grad():
        model.net.decoder.weight.zero_()  # the network's correction is zero: what is left is the prior
        model.net.decoder.bias.zero_()
        for tokens in (x[:10], far[:10]):
            assert model.masked_errors(tokens, masks).max() < 1e-6
        # the network reads the scaled snippets at the training range's edge
        held = model._held(far)
        assert torch.all(held <= model.input_hi) and torch.all(held >= model.input_lo)
        assert (held != far).any() and torch.equal(model._held(x), x)


def test_the_linear_prior_never_reads_a_hidden_state():
    model, x = _prior_model()
    mask = torch.zeros(len(x), D, dtype=torch.bool)
    mask[:, [4, 5, 8]] = True
    changed = x.clone()
    changed[:, [4, 5, 8]] = torch.randn(len(x), 3, 2) * 50
    with torch.no_grad():
        torch.testing.assert_close(model.prior(changed, mask), model.prior(x, mask), rtol=0, atol=0)
        torch.testing.assert_close(model(changed, mask), model(x, mask), rtol=0, atol=0)
        torch.testing.assert_close(model.prior(x, mask)[:, ~mask[0]], x[:, ~mask[0]])


def test_the_linear_prior_fast_path_is_the_per_mask_loop():
    model, _ = _prior_model(seed=3)
    _, x = _prior_model(seed=3, scale=1.5)  # partly beyond the range, so the held inputs matter
    x = x[:15]
    masks = torch.from_numpy(training_masks(5, C, R, (0.2, 0.6, 0.9), np.random.default_rng(4)))
    with torch.no_grad():
        fast = model.masked_errors(x, masks, chunk_rows=8)
    torch.testing.assert_close(fast, _loop_errors(model, x, masks), rtol=1e-5, atol=1e-6)
    with torch.enable_grad():
        plain = model.masked_errors(x, masks)
    torch.testing.assert_close(plain.detach(), fast, rtol=1e-5, atol=1e-6)


def test_the_linear_prior_is_checked():
    model, _ = _grid_model(mask_actions=True)
    with pytest.raises(ConfigError, match="masks never hide"):
        MaskedDynamics(model.encoder, context_len=C, recon_len=R, n_blocks=1, d_model=8, d_ffn=16, linear_prior=True)
    two = FeatureEncoder(SpaceSpec.multi_discrete([4, 4]), None).fit(
        [dataclasses.replace(e, observations=np.stack([e.observations % 4, e.observations // 4], axis=1), actions=None)
         for e in grid_episodes(2, 10, seed=0)])
    with pytest.raises(ConfigError, match="one discrete state"):
        MaskedDynamics(two, context_len=C, recon_len=R, n_blocks=1, d_model=8, d_ffn=16, linear_prior=True)
    eps = oscillator_episodes(2, 20, seed=0)
    enc = FeatureEncoder(SpaceSpec.box([-9, -9], [9, 9]), None).fit(eps)
    with pytest.raises(ConfigError, match="context step"):
        MaskedDynamics(enc, context_len=0, recon_len=R, n_blocks=1, d_model=8, d_ffn=16, linear_prior=True)


def _pendulum_prior(features: str, seed: int = 0, gravity: float = 9.8) -> tuple[MaskedDynamics, torch.Tensor, float]:
    """A prior model with ``features`` fitted on the pushed pendulum, snippets of a pendulum with
    ``gravity``, and the prior's one-step R²."""
    eps = pendulum_episodes(12, 60, seed=seed)
    enc = FeatureEncoder(SpaceSpec.box([-9, -9], [9, 9]), SpaceSpec.discrete(2), use_actions=True).fit(eps)
    model = MaskedDynamics(enc, context_len=C, recon_len=R, n_blocks=2, d_model=16, d_ffn=32, mask_actions=False,
                           linear_prior=True, prior_features=features, generator=torch.Generator().manual_seed(seed))
    r2 = model.fit_prior(torch.from_numpy(build_snippets(eps, enc, D).snippets))
    test = pendulum_episodes(4, 60, seed=seed + 100, gravity=gravity)
    with torch.no_grad():
        model.net.decoder.weight.zero_()  # the network's correction is zero: what is left is the prior
        model.net.decoder.bias.zero_()
    return model.eval(), torch.from_numpy(build_snippets(test, enc, D).snippets), r2


def test_the_poly_prior_rolls_nonlinear_physics_where_the_linear_one_drifts():
    """A pendulum's sin θ is in the poly library: its prior rolls every hidden stretch forward
    near exactly where the linear prior's error is orders of magnitude larger; a changed gravity
    stands out of it."""
    masks = torch.from_numpy(training_masks(6, C, R, (0.5, 1.0), np.random.default_rng(1)))
    poly, x, r2_poly = _pendulum_prior("poly")
    lin, _, r2_lin = _pendulum_prior("linear")
    assert poly.prior_features == "poly" and r2_poly > 0.999999 and r2_lin < r2_poly
    with torch.no_grad():
        e_poly, e_lin = poly.masked_errors(x, masks), lin.masked_errors(x, masks)
        _, heavy, _ = _pendulum_prior("poly", gravity=12.0)
        e_heavy = poly.masked_errors(heavy, masks)
    inside = ((x[..., :2] <= poly.input_hi[:2]) & (x[..., :2] >= poly.input_lo[:2])).all(-1).all(-1)
    assert inside.sum() > len(x) / 2  # beyond the training range the sine reads the range's edge
    assert e_poly[inside].max() < 1e-5 and e_lin.median() > 1e3 * e_poly.median()
    assert e_heavy.median() > 1e3 * e_poly.median()


def test_the_poly_prior_never_reads_a_hidden_state_and_its_fast_path_is_the_loop():
    model, x, _ = _pendulum_prior("poly", seed=2)
    with torch.no_grad():
        model.net.decoder.weight.normal_(0, 0.1)  # a network correction, so both parts are compared
    x = x[:15]
    mask = torch.zeros(len(x), D, dtype=torch.bool)
    mask[:, [4, 5, 8]] = True
    changed = x.clone()
    changed[:, [4, 5, 8], :2] = torch.randn(len(x), 3, 2) * 50
    masks = torch.from_numpy(training_masks(5, C, R, (0.2, 0.6, 0.9), np.random.default_rng(4)))
    with torch.no_grad():
        torch.testing.assert_close(model(changed, mask), model(x, mask), rtol=0, atol=0)
        fast = model.masked_errors(x, masks, chunk_rows=8)
    torch.testing.assert_close(fast, _loop_errors(model, x, masks), rtol=1e-5, atol=1e-6)
    with pytest.raises(ConfigError, match="prior features"):
        MaskedDynamics(model.encoder, context_len=C, recon_len=R, n_blocks=1, d_model=8, d_ffn=16, mask_actions=False,
                       linear_prior=True, prior_features="cubic")


def _grid_prior_model() -> tuple[MaskedDynamics, torch.Tensor]:
    eps = grid_episodes(12, 40, seed=0)
    enc = FeatureEncoder(SpaceSpec.discrete(16), SpaceSpec.discrete(4), use_actions=True).fit(eps)
    model = MaskedDynamics(enc, context_len=C, recon_len=R, n_blocks=2, d_model=16, d_ffn=32, mask_actions=False,
                           linear_prior=True, generator=torch.Generator().manual_seed(0))
    x = torch.from_numpy(build_snippets(eps, enc, D).snippets)
    assert model.fit_prior(x) == 1.0  # the walk is deterministic given the cell and the move
    return model.eval(), x


def test_a_discrete_prior_rolls_the_transition_table_over_hidden_steps():
    """On a deterministic walk the table predicts every hidden cell from the last visible one and
    the moves: with the network's output zeroed the errors stay small for stretches of any
    length (the table's smoothing only), a wrong move makes them large, and a hidden cell is
    never read."""
    model, x = _grid_prior_model()
    test = torch.from_numpy(build_snippets(grid_episodes(3, 30, seed=5), model.encoder, D).snippets)
    masks = torch.from_numpy(training_masks(6, C, R, (0.2, 0.5, 1.0), np.random.default_rng(1)))
    with torch.no_grad():
        model.net.decoder.weight.zero_()
        model.net.decoder.bias.zero_()
        errors = model.masked_errors(test, masks)
        assert errors.mean() < 0.1 and errors.max() < 0.5  # against log(16) = 2.8 for a uniform guess
        moved = test.clone()
        acts = model.layout.action_slice
        moved[:, :, acts] = torch.roll(test[:, :, acts], 1, dims=-1)  # every move turned: the cells no longer follow
        assert model.masked_errors(moved, masks).mean() > 20 * errors.mean()
        mask = torch.zeros(len(test), D, dtype=torch.bool)
        mask[:, [4, 5, 8]] = True
        hidden = test.clone()
        hidden[:, [4, 5, 8], :16] = torch.roll(test[:, [4, 5, 8], :16], 3, dims=-1)
        torch.testing.assert_close(model.prior(hidden, mask), model.prior(test, mask), rtol=0, atol=0)
        torch.testing.assert_close(model.masked_errors(test, masks, chunk_rows=7), _loop_errors(model, test, masks),
                                   rtol=1e-5, atol=1e-6)


def test_whitened_errors_need_continuous_states():
    from oodd_logs.model.dynamics import fit_whitening

    model, x = _grid_model(mask_actions=True)
    masks = np.zeros((1, D), bool)
    masks[0, C:] = True
    with pytest.raises(ConfigError, match="continuous"):
        fit_whitening(model, x.numpy(), masks)


def _noise_model(seed: int = 0) -> tuple[MaskedDynamics, torch.Tensor]:
    eps = oscillator_episodes(4, 30, seed=seed)
    enc = FeatureEncoder(SpaceSpec.box([-9, -9], [9, 9]), None).fit(eps)
    model = MaskedDynamics(enc, context_len=C, recon_len=R, n_blocks=2, d_model=16, d_ffn=32, noise_weighting=True,
                           predicted_noise=True, generator=torch.Generator().manual_seed(seed))
    return model.eval(), torch.from_numpy(build_snippets(eps, enc, D).snippets[:20])


def test_predicted_noise_counts_each_error_against_its_predicted_level():
    model, x = _noise_model()
    assert model.net.decoder.out_features == model.layout.output_width + 2  # one log level per continuous state
    with torch.no_grad():
        model.noise_var.copy_(torch.tensor([0.5, 4.0]))
        model.net.decoder.bias[2:] += torch.tensor([1.0, -2.0])  # the log levels' outputs
    mask = torch.zeros(len(x), D, dtype=torch.bool)
    mask[:, [4, 7]] = True
    with torch.no_grad():
        pred = model(x, mask)
        s = model.log_scale(pred)
        torch.testing.assert_close(s, 6.0 * torch.tanh(pred[..., 2:] / 6.0))
        assert float(s[..., 0].mean()) > float(s[..., 1].mean())
        sq = (pred[..., :2] - x).pow(2) / torch.tensor([0.5, 4.0]) / s.exp()
        torch.testing.assert_close(model.position_losses(pred, x), sq.mean(-1))
        torch.testing.assert_close(model.position_nll(pred, x), sq.mean(-1) + s.mean(-1))
        # with the mask, the levels apply at the hidden positions only: a visible state's
        # prediction is its own input, and training must not buy likelihood there
        plain = (pred[..., :2] - x).pow(2) / torch.tensor([0.5, 4.0])
        m = mask.unsqueeze(-1)
        torch.testing.assert_close(model.position_losses(pred, x, mask), torch.where(m, sq, plain).mean(-1))
        torch.testing.assert_close(model.position_nll(pred, x, mask),
                                   torch.where(m, sq, plain).mean(-1) + (s * m).mean(-1))
        torch.testing.assert_close(model.loss(x, mask), model.position_nll(pred, x, mask).mean() + model.loss_offset())
        # the shared-pass inference path gives the per-mask loop's errors
        masks = torch.from_numpy(training_masks(5, C, R, (0.3, 0.6, 0.9), np.random.default_rng(2)))
        torch.testing.assert_close(model.masked_errors(x, masks), _loop_errors(model, x, masks), rtol=1e-5, atol=1e-6)
        # reconstructions are the state outputs only, in raw units
        assert model.reconstruct(x, mask[0]).shape == (len(x), D, 2)


def test_predicted_noise_learns_where_reconstruction_is_hard():
    """Trained on oscillators observed 20x noisier wherever the first state is positive, the model
    predicts a higher error level there, and its errors there no longer stand above the rest."""
    rng = np.random.default_rng(0)
    eps = oscillator_episodes(12, 40, seed=1)
    for ep in eps:
        hard = ep.observations[:, 0] > 0
        ep.observations += rng.normal(0, 1, ep.observations.shape) * np.where(hard, 0.2, 0.01)[:, None]
    enc = FeatureEncoder(SpaceSpec.box([-9, -9], [9, 9]), None).fit(eps)
    x = torch.from_numpy(build_snippets(eps, enc, D).snippets)
    hard = x[..., 0] > float(torch.from_numpy(-enc.obs_mean_[:1] / enc.obs_std_[:1]))  # raw x > 0, standardised

    def trained(predicted_noise: bool) -> MaskedDynamics:
        model = MaskedDynamics(enc, context_len=C, recon_len=R, n_blocks=2, d_model=16, d_ffn=32, noise_weighting=True,
                               predicted_noise=predicted_noise, generator=torch.Generator().manual_seed(0))
        opt = torch.optim.Adam(model.parameters(), lr=3e-3)
        gen = np.random.default_rng(2)
        model.train()
        for _ in range(600):
            idx = torch.from_numpy(gen.integers(0, len(x), 64))
            loss = model.loss(x[idx], torch.from_numpy(training_masks(64, C, R, (0.5,), gen)))
            opt.zero_grad()
            loss.backward()
            opt.step()
        return model.eval()

    mask = torch.from_numpy(training_masks(len(x), C, R, (0.5,), np.random.default_rng(3)))
    ratios = {}
    for predicted_noise in (False, True):
        model = trained(predicted_noise)
        with torch.no_grad():
            pred = model(x, mask)
            pos = model.position_losses(pred, x)
            if predicted_noise:
                s = model.log_scale(pred).mean(-1)
                assert float(s[mask & hard].mean()) > float(s[mask & ~hard].mean()) + 1.0, (float(s[mask & hard].mean()), float(s[mask & ~hard].mean()))
        ratios[predicted_noise] = float(pos[mask & hard].mean() / pos[mask & ~hard].mean())
    assert ratios[False] > 3
    assert ratios[True] < 1.5
