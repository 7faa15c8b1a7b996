"""The network: a gMLP (Liu et al. 2021, "Pay Attention to MLPs") that maps token sequences to
state predictions, with the thesis's SELU inside the spatial gate.

This module is the backbone only; :mod:`oodd_logs.model.dynamics` owns masking, the loss and inference.

Shapes: ``B`` batch, ``Δ`` snippet length (``seq_len``), ``d`` model width, ``f`` FFN width.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["SpatialGatingUnit", "GMLPBlock", "GMLP", "linear_gelu", "linear_add"]

#: use oneDNN's fused linear kernels (``torch.ops.mkldnn._linear_pointwise``) on CPU in the
#: inference path; False runs the same maps as separate torch ops
FUSED_CPU_KERNELS = True


@functools.cache
def _onednn_bf16() -> bool:
    """Whether oneDNN can build bf16 kernels on this CPU (it needs AVX-512 at least; elsewhere a
    fused bf16 matmul fails and bf16 runs as separate torch ops). Not
    :func:`~oodd_logs.runtime.precision.bf16_units`, which asks for native bf16 units."""
    probe = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return bool(probe is not None and probe())


def _fused(x: torch.Tensor) -> bool:
    return (FUSED_CPU_KERNELS and x.device.type == "cpu"
            and (x.dtype == torch.float32 or (x.dtype == torch.bfloat16 and _onednn_bf16()))
            and torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise"))


def linear_gelu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``GELU(x Wᵀ + b)`` (exact erf GELU), on CPU as one oneDNN matmul with the GELU in its
    epilogue: one pass over the output instead of three."""
    if _fused(x):
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "gelu", [], "none")
    return F.gelu(F.linear(x, weight, bias))


def linear_add(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """``x Wᵀ + b + other`` (a residual), on CPU as one oneDNN matmul with the sum in its epilogue."""
    if _fused(x):
        return torch.ops.mkldnn._linear_pointwise.binary(x, other, weight, bias, "add")
    out = torch.addmm(other, x, weight.t())
    return out.add_(bias)


class SpatialGatingUnit(nn.Module):
    """``Z1 ⊙ SELU(W · LayerNorm(Z2) + b)`` with a learned ``Δ×Δ`` matrix ``W`` across positions.

    ``W`` starts uniform in ``±init_eps / Δ`` (lucidrains' choice, default ``1e-3``) and ``b`` at
    one, so the gate starts at ``SELU(1) ≈ 1.05`` everywhere and each block behaves like a plain
    MLP until the spatial mixing is learned.
    """

    def __init__(self, *, d_ffn: int, seq_len: int, init_eps: float = 1e-3):
        super().__init__()
        if d_ffn % 2:
            raise ValueError(f"d_ffn must be even (it is split in two halves), got {d_ffn}")
        self.seq_len = seq_len
        self.init_eps = init_eps
        self.norm = nn.LayerNorm(d_ffn // 2)
        self.weight = nn.Parameter(torch.empty(seq_len, seq_len))
        self.bias = nn.Parameter(torch.empty(seq_len))
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        eps = self.init_eps / self.seq_len
        with torch.no_grad():
            self.weight.uniform_(-eps, eps, generator=generator)
            self.bias.fill_(1.0)
        self.norm.reset_parameters()

    def forward(self, z1: torch.Tensor, z2: torch.Tensor) -> torch.Tensor:
        """``z1, z2``: the two halves ``(Δ, B, f/2)`` (sequence-first, see :class:`GMLP`)."""
        D, B, c = z2.shape
        z2 = self.norm(z2)
        # Sequence-first makes the spatial projection ONE (Δ, Δ) @ (Δ, B·f/2) matmul, no copies.
        z2 = torch.mm(self.weight, z2.reshape(D, B * c)).view(D, B, c) + self.bias[:, None, None]  # (Δ, B, f/2)
        return z1 * F.selu(z2)  # (Δ, B, f/2)


class GMLPBlock(nn.Module):
    """``x + V(SGU(GELU(U(LayerNorm(x)))))``; ``U: d -> f``, ``V: f/2 -> d``."""

    def __init__(self, *, d_model: int, d_ffn: int, seq_len: int):
        super().__init__()
        self.norm = nn.LayerNorm(d_model)
        self.proj_in = nn.Linear(d_model, d_ffn)  # U
        self.sgu = SpatialGatingUnit(d_ffn=d_ffn, seq_len=seq_len)
        self.proj_out = nn.Linear(d_ffn // 2, d_model)  # V

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # autocast keeps the eager form: there the residual stream must stay float32
        if not torch.is_grad_enabled() and not torch.is_autocast_enabled(x.device.type):
            return self._forward_inference(x)
        h = self.norm(x)  # (Δ, B, d)
        half = self.proj_in.out_features // 2
        w, b = self.proj_in.weight, self.proj_in.bias
        # U's two output halves as two matmuls on contiguous row blocks of its weight: the same
        # map as U followed by a channel split, without copying the non-contiguous halves.
        z1 = F.gelu(F.linear(h, w[:half], b[:half]))  # (Δ, B, f/2)
        z2 = F.gelu(F.linear(h, w[half:], b[half:]))  # (Δ, B, f/2)
        return x + self.proj_out(self.sgu(z1, z2))  # (Δ, B, d)

    def _forward_inference(self, x: torch.Tensor) -> torch.Tensor:
        """The same map without autograd, with fewer passes over memory: U's GELU and V's bias
        and residual run in the matmuls' epilogues (:func:`linear_gelu`, :func:`linear_add`), the
        SGU's bias is one broadcast add and SELU and the gating product run in place, because at
        these widths the elementwise passes cost about as much as the matmuls
        (benchmarks/results/op_profile.md). Agrees with the grad-mode formula to float32
        rounding (tests/test_model.py)."""
        z1, z2 = self._tokenwise(x)
        return self._mix(x, z1, z2)

    def _tokenwise(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The per-token half of the block (no mixing across positions): ``x (..., d)`` ->
        ``Z1 = GELU(U₁ LN(x))`` and the SGU-normed ``LN(Z2)``, each ``(..., f/2)``."""
        h = self.norm(x)
        return self._z1(h), self._z2(h)

    def _z1(self, h: torch.Tensor) -> torch.Tensor:
        """``GELU(U₁ h)`` of the normed input ``h``: the gate product's other factor."""
        half = self.proj_in.out_features // 2
        return linear_gelu(h, self.proj_in.weight[:half], self.proj_in.bias[:half])

    def _z2(self, h: torch.Tensor) -> torch.Tensor:
        """``LN(GELU(U₂ h))`` of the normed input ``h``: what the spatial projection mixes."""
        half = self.proj_in.out_features // 2
        return self.sgu.norm(linear_gelu(h, self.proj_in.weight[half:], self.proj_in.bias[half:]))

    def _mix(self, x: torch.Tensor, z1: torch.Tensor, z2: torch.Tensor) -> torch.Tensor:
        """The rest, from :meth:`_tokenwise`'s output: ``x + V(Z1 ⊙ SELU(W·LN(Z2) + b))``, all
        ``(Δ, B, ·)``."""
        D, B, d = x.shape
        sgu = self.sgu
        half = z2.shape[-1]
        # W·z2, then + b as a broadcast add (addmm would first copy the broadcast bias into the output)
        g = torch.mm(sgu.weight, z2.reshape(D, B * half)).view(D, B, half)
        g.add_(sgu.bias[:, None, None])
        F.selu(g, inplace=True)
        g.mul_(z1)  # Z1 ⊙ SELU(W·Z2 + b)
        out = linear_add(g.view(D * B, half), self.proj_out.weight, self.proj_out.bias, x.reshape(D * B, d))  # x + V·g
        return out.view(D, B, d)


class GMLP(nn.Module):
    """Encoder ``Linear(d_in -> d)``, ``n_blocks`` gMLP blocks, decoder ``Linear(d -> d_out)``.

    No positional embeddings: each block's ``W`` is position-specific.

    Args:
        d_in: token width including the mask channel (``F + 1``).
        d_out: output width (continuous state features + logits of every discrete group).
        seq_len: ``Δ``; fixed, since ``W`` is ``Δ×Δ``.
        n_blocks: ``L``.
        d_model: ``d``.
        d_ffn: ``f`` (even).
        generator: seeds the initial weights; None uses torch's default generator.
    """

    def __init__(
        self,
        *,
        d_in: int,
        d_out: int,
        seq_len: int,
        n_blocks: int,
        d_model: int,
        d_ffn: int,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        self.seq_len = seq_len
        self.encoder = nn.Linear(d_in, d_model)
        self.blocks = nn.ModuleList(
            GMLPBlock(d_model=d_model, d_ffn=d_ffn, seq_len=seq_len) for _ in range(n_blocks)
        )
        # The blocks are pre-norm, so the residual stream grows with depth; norm it once before
        # decoding (as lucidrains' to_logits does).
        self.norm = nn.LayerNorm(d_model)
        self.decoder = nn.Linear(d_model, d_out)
        self.reset_parameters(generator)

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """(Re)initialise every weight from ``generator``: Linear layers as torch does by default
        (uniform ``±1/sqrt(fan_in)``), LayerNorms to identity, SGUs as documented there."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                bound = 1.0 / math.sqrt(m.in_features)
                with torch.no_grad():
                    m.weight.uniform_(-bound, bound, generator=generator)
                    m.bias.uniform_(-bound, bound, generator=generator)
            elif isinstance(m, SpatialGatingUnit):
                m.reset_parameters(generator)
            elif isinstance(m, nn.LayerNorm):
                m.reset_parameters()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: ``(B, Δ, d_in)`` -> ``(B, Δ, d_out)``."""
        if x.dim() != 3 or x.shape[1] != self.seq_len:
            raise ValueError(f"expected (B, {self.seq_len}, d_in) input, got {tuple(x.shape)}: sequence length must be the model's")
        # Internally sequence-first (Δ, B, ·): Linear layers do not care, and the spatial
        # projection becomes a single matmul (see SpatialGatingUnit.forward).
        h = self.encoder(x.transpose(0, 1).to(self.encoder.weight.dtype).contiguous())  # (Δ, B, d)
        for block in self.blocks:
            h = block(h)  # (Δ, B, d)
        return self.decode(h).transpose(0, 1)  # (B, Δ, d_out)

    def decode(self, h: torch.Tensor) -> torch.Tensor:
        """The final norm and decoder, in their own dtype: a bf16 network may keep them float32
        (:meth:`bf16_copy`), so its predictions are not rounded to bf16."""
        return self.decoder(self.norm(h.to(self.norm.weight.dtype)))

    def bf16_copy(self) -> GMLP:
        """A copy for bf16 inference: encoder and blocks in bf16 (matmuls on the bf16 units), the
        final norm and decoder in float32."""
        import copy

        net = copy.deepcopy(self).to(torch.bfloat16)
        net.norm.float()
        net.decoder.float()
        return net

    def forward_masked(
        self, tokens: torch.Tensor, masks: torch.Tensor, *, visible_cols: int = 0, masked_only: bool = False,
    ) -> torch.Tensor:
        """Predictions for every (snippet, mask) pair, inference only: ``tokens (b, Δ, F)`` and
        ``masks (M, Δ)`` bool -> ``(b·M, Δ, d_out)``, row ``i·M + j`` for snippet ``i`` under mask
        ``j``; the same map as :meth:`forward` on the masked inputs ``[token·keep, m]``, where a
        mask hides every column but the last ``visible_cols`` (actions that stay visible).

        The encoder and the first block's per-token half see each snippet's tokens once instead
        of once per mask: a visible token's input does not depend on the mask, and a masked
        token's input is ``[0, ..., 0, 1]`` (or only its visible columns and the mask bit), also
        the same under every mask. Only after the first spatial mixing do the M passes differ.
        That saves about (M-1)/M of the first block's work and as many allocations
        (benchmarks/results/inference_levers.md); results agree with :meth:`forward` to float32
        rounding (tests/test_model.py).

        With ``masked_only`` only the masked positions are predicted (zeros elsewhere): the last
        block mixes, projects and decodes just those rows, the only ones an error reads.
        """
        b, D, Fw = tokens.shape
        M = masks.shape[0]
        tokens = tokens.to(self.encoder.weight.dtype)
        if D != self.seq_len or masks.shape[1] != D or self.encoder.in_features != Fw + 1:
            raise ValueError(f"expected tokens (b, {self.seq_len}, {self.encoder.in_features - 1}) and masks (M, {self.seq_len}), "
                             f"got {tuple(tokens.shape)} and {tuple(masks.shape)}")
        enc = self.encoder
        d = enc.out_features
        flat = tokens.transpose(0, 1).reshape(D * b, Fw)  # (Δ·b, F), position-major
        n_hidden = D * b if visible_cols else 1  # masked-token rows: one per token, or one shared
        rows = torch.empty(D * b + n_hidden, d, dtype=tokens.dtype, device=tokens.device)  # visible tokens, then masked
        torch.addmm(enc.bias, flat, enc.weight[:, :Fw].t(), out=rows[: D * b])
        if visible_cols:  # encoder([0, ..., 0, a, 1]) per token
            torch.addmm(enc.bias + enc.weight[:, Fw], flat[:, Fw - visible_cols :],
                        enc.weight[:, Fw - visible_cols : Fw].t(), out=rows[D * b :])
        else:
            torch.add(enc.bias, enc.weight[:, Fw], out=rows[D * b :].view(d))  # encoder([0, ..., 0, 1])
        first = self.blocks[0]
        z1, z2 = first._tokenwise(rows)  # (D·b + n_hidden, f/2) each
        # Row of ``rows`` that position p of snippet i under mask j reads, in mask-major (Δ, M, b)
        # order (so each mask's rows are one contiguous block): its visible token p·b + i, or its
        # masked row (a gather is much faster than ``where``).
        visible = torch.arange(D * b, device=tokens.device).view(D, 1, b)
        hidden = visible + D * b if visible_cols else torch.full_like(visible, D * b)
        index = torch.where(masks.t().reshape(D, M, 1), hidden, visible).reshape(-1)  # (Δ·M·b,)

        def spread(u: torch.Tensor) -> torch.Tensor:  # (D·b + n_hidden, c) -> (Δ, M·b, c)
            return u.index_select(0, index).view(D, M * b, u.shape[-1])

        blocks = list(self.blocks)
        last = blocks.pop() if masked_only else None
        if blocks:
            h = first._mix(spread(rows), spread(z1), spread(z2))  # (Δ, M·b, d)
            for block in blocks[1:]:
                h = block(h)
            if last is None:
                out = self.decode(h)
            else:  # the last block's Z2 at every position (W mixes them all), Z1 only where masked
                hn = last.norm(h)
                out = self._decode_masked(last, h, None, last._z2(hn), masks, b, hn=hn)
        else:  # one block, masked only: its per-token half is the shared one
            out = self._decode_masked(last, spread(rows), spread(z1), spread(z2), masks, b)
        # (Δ, M·b, O) in (mask, snippet) order -> (b·M, Δ, O), row i·M + j
        return out.view(D, M, b, -1).permute(2, 1, 0, 3).reshape(b * M, D, -1)

    def _decode_masked(
        self, block: GMLPBlock, x: torch.Tensor, z1: torch.Tensor | None, z2: torch.Tensor, masks: torch.Tensor, b: int,
        *, hn: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The last block's mixing, ``V`` and the decoder at the masked positions only: ``x, z1, z2``
        ``(Δ, M·b, ·)`` in mask-major order -> ``(Δ, M·b, d_out)``, zeros at visible positions.
        With ``z1`` None, ``Z1 = GELU(U₁ hn)`` is computed from the block's normed input ``hn``
        at the masked rows only, the only rows the gate product reads.

        Each mask's masked positions are padded to the largest count by repeating its first one
        (the repeat computes and writes the same values), so all masks go through one batched
        matmul per step."""
        D, Mb, d = x.shape
        M = masks.shape[0]
        half = z2.shape[-1]
        counts = masks.sum(dim=1)
        width = int(counts.max())
        order = torch.argsort((~masks).to(torch.int8), dim=1, stable=True)[:, :width]  # masked positions first
        pos = torch.where(torch.arange(width, device=masks.device) < counts[:, None], order, order[:, :1])  # (M, H)
        sgu = block.sgu
        # (M, Δ, b·f/2): each mask's block of z2 as a strided batch (no copy)
        z2m = z2.view(D, M, b * half).transpose(0, 1)
        g = torch.bmm(sgu.weight[pos], z2m).view(M, width, b, half)  # rows of W at the masked positions
        g.add_(sgu.bias[pos][:, :, None, None])
        F.selu(g, inplace=True)
        mask_ix = torch.arange(M, device=masks.device)[:, None]
        if z1 is None:
            assert hn is not None, "give z1 or the normed input hn"
            rows = hn.view(D, M, b, d)[pos, mask_ix].reshape(-1, d)  # (M·H·b, d)
            z1_masked = block._z1(rows).view(M, width, b, half)
        else:
            z1_masked = z1.view(D, M, b, half)[pos, mask_ix]
        g.mul_(z1_masked)  # (M, H, b, f/2)
        res = x.view(D, M, b, d)[pos, mask_ix]  # (M, H, b, d)
        y = linear_add(g.view(-1, half), block.proj_out.weight, block.proj_out.bias, res.reshape(-1, d))
        dec = self.decode(y).view(M, width, b, -1)
        out = dec.new_zeros(D, M, b, dec.shape[-1])
        out[pos, mask_ix] = dec
        return out.view(D, Mb, -1)

    def flops_per_sequence(self) -> int:
        """Multiply-adds x 2 of one forward pass over one sequence (matmuls only), for GFLOP/s."""
        d_in, d = self.encoder.in_features, self.encoder.out_features
        n = self.seq_len
        total = n * d_in * d + n * d * self.decoder.out_features
        for b in self.blocks:
            f = b.proj_in.out_features
            total += n * d * f + n * (f // 2) * d + n * n * (f // 2)
        return 2 * total
