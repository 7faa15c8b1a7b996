"""Which chunk size should ``MaskedDynamics.masked_errors`` cut its (snippet, mask) rows into on CPU?

For each preset it times ``masked_errors`` (M inference masks, one batch of snippets, random
tokens in the preset's layout) at several ``chunk_rows`` and at the default
(:func:`oodd_logs.dynamics.cpu_chunk_rows`), interleaved (repeat 1 of every size, then repeat 2,
...), and reports the median snippets per **CPU-second** of the process: on a machine shared
with other jobs the wall time says how much CPU we got, the CPU time what a chunk size costs.

    python benchmarks/chunk_size.py --presets cpu-classic,cpu-grid --rows 64,128,256,512,1024 \\
        --out benchmarks/results/chunk_size.md
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np
import torch

from oodd_logs.dynamics import MaskedDynamics, cpu_chunk_rows, training_masks
from oodd_logs.presets import get_preset

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from model_speed import _encoder, _tokens  # noqa: E402  (a sibling script, not a package)
from report import emit  # noqa: E402


def _model(preset: str) -> MaskedDynamics:
    cfg = get_preset(preset).train_config()
    kind = "grid" if cfg.use_actions else "classic"
    return MaskedDynamics.from_config(_encoder(kind), cfg, torch.Generator().manual_seed(0)).eval()


def sweep(preset: str, rows: list[int], masks: int, snippets: int, repeats: int) -> dict[str, object]:
    model = _model(preset)
    d = model.snippet_len
    x = _tokens(model.encoder, snippets, d, np.random.default_rng(0))
    m = torch.from_numpy(training_masks(masks, model.context_len, model.recon_len, [0.9], np.random.default_rng(1)))
    default = cpu_chunk_rows(d, model.arch["d_ffn"])
    sizes = sorted(set(rows) | {default})
    rates: dict[int, list[float]] = {r: [] for r in sizes}
    with torch.inference_mode():
        ref = model.masked_errors(x, m, chunk_rows=sizes[0])  # warm-up, and the reference result
        for _ in range(repeats):
            for r in sizes:
                t0 = time.process_time()
                out = model.masked_errors(x, m, chunk_rows=r)
                rates[r].append(snippets / (time.process_time() - t0))
                # chunking must not change a single error (same rows, same order of operations per row)
                assert torch.allclose(out, ref, rtol=1e-5, atol=1e-7), (preset, r)
    return {
        "preset": preset,
        "snippet_len": d,
        "d_ffn": model.arch["d_ffn"],
        "default": default,
        "median": {r: float(np.median(v)) for r, v in rates.items()},
        "range": {r: (min(v), max(v)) for r, v in rates.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="cpu-classic,cpu-grid")
    ap.add_argument("--rows", default="64,128,256,512,1024,2048")
    ap.add_argument("--masks", type=int, default=10)
    ap.add_argument("--snippets", type=int, default=400, help="snippets per masked_errors call (x M rows)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="write the markdown table here (default: stdout)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = [int(r) for r in args.rows.split(",")]
    load0 = os.getloadavg()
    results = [sweep(p, rows, args.masks, args.snippets, args.repeats) for p in args.presets.split(",")]
    load1 = os.getloadavg()
    lines = [
        "# Inference chunk size on CPU",
        "",
        "Snippets per CPU-second of `MaskedDynamics.masked_errors` (M = "
        f"{args.masks} masks, {args.snippets} snippets per call, {args.threads} torch thread(s)), "
        f"median of {args.repeats} interleaved repeats; the range in brackets. **Bold**: the default "
        "`cpu_chunk_rows(Δ, d_ffn)` (4 MiB of `U` output per chunk). Every size gives the same errors "
        "(checked to 1e-5 in the run).",
        "",
        "| preset | Δ | d_ffn | chunk rows | KiB of U output | snippets per CPU-s | vs 1024 rows |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        base = r["median"].get(1024)
        for rows_, med in r["median"].items():
            lo, hi = r["range"][rows_]
            kib = rows_ * r["snippet_len"] * r["d_ffn"] * 4 / 1024
            name = f"**{rows_}**" if rows_ == r["default"] else str(rows_)
            rel = f"{med / base:.2f}x" if base else "-"
            lines.append(
                f"| {r['preset']} | {r['snippet_len']} | {r['d_ffn']} | {name} | {kib:,.0f} | "
                f"{med:,.0f} ({lo:,.0f}-{hi:,.0f}) | {rel} |"
            )
    lines += [
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}; "
        f"load average {load0[0]:.1f} -> {load1[0]:.1f}.",
        "Command: `python benchmarks/chunk_size.py " + f"--presets {args.presets} --rows {args.rows} "
        f"--masks {args.masks} --snippets {args.snippets} --repeats {args.repeats} --threads {args.threads}`",
        "",
    ]
    text = "\n".join(lines)
    emit(text, args.out, append=False)


if __name__ == "__main__":
    main()
