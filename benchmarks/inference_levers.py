"""What do the shared-token path and the allocator tuning each buy on CPU inference?

Runs :meth:`MaskedDynamics.masked_errors` (the scan's model call) on real snippets of a log, one
fresh subprocess per run (glibc's malloc settings are per process), for every combination of

* ``shared tokens``: :meth:`GMLP.forward_masked` (encoder and block 1's per-token half once per
  snippet) or the per-mask path (the network on every masked input, as before);
* ``allocator``: :func:`oodd_logs.allocator.tune_allocator` on, or off (``OODD_MALLOC_TUNING=0``);

interleaved over ``--repeats``, and reports snippets per CPU-second (process time of the call),
the kernel's share of it and the minor page faults, medians over the repeats::

    python benchmarks/inference_levers.py --log samples/cartpole-test-length1.4.mcap \\
        --model samples/cartpole.oodd.pt --episodes 6 --repeats 5 --out benchmarks/results/inference_levers.md
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from report import emit  # noqa: E402


def worker(log: str, model: str, episodes: int, shared: bool, threads: int) -> dict[str, float]:
    import resource
    import time

    import torch

    from oodd_logs.artifact import Artifact
    from oodd_logs.model import GMLP
    from oodd_logs.reader import read_log
    from oodd_logs.snippets import make_snippets

    torch.set_num_threads(threads)
    art = Artifact.load(model)
    net = art.model.eval()
    masks = torch.as_tensor(np.asarray(art.inference["masks"], dtype=bool))
    eps = read_log(log).episodes[:episodes]
    tok = torch.from_numpy(
        np.concatenate([make_snippets(art.encoder.encode(e), net.snippet_len, 1) for e in eps]).astype(np.float32)
    )
    if not shared:
        def per_mask(self: GMLP, tokens: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
            b, D, Fw = tokens.shape
            M = m.shape[0]
            x = tokens.unsqueeze(1).expand(b, M, D, Fw).reshape(b * M, D, Fw)
            mm = m.unsqueeze(0).expand(b, M, D).reshape(b * M, D, 1).to(x.dtype)
            return self(torch.cat([x * (1.0 - mm), mm], dim=-1))

        GMLP.forward_masked = per_mask  # type: ignore[method-assign]
    with torch.inference_mode():
        net.masked_errors(tok[:100], masks)  # warm up
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.process_time()
        errs = net.masked_errors(tok, masks)
        cpu = time.process_time() - t0
        r1 = resource.getrusage(resource.RUSAGE_SELF)
    return {
        "snippets": float(len(tok)),
        "rate": len(tok) / cpu,
        "sys_share": (r1.ru_stime - r0.ru_stime) / cpu,
        "faults": float(r1.ru_minflt - r0.ru_minflt),
        "error_sum": float(errs.double().sum()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", required=True)
    ap.add_argument("--model", required=True)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args.log, args.model, args.episodes, args.worker == "shared", args.threads)))
        return
    settings = [
        ("per-mask path, glibc defaults", False, "0"),
        ("per-mask path, tuned allocator", False, "1"),
        ("shared tokens, glibc defaults", True, "0"),
        ("shared tokens, tuned allocator", True, "1"),
    ]
    runs: dict[str, list[dict[str, float]]] = {s[0]: [] for s in settings}
    load0 = os.getloadavg()[0]
    for _ in range(args.repeats):
        for name, shared, tuning in settings:
            cmd = [sys.executable, __file__, "--log", args.log, "--model", args.model, "--episodes", str(args.episodes),
                   "--threads", str(args.threads), "--worker", "shared" if shared else "per-mask"]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True,
                                 env={**os.environ, "OODD_MALLOC_TUNING": tuning})
            runs[name].append(json.loads(out.stdout))
    load1 = os.getloadavg()[0]
    base = statistics.median(r["rate"] for r in runs[settings[0][0]])
    ref = runs[settings[0][0]][0]["error_sum"]
    lines = [
        f"`masked_errors` on {int(runs[settings[0][0]][0]['snippets']):,} stride-1 snippets of the first "
        f"{args.episodes} episodes of `{os.path.basename(args.log)}`, model `{os.path.basename(args.model)}`, "
        f"{args.threads} torch thread(s), one subprocess per run, {args.repeats} interleaved repeats; "
        f"load {load0:.1f} -> {load1:.1f}; {platform.machine()}, {os.cpu_count()} CPUs.",
        "",
        "| setting | snippets per CPU-s (median) | runs | vs per-mask, defaults | kernel share of CPU | minor page faults | sum of errors, rel. diff |",
        "|---|---:|---|---:|---:|---:|---:|",
    ]
    for name, v in runs.items():
        rate = statistics.median(r["rate"] for r in v)
        each = ", ".join(f"{r['rate']:,.0f}" for r in v)
        lines.append(
            f"| {name} | {rate:,.0f} | {each} | {rate / base:.2f}x | "
            f"{statistics.median(r['sys_share'] for r in v):.1%} | {statistics.median(r['faults'] for r in v):,.0f} | "
            f"{abs(v[0]['error_sum'] - ref) / abs(ref):.1e} |"
        )
    lines += ["", "Command: `python benchmarks/inference_levers.py " + " ".join(sys.argv[1:]) + "`", ""]
    text = "\n".join(lines)
    emit(text, args.out)


if __name__ == "__main__":
    main()
