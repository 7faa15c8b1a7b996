"""Where the scan's model call spends its time, per operation, and how near the machine's limit it runs.

Runs ``MaskedDynamics.masked_errors`` (what ``scan`` and ``fit`` call: every snippet under every
inference mask, default chunking, one torch thread, allocator tuned as the product does) on real
snippets of a log, for each precision (fp32, bf16) with the inference path's fused oneDNN kernels
on and off. For every variant it reports snippets per CPU-second (median and best of interleaved
repeats) and the achieved matmul GFLOP/s beside a large ``torch.mm`` in fp32 and bf16 timed in the
same run; then a ``torch.profiler`` breakdown of the default kernels' self CPU time into matmuls,
the spatial gating unit, normalisation, other elementwise work and gathers. Run::

    python -m benchmarks.speed.op_profile --model samples/cartpole.oodd.pt \\
        --log samples/cartpole-test-nominal.mcap --snippets 400 --repeats 7 --out "$WORK/op_profile.md"

``--smoke`` profiles a tiny model on a short log in seconds.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import defaultdict

import numpy as np
import torch

from benchmarks.common import command_line, emit, load_avg, machine, smoke_artifacts, smoke_folder
from benchmarks.speed.model_speed import matmul_gflops

#: profiler op name -> category; shapes refine aten::mm/add_/mul_ (see _category)
_MATMULS = {"aten::addmm", "aten::linear", "mkldnn::_linear_pointwise", "aten::matmul", "aten::bmm"}
_NORMS = {"aten::native_layer_norm", "aten::layer_norm"}
_GATHERS = {"aten::index_select", "aten::where", "aten::arange", "aten::full_like", "aten::gather"}
CATEGORIES = (
    "U / V / encoder / decoder matmuls (GELU and residual epilogues fused)",
    "spatial gating: W·Z matmul",
    "spatial gating: bias, SELU, gate product",
    "normalisation (LayerNorm)",
    "GELU (not fused)",
    "gathers (shared first-block tokens)",
    "losses, casts and the rest",
)


def _category(name: str, shapes: list, seq_len: int) -> str:
    first = shapes[0] if shapes else []
    if name == "aten::mm":
        return CATEGORIES[1] if list(first) == [seq_len, seq_len] else CATEGORIES[0]
    if name in _MATMULS:
        return CATEGORIES[0]
    if name in ("aten::elu_", "aten::elu", "aten::selu", "aten::selu_"):
        return CATEGORIES[2]
    if name in ("aten::mul_", "aten::add_") and len(first) == 3 and first[0] == seq_len:
        return CATEGORIES[2]  # the gate product and the SGU bias, on (Δ, rows, f/2)
    if name in _NORMS:
        return CATEGORIES[3]
    if name == "aten::gelu":
        return CATEGORIES[4]
    if name in _GATHERS:
        return CATEGORIES[5]
    return CATEGORIES[6]


def _snippets(model_path: str, log_path: str, count: int):
    from oodd_logs.detect.inference import fitted_state
    from oodd_logs.io.reader import EpisodeLog
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.model.snippets import make_snippets

    art = Artifact.load(model_path)
    masks = torch.from_numpy(np.asarray(fitted_state(art).masks, dtype=bool))
    D = int(art.config.context_len + art.config.recon_len)
    parts, total = [], 0
    for ep in EpisodeLog(log_path).iter_episodes():
        if ep.num_observations >= D:
            parts.append(make_snippets(art.encoder.encode(ep), D, 1))
            total += len(parts[-1])
        if total >= count:
            break
    tokens = torch.from_numpy(np.concatenate(parts)[:count].astype(np.float32))
    return art, masks, tokens


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model")
    ap.add_argument("--log")
    ap.add_argument("--snippets", type=int, default=400, help="snippets per timed call (each under every mask)")
    ap.add_argument("--repeats", type=int, default=7, help="interleaved repeats of every variant")
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--ref-size", type=int, default=2048, help="side of the reference torch.mm")
    ap.add_argument("--ref-seconds", type=float, default=1.0)
    ap.add_argument("--out", help="write the markdown to this file too")
    ap.add_argument("--smoke", action="store_true", help="a tiny model on a short log: checks the script runs")
    args = ap.parse_args()
    if args.smoke:
        folder = smoke_folder(args.out)
        model, log = smoke_artifacts(folder)
        args.model, args.log = args.model or model, args.log or log
        args.snippets, args.repeats, args.ref_size, args.ref_seconds = 40, 1, 256, 0.05
    if not (args.model and args.log):
        ap.error("give --model and --log (or --smoke)")

    from oodd_logs.model import gmlp
    from oodd_logs.runtime.allocator import tune_allocator
    from oodd_logs.runtime.precision import bf16_units

    tune_allocator()
    torch.set_num_threads(1)
    load_start = load_avg()
    art, masks, tokens = _snippets(args.model, args.log, args.snippets)
    model = art.model.eval()
    M, n = masks.shape[0], len(tokens)
    flops = model.net.flops_per_sequence() * M * n  # matmul FLOPs of one call
    precisions = args.precisions.split(",")
    # without bf16 kernels in oneDNN a "fused" bf16 call runs the separate ops: no row of its own
    variants = [(p, fused) for p in precisions for fused in (True, False)
                if not (fused and p == "bf16" and not gmlp._onednn_bf16())]

    def call(precision: str) -> torch.Tensor:
        return model.masked_errors(tokens, masks, precision=precision)

    times: dict[tuple[str, bool], list[float]] = defaultdict(list)
    refs: dict[str, list[float]] = defaultdict(list)
    errors: dict[tuple[str, bool], torch.Tensor] = {}
    with torch.inference_mode():
        for p, fused in variants:  # warm-up, and each variant's errors
            gmlp.FUSED_CPU_KERNELS = fused
            errors[(p, fused)] = call(p)
        for _ in range(args.repeats):  # interleaved: the load changes by the minute
            refs["fp32"].append(matmul_gflops(torch.float32, args.ref_seconds, args.ref_size))
            refs["bf16"].append(matmul_gflops(torch.bfloat16, args.ref_seconds, args.ref_size))
            for p, fused in variants:
                gmlp.FUSED_CPU_KERNELS = fused
                t0 = time.process_time()
                call(p)
                times[(p, fused)].append(time.process_time() - t0)
        gmlp.FUSED_CPU_KERNELS = True
        profiles = {}
        for p in precisions:
            from torch.profiler import ProfilerActivity, profile

            with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
                call(p)
            profiles[p] = prof.key_averages(group_by_input_shape=True)
    ref32, ref16 = float(np.median(refs["fp32"])), float(np.median(refs["bf16"]))
    D = model.snippet_len
    lines = [
        f"{machine()}; bf16 units: {'yes' if bf16_units('cpu') else 'no'}; 1 torch thread; "
        f"{load_start} at the start, {load_avg()} at the end.",
        "",
        f"`masked_errors` on {n} snippets of `{os.path.basename(args.log)}` x M = {M} masks with "
        f"`{os.path.basename(args.model)}` ({model.arch['n_blocks']} blocks, d_model {model.arch['d_model']}, "
        f"d_ffn {model.arch['d_ffn']}, Δ = {D}); {flops / 1e9:.2f} GFLOP of matmuls a call; "
        f"{args.repeats} interleaved repeat(s).",
        "",
        f"Reference, same run: torch.mm {args.ref_size}x{args.ref_size} fp32 {ref32:.0f} GFLOP/s, "
        f"bf16 {ref16:.0f} GFLOP/s (medians).",
        "",
        "| precision | kernels | snippets per CPU-s (median) | best | GFLOP/s (median) | of fp32 mm | of bf16 mm "
        "| vs fp32 separate | max relative error change vs fp32 fused |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    base = float(np.median(times[(precisions[0], False)]))
    ref_err = errors[(precisions[0], True)]
    for p, fused in variants:
        med, best = float(np.median(times[(p, fused)])), min(times[(p, fused)])
        gf = flops / med / 1e9
        change = float(((errors[(p, fused)] - ref_err).abs() / ref_err.abs().clamp_min(1e-12)).max())
        lines.append(
            f"| {p} | {'fused oneDNN' if fused else 'separate ops'} | {n / med:,.0f} | {n / best:,.0f} | {gf:.1f} "
            f"| {gf / ref32:.1%} | {gf / ref16:.1%} | {base / med:.2f}x | {change:.2g} |"
        )
    lines += ["", "Self CPU time of one call by operation (fused kernels, the default):", "",
              "| operation | " + " | ".join(f"{p} ms | {p} share" for p in precisions) + " |",
              "|---|" + "---:|---:|" * len(precisions)]
    shares: dict[str, dict[str, float]] = {}
    for p, avgs in profiles.items():
        acc: dict[str, float] = defaultdict(float)
        for a in avgs:
            shapes = [list(s) for s in (a.input_shapes or [])]
            acc[_category(a.key, shapes, D)] += a.self_cpu_time_total / 1e3
        shares[p] = acc
    totals = {p: sum(shares[p].values()) for p in precisions}
    for cat in CATEGORIES:
        cells = " | ".join(f"{shares[p].get(cat, 0.0):.1f} | {shares[p].get(cat, 0.0) / totals[p]:.1%}" for p in precisions)
        lines.append(f"| {cat} | {cells} |")
    lines.append("| total | " + " | ".join(f"{totals[p]:.1f} | 100% " for p in precisions) + "|")
    lines += ["", f"Command: `{command_line('benchmarks.speed.op_profile')}`", ""]
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
