"""Training and inference speed of the dynamics model on this machine.

For each preset (or size given on the command line) it measures

* training snippets/s: forward + backward + AdamW step on random tokens with training masks;
* inference snippets/s: ``masked_errors`` with M inference masks batched in one pass
  (what ``fit`` and ``scan`` run), under ``torch.inference_mode``;
* achieved GFLOP/s of both (matmul FLOPs of the gMLP, backward counted as 2x forward), beside a
  large ``torch.mm`` measured in the same run (fp32 and bf16), i.e. what the CPU can reach.

Each variant (fp32 / bf16 autocast, threads, batch size, torch.compile) is timed for a few
seconds after a warm-up; repeats are interleaved and medians shown. Run::

    python -m benchmarks.speed.model_speed --presets cpu-classic,cpu-grid,thesis-classic,thesis-grid \\
        --threads 1,2 --batches 128 --autocast 0,1 --seconds 1.5 --repeats 2 --infer-batch 64 --out "$WORK/model_speed.md"

``--smoke`` times the ``tiny`` preset for a fraction of a second.
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import time

import numpy as np
import torch

from benchmarks.common import emit
from oodd_logs.io.reader import Episode
from oodd_logs.io.spaces import SpaceSpec
from oodd_logs.model.dynamics import MaskedDynamics, autocast_context, training_masks
from oodd_logs.model.snippets import FeatureEncoder
from oodd_logs.train.presets import get_preset

#: token layouts of the thesis scenarios: CartPole / MountainCar Box states, GridWorld 10x10 cells + 4 actions
_SPACES = {
    "classic": (SpaceSpec.box([-5] * 4, [5] * 4), None, False),
    "grid": (SpaceSpec.discrete(100), SpaceSpec.discrete(4), True),
}


def _encoder(kind: str) -> FeatureEncoder:
    obs, act, use = _SPACES[kind]
    n = 50
    o = np.zeros((n + 1, 4), np.float32) if kind == "classic" else np.arange(n + 1) % 100
    a = None if act is None else np.arange(n) % 4
    ep = Episode(0, np.asarray(o), a, np.zeros(n), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool), np.arange(n + 1))
    return FeatureEncoder(obs, act, use_actions=use).fit([ep])


def _tokens(enc: FeatureEncoder, num: int, length: int, rng: np.random.Generator) -> torch.Tensor:
    lay = enc.layout
    x = np.zeros((num, length, lay.token_width), np.float32)
    if lay.continuous:
        x[..., : lay.state_width] = rng.normal(size=(num, length, lay.state_width))
    for col, size in lay.groups:
        x[np.arange(num)[:, None], np.arange(length)[None, :], col + rng.integers(0, size, (num, length))] = 1
    return torch.from_numpy(x)


def _timeit(fn, seconds: float, warmup: int = 3, sync=None) -> float:
    """Calls per second of ``fn`` over about ``seconds`` (after ``warmup`` calls); ``sync`` waits
    for queued device work (CUDA) before the clock starts and stops."""
    wait = sync or (lambda: None)
    for _ in range(warmup):
        fn()
    wait()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    wait()
    return n / (time.perf_counter() - t0)


def matmul_gflops(dtype: torch.dtype, seconds: float, size: int = 2048, device: str = "cpu") -> float:
    """GFLOP/s of a ``size``-square ``torch.mm`` in ``dtype`` on ``device``: what the hardware can reach."""
    g = torch.Generator(device=device).manual_seed(0)
    a = torch.randn(size, size, generator=g, device=device).to(dtype)
    b = torch.randn(size, size, generator=g, device=device).to(dtype)
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else None
    rate = _timeit(lambda: torch.mm(a, b), seconds, warmup=2, sync=sync)
    return rate * 2 * size**3 / 1e9


def bench(
    preset: str, *, batch: int, autocast: bool, compile_: bool, seconds: float, masks: int, infer_batch: int,
    n_blocks: int | None = None, d_model: int | None = None, d_ffn: int | None = None,
) -> dict:
    cfg = get_preset(preset).train
    kind = "grid" if cfg.use_actions else "classic"
    enc = _encoder(kind)
    arch = dict(n_blocks=n_blocks or cfg.n_blocks, d_model=d_model or cfg.d_model, d_ffn=d_ffn or cfg.d_ffn)
    model = MaskedDynamics(
        enc, context_len=cfg.context_len, recon_len=cfg.recon_len, generator=torch.Generator().manual_seed(0), **arch
    )
    rng = np.random.default_rng(0)
    D = cfg.snippet_len
    x = _tokens(enc, batch, D, rng)
    m = torch.from_numpy(training_masks(batch, cfg.context_len, cfg.recon_len, cfg.mask_ratios, rng))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    net = model
    if compile_:
        model.net = torch.compile(model.net, dynamic=False)

    def train_step() -> None:
        with autocast_context("cpu", autocast):
            loss = net.loss(x, m)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    model.train()
    train_rate = _timeit(train_step, seconds) * batch
    model.eval()
    xi = _tokens(enc, infer_batch, D, rng)
    mi = torch.from_numpy(training_masks(masks, cfg.context_len, cfg.recon_len, (0.7,), rng))

    def infer() -> None:
        with torch.inference_mode(), autocast_context("cpu", autocast):
            model.masked_errors(xi, mi)  # default chunking, as snippet_errors runs it

    infer_rate = _timeit(infer, seconds, warmup=1) * infer_batch
    fwd = model.net._orig_mod.flops_per_sequence() if compile_ else model.net.flops_per_sequence()
    return {
        "preset": preset, **arch, "delta": D, "batch": batch, "autocast": autocast, "compile": compile_,
        "train_sps": train_rate, "train_gflops": train_rate * 3 * fwd / 1e9,
        "infer_sps": infer_rate, "infer_gflops": infer_rate * masks * fwd / 1e9,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", default="thesis-classic,thesis-grid,cpu-classic,cpu-grid")
    ap.add_argument("--threads", default="2", help="comma-separated thread counts")
    ap.add_argument("--batches", default="128,256", help="comma-separated training batch sizes")
    ap.add_argument("--autocast", default="0,1", help="0 = fp32, 1 = bf16 autocast; comma-separated")
    ap.add_argument("--compile", action="store_true", help="also try torch.compile")
    ap.add_argument("--masks", type=int, default=10, help="M, inference masks per snippet")
    ap.add_argument("--infer-batch", type=int, default=256, help="snippets per masked_errors call (x M rows, chunked)")
    ap.add_argument("--seconds", type=float, default=3.0, help="timing window per measurement")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repetitions of every variant (median shown)")
    ap.add_argument("--ref-size", type=int, default=2048, help="side of the reference torch.mm")
    ap.add_argument("--out", help="write the markdown table to this file too")
    ap.add_argument("--smoke", action="store_true", help="the tiny preset, one short timing: checks the script runs")
    args = ap.parse_args()
    if args.smoke:
        args.presets, args.threads, args.batches, args.autocast = "tiny", "1", "32", "0"
        args.masks, args.infer_batch, args.seconds, args.repeats, args.compile = 3, 16, 0.05, 1, False
        args.ref_size = 256
    lines: list[str] = []
    from oodd_logs.runtime.allocator import tune_allocator

    tune_allocator()  # as the oodd-logs command does, from the first measurement on

    lines.append(f"torch {torch.__version__}, {platform.machine()}, {os.cpu_count()} CPUs, load average at the start "
          f"{os.getloadavg()[0]:.1f}; M = {args.masks} inference masks, "
          f"inference batch {args.infer_batch} snippets\n")
    lines.append("| threads | preset | L | d_model | d_ffn | Δ | batch | dtype | compile | train snippets/s (range) | train GFLOP/s "
          "| infer snippets/s | infer GFLOP/s |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    refs: dict[int, tuple[list[float], list[float]]] = {}
    rows: dict[tuple, list[dict]] = {}
    compiles = (False, True) if args.compile else (False,)
    variants = list(itertools.product(
        (int(t) for t in args.threads.split(",")), args.presets.split(","), (int(b) for b in args.batches.split(",")),
        (bool(int(a)) for a in args.autocast.split(",")), compiles,
    ))
    # Repeats are the outer loop, so every variant is sampled across the run: on a shared machine
    # the load changes by the minute, and interleaving keeps the comparison fair. Medians reported.
    for _ in range(args.repeats):
        for key in variants:
            threads, preset, batch, ac, comp = key
            torch.set_num_threads(threads)
            if threads not in refs or len(refs[threads][0]) < _ + 1:
                f32 = matmul_gflops(torch.float32, args.seconds, args.ref_size)
                b16 = matmul_gflops(torch.bfloat16, args.seconds, args.ref_size)
                refs.setdefault(threads, ([], []))[0].append(f32)
                refs[threads][1].append(b16)
            try:
                r = bench(preset, batch=batch, autocast=ac, compile_=comp, seconds=args.seconds,
                          masks=args.masks, infer_batch=args.infer_batch)
            except Exception as exc:  # torch.compile may be unavailable; report, do not stop the table
                r = {"error": f"{type(exc).__name__}: {str(exc)[:60]}"}
            rows.setdefault(key, []).append(r)
    for key in variants:
        threads, preset, batch, ac, comp = key
        runs = [r for r in rows[key] if "error" not in r]
        if not runs:
            lines.append(f"| {threads} | {preset} | | | | | {batch} | {'bf16' if ac else 'fp32'} | {comp} | failed: "
                  f"{rows[key][0]['error']} | | | |")
            continue
        r = runs[0]
        med = {k: float(np.median([x[k] for x in runs])) for k in ("train_sps", "train_gflops", "infer_sps", "infer_gflops")}
        spread = f" ({min(x['train_sps'] for x in runs):,.0f}-{max(x['train_sps'] for x in runs):,.0f})" if len(runs) > 1 else ""
        lines.append(f"| {threads} | {preset} | {r['n_blocks']} | {r['d_model']} | {r['d_ffn']} | {r['delta']} | {batch} "
              f"| {'bf16' if ac else 'fp32'} | {'yes' if comp else 'no'} | {med['train_sps']:,.0f}{spread} "
              f"| {med['train_gflops']:.1f} | {med['infer_sps']:,.0f} | {med['infer_gflops']:.1f} |")
    lines.append("")
    for threads, (f32, bf16) in refs.items():
        lines.append(f"Reference, {threads} thread(s): torch.mm {args.ref_size}x{args.ref_size} fp32 {np.median(f32):.0f} GFLOP/s, "
              f"bf16 {np.median(bf16):.0f} GFLOP/s (medians of {len(f32)})")
    lines.append(f"\nLoad average at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())} (1, 5, 15 min)")
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
