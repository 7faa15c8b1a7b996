"""The gMLP backbone: shapes, initialisation, position information only through W."""

from __future__ import annotations

import pytest
import torch

from oodd_logs.model import gmlp
from oodd_logs.model.gmlp import GMLP, SpatialGatingUnit

torch.set_num_threads(1)


def _net(seed: int = 0, **kw) -> GMLP:
    args = dict(d_in=5, d_out=3, seq_len=7, n_blocks=3, d_model=16, d_ffn=32)
    args.update(kw)
    return GMLP(**args, generator=torch.Generator().manual_seed(seed))


def test_shapes_and_layers():
    net = _net()
    out = net(torch.randn(4, 7, 5))
    assert out.shape == (4, 7, 3)
    b = net.blocks[0]
    assert (b.proj_in.in_features, b.proj_in.out_features) == (16, 32)  # U: d -> f
    assert (b.proj_out.in_features, b.proj_out.out_features) == (16, 16)  # V: f/2 -> d
    assert b.sgu.weight.shape == (7, 7) and b.sgu.bias.shape == (7,)
    assert not any("pos" in name for name, _ in net.named_parameters())
    with pytest.raises(ValueError, match="sequence length"):
        net(torch.randn(2, 6, 5))


def test_sgu_starts_near_identity_gate():
    sgu = SpatialGatingUnit(d_ffn=8, seq_len=10)
    assert sgu.weight.abs().max() <= 1e-3 / 10
    assert torch.all(sgu.bias == 1.0)
    with pytest.raises(ValueError, match="even"):
        SpatialGatingUnit(d_ffn=7, seq_len=3)


def test_initialisation_is_seeded():
    a, b, c = _net(1), _net(1), _net(2)
    for (n, p), (_, q) in zip(a.named_parameters(), b.named_parameters(), strict=True):
        assert torch.equal(p, q), n
    assert any(not torch.equal(p, r) for p, r in zip(a.parameters(), c.parameters(), strict=True))


def test_without_spatial_weights_the_network_is_position_blind():
    """No positional embeddings: with W = 0 (and a uniform bias) the network is equivariant to
    permuting positions; learned W is the only source of position information."""
    net = _net(3)
    x = torch.randn(2, 7, 5)
    perm = torch.randperm(7, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        for blk in net.blocks:
            blk.sgu.weight.zero_()
        y, yp = net(x), net(x[:, perm])
        torch.testing.assert_close(yp, y[:, perm])
        for blk in net.blocks:
            blk.sgu.weight.normal_(0, 0.5, generator=torch.Generator().manual_seed(1))
        y, yp = net(x), net(x[:, perm])
    assert not torch.allclose(yp, y[:, perm], atol=1e-4)


def test_flop_count_matches_layer_sizes():
    net = _net(d_in=5, d_out=3, seq_len=7, n_blocks=1, d_model=16, d_ffn=32)
    expected = 2 * (7 * 5 * 16 + 7 * 16 * 3 + 7 * 16 * 32 + 7 * 16 * 16 + 7 * 7 * 16)
    assert net.flops_per_sequence() == expected


@pytest.fixture(params=[True, False], ids=["fused-kernels", "separate-ops"])
def kernels(request, monkeypatch):
    """Every inference-path test runs with the fused oneDNN kernels and with plain torch ops."""
    monkeypatch.setattr(gmlp, "FUSED_CPU_KERNELS", request.param)
    return request.param


def test_the_inference_path_computes_the_training_path_s_map(kernels):
    net = GMLP(d_in=5, d_out=4, seq_len=9, n_blocks=3, d_model=16, d_ffn=32, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():  # give W and b real values: the initial W is ~0 and would hide a mistake there
        for blk in net.blocks:
            blk.sgu.weight.normal_(0, 0.3, generator=torch.Generator().manual_seed(2))
            blk.sgu.bias.normal_(0, 1, generator=torch.Generator().manual_seed(3))
    x = torch.randn(7, 9, 5, generator=torch.Generator().manual_seed(4))
    with torch.enable_grad():
        ref = net(x)  # autograd path
    assert ref.requires_grad
    with torch.inference_mode():
        fast = net(x)  # fused, in-place path
    assert not fast.requires_grad
    torch.testing.assert_close(fast, ref.detach(), rtol=1e-5, atol=1e-5)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        low = net(x)  # under autocast the eager form runs (float32 residual stream)
    torch.testing.assert_close(low.float(), ref.detach(), rtol=0.1, atol=0.1)


def test_fused_kernels_are_the_plain_ops():
    """linear_gelu / linear_add compute GELU(xWᵀ + b) and xWᵀ + b + r, fused or not."""
    g = torch.Generator().manual_seed(0)
    x, w, b = torch.randn(50, 16, generator=g), torch.randn(24, 16, generator=g), torch.randn(24, generator=g)
    r = torch.randn(50, 24, generator=g)
    with torch.inference_mode():
        torch.testing.assert_close(gmlp.linear_gelu(x, w, b), torch.nn.functional.gelu(x @ w.t() + b), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(gmlp.linear_add(x, w, b, r), x @ w.t() + b + r, rtol=1e-5, atol=1e-6)
        xb, wb, bb, rb = (t.bfloat16() for t in (x, w, b, r))
        torch.testing.assert_close(gmlp.linear_gelu(xb, wb, bb).float(),
                                   torch.nn.functional.gelu(xb.float() @ wb.float().t() + bb.float()), rtol=0.02, atol=0.05)


def test_bf16_takes_the_plain_ops_where_onednn_has_no_bf16_kernels(monkeypatch):
    """A CPU without bf16 units cannot build a fused bf16 matmul: bf16 inputs then run as separate
    torch ops, with the same result, while fp32 keeps the fused kernels."""
    monkeypatch.setattr(gmlp, "_onednn_bf16", lambda: False)
    g = torch.Generator().manual_seed(0)
    x, w, b = torch.randn(20, 8, generator=g), torch.randn(12, 8, generator=g), torch.randn(12, generator=g)
    r = torch.randn(20, 12, generator=g)
    xb, wb, bb, rb = (t.bfloat16() for t in (x, w, b, r))
    assert not gmlp._fused(xb) and gmlp._fused(x) == (torch.backends.mkldnn.is_available() and gmlp.FUSED_CPU_KERNELS)
    with torch.inference_mode():
        torch.testing.assert_close(gmlp.linear_gelu(xb, wb, bb), torch.nn.functional.gelu(torch.nn.functional.linear(xb, wb, bb)))
        torch.testing.assert_close(gmlp.linear_add(xb, wb, bb, rb), torch.addmm(rb, xb, wb.t()) + bb)


def _masked_case() -> tuple[GMLP, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A network with non-trivial spatial weights, 6 snippets of 9 tokens (F = 4), 3 masks, and
    every (snippet, mask) pair as the plain forward's input ``(6·3, 9, 5)``, row ``i·M + j``."""
    net = GMLP(d_in=5, d_out=4, seq_len=9, n_blocks=3, d_model=16, d_ffn=32, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        for blk in net.blocks:
            blk.sgu.weight.normal_(0, 0.3, generator=torch.Generator().manual_seed(2))
    tokens = torch.randn(6, 9, 4, generator=torch.Generator().manual_seed(5))
    masks = torch.zeros(3, 9, dtype=torch.bool)
    masks[0, 3:] = True
    masks[1, [2, 5, 8]] = True
    masks[2, 4] = True
    b, M = tokens.shape[0], masks.shape[0]
    x = tokens.unsqueeze(1).expand(b, M, 9, 4).reshape(b * M, 9, 4)
    m = masks.unsqueeze(0).expand(b, M, 9).reshape(b * M, 9, 1).float()
    return net, tokens, masks, torch.cat([x * (1 - m), m], dim=-1)


def test_forward_masked_is_forward_on_every_masked_input(kernels):
    """The shared-token path gives, row i·M + j, what forward gives on snippet i under mask j."""
    net, tokens, masks, inputs = _masked_case()
    b, M = tokens.shape[0], masks.shape[0]
    with torch.enable_grad():
        ref = net(inputs).detach()
    with torch.inference_mode():
        fast = net.forward_masked(tokens, masks)
    assert fast.shape == (b * M, 9, 4)
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)
    # a changed token changes only its own snippet's rows
    t2 = tokens.clone()
    t2[4, 1] += 1.0
    with torch.inference_mode():
        moved = (net.forward_masked(t2, masks) - fast).abs().amax(dim=(1, 2)).view(b, M)
    assert (moved[4] > 1e-4).all() and (moved[[0, 1, 2, 3, 5]] == 0).all()
    with pytest.raises(ValueError, match="expected tokens"):
        net.forward_masked(tokens[:, :8], masks[:, :8])


@pytest.mark.parametrize("n_blocks", [1, 3])
def test_forward_masked_at_the_masked_positions_only(kernels, n_blocks):
    """masked_only: forward's predictions at every masked position, zeros at the visible ones,
    also when the only block is the one that mixes masked rows only."""
    net, tokens, masks, inputs = _masked_case()
    if n_blocks == 1:
        net.blocks = net.blocks[:1]
    b, M = tokens.shape[0], masks.shape[0]
    with torch.enable_grad():
        ref = net(inputs).detach()
    with torch.inference_mode():
        only = net.forward_masked(tokens, masks, masked_only=True)
        low = net.bf16_copy().forward_masked(tokens, masks, masked_only=True)
    hidden = masks.unsqueeze(0).expand(b, M, 9).reshape(b * M, 9)
    assert only.shape == ref.shape
    torch.testing.assert_close(only[hidden], ref[hidden], rtol=1e-5, atol=1e-5)
    assert (only[~hidden] == 0).all() and (only[hidden].abs() > 0).any()
    torch.testing.assert_close(low[hidden], ref[hidden], rtol=0.1, atol=0.1)


def test_the_bf16_copy_runs_the_same_formula_in_bf16(kernels):
    """bf16_copy: blocks in bf16 and the decoder in float32; its inference paths (plain and
    shared-token) agree with its own grad-mode formula to bf16 rounding, and with the float32
    network to a few percent."""
    net, tokens, masks, inputs = _masked_case()
    low = net.bf16_copy()
    assert low.blocks[0].proj_in.weight.dtype == torch.bfloat16 and low.encoder.weight.dtype == torch.bfloat16
    assert low.decoder.weight.dtype == torch.float32 and low.norm.weight.dtype == torch.float32
    assert net.blocks[0].proj_in.weight.dtype == torch.float32  # a copy: the network itself is untouched
    with torch.enable_grad():
        ref = low(inputs).detach()  # the grad-mode formula, in bf16
        full = net(inputs).detach()
    with torch.inference_mode():
        fast = low.forward_masked(tokens, masks)
    assert fast.dtype == torch.float32 and ref.dtype == torch.float32
    torch.testing.assert_close(fast, ref, rtol=0.05, atol=0.05)
    torch.testing.assert_close(fast, full, rtol=0.1, atol=0.1)
    assert not torch.equal(fast, full)  # it did run in bf16
