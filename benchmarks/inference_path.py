"""Does the fused inference path of the gMLP block pay off in a whole scan?

``GMLPBlock.forward`` without autograd runs ``GMLPBlock._forward_inference`` (SGU bias and
residual folded into ``addmm``, SELU and the gate in place). This scans one log in-process with
that path and with the autograd-path formula patched in, interleaved over ``--repeats``, and
reports steps per CPU-second (process time, so other jobs on the machine matter less) and how far
the two paths' errors and verdicts differ.

    python benchmarks/inference_path.py --log s10k.mcap --model samples/cartpole.oodd.pt --repeats 3 \\
        --out benchmarks/results/inference_path.md
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from oodd_logs import model as M
from oodd_logs.artifact import Artifact
from oodd_logs.scan import ScanConfig, scan_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from report import emit  # noqa: E402


def _autograd_formula(self, x: torch.Tensor) -> torch.Tensor:
    """``GMLPBlock.forward``'s grad-mode body, used here without grad."""
    h = self.norm(x)
    half = self.proj_in.out_features // 2
    w, b = self.proj_in.weight, self.proj_in.bias
    z1 = F.gelu(F.linear(h, w[:half], b[:half]))
    z2 = F.gelu(F.linear(h, w[half:], b[half:]))
    return x + self.proj_out(self.sgu(z1, z2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", required=True)
    ap.add_argument("--model", required=True)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    art = Artifact.load(args.model)
    paths = {"autograd formula": _autograd_formula, "fused inference path": M.GMLPBlock.forward}
    rates: dict[str, list[float]] = {k: [] for k in paths}
    errors: dict[str, np.ndarray] = {}
    flagged: dict[str, np.ndarray] = {}
    load0 = os.getloadavg()[0]
    try:
        for _ in range(args.repeats):
            for name, fwd in paths.items():
                M.GMLPBlock.forward = fwd
                t0 = time.process_time()
                out = scan_file(args.log, art, ScanConfig(keep_arrays=True, device="cpu"))
                rates[name].append(out.steps / (time.process_time() - t0))
                errors[name] = np.concatenate([e.errors for e in out.scan.episodes])
                flagged[name] = np.concatenate([e.flagged for e in out.scan.episodes])
    finally:
        M.GMLPBlock.forward = paths["fused inference path"]
    load1 = os.getloadavg()[0]
    a, b = (errors[k] for k in paths)
    rel = float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-12)))
    flips = int((flagged["autograd formula"] != flagged["fused inference path"]).sum())
    base = float(np.median(rates["autograd formula"]))
    lines = [
        f"Scan of `{os.path.basename(args.log)}` with `{os.path.basename(args.model)}`, {args.threads} torch "
        f"thread(s), {args.repeats} interleaved repeats; load {load0:.1f} -> {load1:.1f}; {platform.machine()}.",
        "",
        "| block forward | steps per CPU-s (median) | runs | vs autograd formula |",
        "|---|---:|---|---:|",
    ]
    for name, v in rates.items():
        lines.append(f"| {name} | {np.median(v):,.0f} | {', '.join(f'{x:,.0f}' for x in v)} | {np.median(v) / base:.2f}x |")
    lines += [
        "",
        f"Largest relative difference of an error between the two: {rel:.1e}; combined verdicts that differ: "
        f"{flips} of {len(flagged['autograd formula'])}.",
        "",
    ]
    text = "\n".join(lines)
    emit(text, args.out)


if __name__ == "__main__":
    main()
